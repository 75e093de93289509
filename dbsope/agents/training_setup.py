"""What identifies an RL training run and its checkpoints (paper §5.1; mdp.md §5-6, §8): the sizes
(``TrainingConfig``, profiles), the named agent configs of each problem, the environment a run trains on, the
seeding (SeedSequence spawn keys 7: training brains, 8: exploration, 9: agent weights and minibatches) and the
cache-key config of a checkpoint.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from dbsope.agents import actor_critic, dqn
from dbsope.config import KEY_NEUTRAL, resolve, to_dict
from dbsope.envs.core import EnvConfig
from dbsope.envs.rewards import RewardConfig
from dbsope.problems import PROBLEM_NAMES, control_problem

Problem = Literal["pattern", "frequency"]
PROBLEMS: tuple[str, ...] = PROBLEM_NAMES
ARTIFACT_KIND = "rl_checkpoint"
Agent = actor_critic.ActorCriticAgent | dqn.DQNAgent
AgentConfig = actor_critic.ActorCriticConfig | dqn.DQNConfig

CURVE_FIELDS: tuple[str, ...] = (
    "episode",
    "return_discounted",
    "return_undiscounted",
    "reward_mean",
    "qoc_reward_mean",
    "frac_r_a",
    "e_bar_mean",
    "beta_bar_mean_mv2",
    "pulse_hz_mean",
    "loss_mean",
    "n_updates",
    "wall_s",
    "env_s",
    "agent_s",
)
"""Per-episode learning-curve columns (means over the controller's brains and steps; times of the whole batch)."""

_TRAIN_BRAIN, _EXPLORE, _TORCH = 7, 8, 9


@dataclass(frozen=True)
class TrainingConfig:
    """Sizes of one training run (profiles in ``PROFILES``; paper §5.1: 50 episodes × 200 steps)."""

    n_episodes: int
    horizon: int
    brains_per_controller: int = 1
    """Brains (episodes in parallel) each controller trains on per episode."""
    simulator: Literal["bgm", "synthetic"] = "bgm"
    xi_beta_mv2: float = float("nan")
    """ξ_β; NaN means the calibrated value (``dbsope.envs.calibration``)."""
    warmup_windows: int = 1
    precision: Literal["float64", "float32"] = field(default="float64", metadata=KEY_NEUTRAL)
    """The BGM kernel's arithmetic (``dbsope.envs.core.EnvConfig.precision``; float32 is the opt-in fast kernel)."""

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or self.horizon < 1 or self.brains_per_controller < 1:
            raise ValueError(
                "n_episodes, horizon and brains_per_controller must be >= 1, got "
                f"{self.n_episodes}, {self.horizon}, {self.brains_per_controller}"
            )
        if self.simulator not in ("bgm", "synthetic"):
            raise ValueError(f"simulator must be 'bgm' or 'synthetic', got {self.simulator!r}")


PROFILES = {
    "smoke": {"n_episodes": 2, "horizon": 3},
    "paper": {"n_episodes": 50, "horizon": 200},
}


def training_config(profile: str = "smoke", **overrides: Any) -> TrainingConfig:
    """The ``TrainingConfig`` of a profile with optional per-field overrides (None: from the profile)."""
    return resolve(TrainingConfig, PROFILES, profile, overrides=overrides)


def config_names(problem: str) -> list[str]:
    """The four named configs of a problem, in the paper's order (π_1 … π_4)."""
    return control_problem(problem).config_names()


def agent_config(problem: str, config_name: str) -> AgentConfig:
    return control_problem(problem).agent_config(config_name)  # type: ignore[no-any-return]


def env_config(problem: str, training: TrainingConfig, n_threads: int | None = None) -> EnvConfig:
    """The environment of a training run (mdp.md §1-4 defaults; horizon and simulator from ``training``)."""
    kw = dict(
        horizon=training.horizon,
        simulator=training.simulator,
        warmup_windows=training.warmup_windows,
        reward=RewardConfig(xi_beta_mv2=training.xi_beta_mv2),
        n_threads=n_threads,
        precision=training.precision,
    )
    return control_problem(problem).env_config(**kw)


def controller_tag(config_name: str) -> int:
    """A stable integer for a config name (its CRC-32), used in SeedSequence spawn keys."""
    return zlib.crc32(config_name.encode())


def training_brain_seeds(seed: int, episode: int, n_brains: int) -> np.ndarray:
    """Brain seeds of training episode ``episode`` (0-based) of run ``seed``; shared by every controller."""
    return np.array(
        [
            int(
                np.random.SeedSequence(seed, spawn_key=(_TRAIN_BRAIN, episode, b)).generate_state(1, np.uint64)[0]
                >> np.uint64(1)
            )
            for b in range(n_brains)
        ],
        dtype=np.int64,
    )


def exploration_rng(seed: int, config_name: str, episode: int) -> np.random.Generator:
    """The exploration stream of one controller in one training episode (independent of brains and weights)."""
    return np.random.default_rng(
        np.random.SeedSequence(seed, spawn_key=(_EXPLORE, controller_tag(config_name), episode))
    )


def agent_seed_sequence(seed: int, config_name: str) -> np.random.SeedSequence:
    """The stream of a controller's initial weights and minibatches: SeedSequence(seed, (9, tag))."""
    return np.random.SeedSequence(seed, spawn_key=(_TORCH, controller_tag(config_name)))


def new_agent(
    problem: str, config_name: str, seed: int, state_scale: tuple[float, float], *, env_gamma: float
) -> Agent:
    """A fresh agent for a named config; weights and minibatches from ``agent_seed_sequence``. The agent
    discounts as the environment it acts in (``env_gamma``, ``check_gamma``)."""
    cfg = agent_config(problem, config_name)
    check_gamma(cfg, env_gamma, config_name)
    return control_problem(problem).make_agent(cfg, state_scale, agent_seed_sequence(seed, config_name))  # type: ignore[no-any-return]


def check_gamma(agent_cfg: Any, env_gamma: float, name: str) -> None:
    """The agent's TD targets must discount with the MDP's γ (paper §3: γ = 0.5), else its values mean nothing."""
    if agent_cfg.gamma != env_gamma:
        raise ValueError(
            f"agent config {name!r} has gamma={agent_cfg.gamma}, the environment's gamma is {env_gamma}; "
            "they must be equal"
        )


def state_scale_of(reward: RewardConfig) -> tuple[float, float]:
    """Network input scaling (ξ_e, ξ_β): the thresholds, so both state rows are O(1)."""
    return (float(reward.xi_e), float(reward.xi_beta_mv2))


def checkpoint_config(
    problem: str,
    config_name: str,
    env_cfg: EnvConfig,
    reward: RewardConfig,
    brains_per_controller: int,
    seed: int,
    episode: int,
) -> dict[str, Any]:
    """The cache-key config of a controller after ``episode`` (1-based) training episodes."""
    keyed_env = dataclasses.replace(env_cfg, n_threads=None, reward=reward)
    return {
        "problem": problem,
        "config_name": config_name,
        "agent": to_dict(agent_config(problem, config_name)),
        "env": to_dict(keyed_env),
        "env_class": type(env_cfg).__name__,
        "brains_per_controller": int(brains_per_controller),
        "seed": int(seed),
        "episode": int(episode),
    }
