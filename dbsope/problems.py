"""The paper's two control problems as objects (§3.1 pattern control, §3.2 frequency control).

A ``ControlProblem`` names everything that differs between the two: the environment config and class, the agents
that control it (actor-critic of §3.1, eqs. 9-11; DQN of §3.2, eq. 15), the action encoding (the kind and dtype of
the logged policy actions, what the environment executes of them, how a learned model encodes them) and the labels
of figures and tables. Code that used to branch on ``problem == "pattern"`` asks the problem instead::

    problem = control_problem("frequency")
    env = problem.make_env(problem.config_class(horizon=15), reward)
    agent = problem.make_agent("dqn_aq1e-4", state_scale, seed_seq)

The agent modules (torch) and the DL-MDP are imported only when a problem builds an agent or a model encoding.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dbsope.envs.core import DBSEnv, EnvConfig, FrequencyEnv, FrequencyEnvConfig, PatternEnv, PatternEnvConfig
from dbsope.envs.rewards import RewardConfig
from dbsope.policy import ActionKind


@dataclass(frozen=True)
class ControlProblem:
    """One control problem: its MDP, its agents, its action encoding and its labels."""

    name: str
    config_class: type[EnvConfig]
    env_class: type[DBSEnv]
    agent_module_name: str
    """The module with the problem's agent (``CONFIGS``, ``get_config``, ``make_agent``)."""
    exploration_symbol: str
    """The behaviour policy's exploration parameter: σ of the score noise (eq. 2) or ε of ε-greedy (§3.2)."""
    label: str
    """E.g. "pattern control"."""
    controller_label: str
    """The RL controller in figures and tables, e.g. "RL pattern controller"."""
    title: str
    """A figure title naming the paper section, e.g. "DBS pattern control (§5.1.1)"."""
    mixes_periodic_pattern: bool
    """Whether a behaviour policy may be mixed with the periodic pattern (Exp. 5.1's pattern behaviours)."""

    @property
    def kind(self) -> ActionKind:
        """The policy action kind (``dbsope.policy``): "scores" or "discrete"."""
        return self.env_class.kind

    @property
    def action_dtype(self) -> type[np.generic]:
        """dtype of the logged policy actions."""
        return self.env_class.action_dtype

    def executed_actions(self, config: EnvConfig, actions: np.ndarray) -> np.ndarray:
        """What the environment executes of a batch of policy actions: the top-k projection of score vectors
        (pattern, eq. 2), the frequency indices themselves (frequency, eq. 12)."""
        return self.env_class.executed_actions(config, actions)

    def stimulus(self, config: EnvConfig, executed: np.ndarray) -> dict[str, Any]:
        """The simulator's stimulus (``BrainBatch.run`` keywords) for a batch of executed actions."""
        return self.env_class.stimulus_of(config, executed)

    def check_exploration(self, exploration: float | None) -> None:
        """A behaviour policy's exploration parameter: None, an ε in [0, 1] (DQN) or a σ > 0 (actor)."""
        if exploration is None:
            return
        if self.exploration_symbol == "eps" and not 0.0 <= exploration <= 1.0:
            raise ValueError(
                f"behaviour_exploration (the DQN behaviour's epsilon) must be in [0, 1], got {exploration}"
            )
        if self.exploration_symbol == "sigma" and not exploration > 0.0:
            raise ValueError(f"behaviour_exploration (the actor's score noise sigma) must be > 0, got {exploration}")

    def reward_bound(self, config: EnvConfig) -> float:
        """max |r| of the MDP (eqs. 4, 13): max(r_a, |r_b|, |r_c|) plus, for frequency control, C times the top
        frequency."""
        self.check_config(config)
        rew = config.reward
        bound = max(abs(rew.r_a), abs(rew.r_b), abs(rew.r_c))
        if isinstance(config, FrequencyEnvConfig):
            bound += config.cost_per_hz * max(config.freqs_hz)
        return float(bound)

    def logs_executed_actions(self) -> bool:
        """Whether a dataset keeps the executed actions next to the policy actions (the pattern problem's pulses)."""
        return self.kind == "scores"

    def check_config(self, config: EnvConfig) -> None:
        if not isinstance(config, self.config_class):
            raise TypeError(
                f"the {self.name} problem needs a {self.config_class.__name__}, got {type(config).__name__}"
            )

    def make_env(self, config: EnvConfig, reward: RewardConfig | None = None) -> DBSEnv:
        """The batched environment (``reward``: ``dbsope.envs.core.checked_reward``)."""
        self.check_config(config)
        return self.env_class(config, reward)  # type: ignore[arg-type]

    def env_config(self, **fields: Any) -> EnvConfig:
        """The problem's environment config with ``fields`` set (the mdp.md defaults otherwise)."""
        return self.config_class(**fields)

    def agent_module(self) -> Any:
        """The agent module (imported here, so that the environments never pull in torch)."""
        from dbsope.agents import actor_critic, dqn

        return {m.__name__: m for m in (actor_critic, dqn)}[self.agent_module_name]

    def config_names(self) -> list[str]:
        """The problem's four named agent configs in the paper's order (π_1 … π_4)."""
        return list(self.agent_module().CONFIGS)

    def agent_config(self, config_name: str) -> Any:
        """The named agent config (a ValueError listing the names otherwise)."""
        return self.agent_module().get_config(config_name)

    def make_agent(self, agent_config: Any, state_scale: tuple[float, float], seed_seq: np.random.SeedSequence) -> Any:
        """A fresh agent of the problem for ``agent_config`` (weights and minibatches from ``seed_seq``)."""
        return self.agent_module().make_agent(agent_config, state_scale, seed_seq)

    def model_action_encoding(self, config: EnvConfig) -> Any:
        """How a learned model (``dbsope.ope.dlmdp``) encodes the executed actions: k-hot pulses or one-hot
        frequencies."""
        from dbsope.ope import dlmdp

        self.check_config(config)
        if isinstance(config, PatternEnvConfig):
            return dlmdp.ActionEncoding.top_k(config.n_pulses, config.n_slots)
        assert isinstance(config, FrequencyEnvConfig)
        return dlmdp.ActionEncoding.one_hot(len(config.freqs_hz))

    def pulses_per_window(self, config: EnvConfig, actions: np.ndarray, executed: np.ndarray | None) -> np.ndarray:
        """The DBS pulses each window delivers, for logged policy actions (episodes, steps, ...) and their
        executed actions (the pattern problem's pulses; None for frequency)."""
        if isinstance(config, PatternEnvConfig):
            if executed is None:
                raise ValueError("the pattern problem needs the executed pulses (env_actions) to count pulses")
            return np.asarray(executed).sum(axis=-1)
        assert isinstance(config, FrequencyEnvConfig)
        return np.asarray(config.freqs_hz)[actions] * config.window_ms / 1000.0


PATTERN = ControlProblem(
    name="pattern",
    config_class=PatternEnvConfig,
    env_class=PatternEnv,
    agent_module_name="dbsope.agents.actor_critic",
    exploration_symbol="sigma",
    label="pattern control",
    controller_label="RL pattern controller",
    title="DBS pattern control (§5.1.1)",
    mixes_periodic_pattern=True,
)
FREQUENCY = ControlProblem(
    name="frequency",
    config_class=FrequencyEnvConfig,
    env_class=FrequencyEnv,
    agent_module_name="dbsope.agents.dqn",
    exploration_symbol="eps",
    label="frequency control",
    controller_label="RL frequency controller",
    title="DBS frequency control (§5.1.2)",
    mixes_periodic_pattern=False,
)

PROBLEMS: dict[str, ControlProblem] = {p.name: p for p in (PATTERN, FREQUENCY)}
PROBLEM_NAMES: tuple[str, ...] = tuple(PROBLEMS)
"""("pattern", "frequency"), in the paper's order."""


def control_problem(name: str) -> ControlProblem:
    """The problem named ``name``; a ValueError naming the parameter and the allowed values otherwise."""
    if not isinstance(name, str) or name not in PROBLEMS:
        raise ValueError(f"problem must be one of {list(PROBLEMS)}, got {name!r}")
    return PROBLEMS[name]


def problem_of(config_or_env: EnvConfig | DBSEnv) -> ControlProblem:
    """The problem an environment config (or environment) belongs to."""
    config = config_or_env.config if isinstance(config_or_env, DBSEnv) else config_or_env
    for p in PROBLEMS.values():
        if isinstance(config, p.config_class):
            return p
    allowed = ", ".join(p.config_class.__name__ for p in PROBLEMS.values())
    raise TypeError(f"config must be one of {allowed}, got {type(config).__name__}")
