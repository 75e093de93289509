"""Experiment 5.1, simulation half: the 20 target and 4 behaviour policies, the behaviour data and the ground truth
(paper §5.1, eq. 26; mdp.md §5-6).

Policies are described by ``PolicySpec`` (a frozen, picklable config naming the ``rl_checkpoint`` artifacts it is
built from, so a task can be shipped to a worker and its cache key changes when a controller is retrained):

- the trained target π_i: the actor-critic / DQN of config i after ``target_episode`` training episodes, target
  form (greedy DQN; Gaussian-smoothed actor, σ = 0.1) — ``c = 1``;
- the behaviour μ_i: the same run's checkpoint after ``behaviour_episode`` episodes, behaviour form (ε-greedy,
  ε = 0.1; actor + N(0, 0.1²I)) — ``c = 0``; ``behaviour_exploration`` sets another ε (DQN) or σ (actor) for μ_i,
  ``behaviour_periodic_weight`` w mixes the periodic 45 Hz pattern (same σ) into a pattern μ_i per step;
- the synthetic target π_{i,c} = c·π_i + (1 − c)·μ_i (eq. 26), c ∈ {.2, .4, .6, .8}.

Two simulation stages, each a list of independent tasks (``dbsope.parallel.map_cached``, one cache artifact each):

- ``BehaviourDataTask``: μ_i for ``n_episodes`` BGM episodes of ``horizon`` steps, logged with exact
  log-propensities (``dbsope.envs.rollout``), artifact kind ``ope_behaviour_data`` (``trajectories.npz`` + sidecar);
- ``GroundTruthTask``: one policy for ``n_episodes`` BGM episodes truncated at T_gt (mdp.md §6: the smallest T with
  γ^T·max|r|/(1 − γ) ≤ tolerance, 15 at γ = 0.5), artifact kind ``ope_ground_truth`` (per-episode rewards and the
  mean discounted return with its standard error). Every policy is evaluated on the same brains (common random
  numbers), so differences between targets are not brain-to-brain noise.

Episode i of a rollout depends only on (seed, i), so results do not depend on ``batch_size`` or the executor.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dbsope import cache, paths, versions
from dbsope.agents import training as tr
from dbsope.agents.mixture import MixturePolicy
from dbsope.agents.open_loop import FixedPattern, evenly_spaced_pattern
from dbsope.config import KEY_NEUTRAL
from dbsope.envs.calibration import resolved_reward
from dbsope.envs.core import FrequencyEnvConfig, PatternEnvConfig, make_env
from dbsope.envs.rollout import rollout
from dbsope.policy import Policy
from dbsope.problems import control_problem, problem_of

EnvConfigT = PatternEnvConfig | FrequencyEnvConfig
BEHAVIOUR_DATA_KIND = "ope_behaviour_data"
GROUND_TRUTH_KIND = "ope_ground_truth"
TRAJECTORIES_FILE = "trajectories.npz"
GROUND_TRUTH_FILE = "ground_truth.npz"
STAGE_VERSION = versions.OPE_SIMULATION_STAGE
"""Bumped in ``dbsope.versions`` when this module's simulated output changes (the simulator's version is added)."""

Role = Literal["target", "synthetic", "behaviour"]


@dataclass(frozen=True)
class PolicySpec:
    """One policy of Experiment 5.1, built from the ``rl_checkpoint`` artifacts named by ``target_key`` and
    ``behaviour_key`` (``c = 1``: π_i; ``c = 0``: μ_i; otherwise π_{i,c} of eq. 26)."""

    problem: Literal["pattern", "frequency"]
    training: tr.TrainingConfig
    train_seed: int
    config_name: str
    target_episode: int
    behaviour_episode: int
    c: float
    target_key: str
    behaviour_key: str
    behaviour_exploration: float | None = None
    """μ_i's ε (frequency, ε-greedy DQN) or σ (pattern, Gaussian score noise); None: the agent's (0.1,
    mdp.md §5)."""
    behaviour_periodic_weight: float = dataclasses.field(default=0.0, metadata=KEY_NEUTRAL)
    """w (pattern only): μ_i = w·(periodic 45 Hz pattern + the same score noise) + (1 − w)·(the checkpoint's
    behaviour form), a per-step mixture with exact propensities; 0: the checkpoint alone."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.c <= 1.0:
            raise ValueError(f"PolicySpec.c must be in [0, 1], got {self.c}")
        check_exploration(self.problem, self.behaviour_exploration)
        check_periodic_weight(self.problem, self.behaviour_periodic_weight)
        if not 1 <= self.behaviour_episode <= self.target_episode:
            raise ValueError(
                "PolicySpec needs 1 <= behaviour_episode <= target_episode, got "
                f"{self.behaviour_episode} and {self.target_episode}"
            )

    @property
    def role(self) -> Role:
        return "target" if self.c == 1.0 else "behaviour" if self.c == 0.0 else "synthetic"

    @property
    def name(self) -> str:
        if self.role == "target":
            return f"{self.config_name}@{self.target_episode}"
        if self.role == "behaviour":
            symbol = control_problem(self.problem).exploration_symbol
            extras = [] if self.behaviour_exploration is None else [f"{symbol}={self.behaviour_exploration:g}"]
            if self.behaviour_periodic_weight > 0:
                extras.append(f"periodic={self.behaviour_periodic_weight:g}")
            return f"{self.config_name}@{self.behaviour_episode}({','.join(['mu', *extras])})"
        return f"{self.config_name}_c{self.c:g}"


def check_exploration(problem: str, exploration: float | None) -> None:
    """``behaviour_exploration``: None, an ε in [0, 1] (frequency) or a σ > 0 (pattern)."""
    control_problem(problem).check_exploration(exploration)


def check_periodic_weight(problem: str, weight: float) -> None:
    """``behaviour_periodic_weight``: 0 (any problem) or a w in (0, 1] (pattern only)."""
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"behaviour_periodic_weight must be in [0, 1], got {weight}")
    if weight > 0 and not control_problem(problem).mixes_periodic_pattern:
        raise ValueError(f"behaviour_periodic_weight applies to the pattern problem only, got {weight} for {problem!r}")


def checkpoint_key(
    problem: str,
    config_name: str,
    training: tr.TrainingConfig,
    train_seed: int,
    episode: int,
    data_dir: str | Path | None = None,
) -> str:
    """The cache key of a training checkpoint (computed from its config; the artifact need not exist)."""
    env_cfg = tr.env_config(problem, training)
    cfg = tr.checkpoint_config(
        problem,
        config_name,
        env_cfg,
        resolved_reward(env_cfg, data_dir),
        training.brains_per_controller,
        train_seed,
        episode,
    )
    return cache.Cache(data_dir).key(tr.ARTIFACT_KIND, cfg)


def policy_specs(
    problem: Literal["pattern", "frequency"],
    training: tr.TrainingConfig,
    train_seed: int,
    target_episode: int,
    behaviour_episode: int,
    mixture_weights: tuple[float, ...],
    data_dir: str | Path | None = None,
    behaviour_exploration: float | None = None,
    behaviour_periodic_weight: float = 0.0,
) -> tuple[list[PolicySpec], list[PolicySpec]]:
    """(targets, behaviours): the 4 trained targets, then for each i its synthetic targets in ``mixture_weights``
    order (4 + 16 = 20 at the paper's settings); and μ_1..μ_4 (§5.1, eq. 26), μ_i with ``behaviour_exploration``
    and ``behaviour_periodic_weight``."""
    if any(not 0.0 < c < 1.0 for c in mixture_weights):
        raise ValueError(f"mixture_weights must lie strictly in (0, 1), got {mixture_weights}")
    names = tr.config_names(problem)
    keys = {
        n: (
            checkpoint_key(problem, n, training, train_seed, target_episode, data_dir),
            checkpoint_key(problem, n, training, train_seed, behaviour_episode, data_dir),
        )
        for n in names
    }

    def spec(n: str, c: float) -> PolicySpec:
        return PolicySpec(
            problem,
            training,
            train_seed,
            n,
            target_episode,
            behaviour_episode,
            c,
            *keys[n],
            behaviour_exploration=None if c == 1.0 else behaviour_exploration,
            behaviour_periodic_weight=0.0 if c == 1.0 else behaviour_periodic_weight,
        )

    targets = [spec(n, 1.0) for n in names] + [spec(n, c) for n in names for c in mixture_weights]
    return targets, [spec(n, 0.0) for n in names]


def build_policy(spec: PolicySpec, data_dir: str | Path | None = None) -> Policy:
    """The ``dbsope.policy`` Policy of ``spec``, loaded from its checkpoints (which must match the spec's keys)."""
    root = str(paths.data_dir(data_dir))
    if spec.role == "behaviour":
        return _behaviour_policy(spec, root)
    target = _checkpoint_policy(
        spec.problem,
        spec.training,
        spec.train_seed,
        spec.config_name,
        spec.target_episode,
        spec.target_key,
        "target",
        root,
    )
    if spec.role == "target":
        return target
    return MixturePolicy(target, _behaviour_policy(spec, root), spec.c, name=spec.name)


def _behaviour_policy(spec: PolicySpec, root: str) -> Policy:
    """μ_i: the checkpoint's behaviour form, mixed with the periodic pattern when ``behaviour_periodic_weight`` > 0."""
    checkpoint = _checkpoint_policy(
        spec.problem,
        spec.training,
        spec.train_seed,
        spec.config_name,
        spec.behaviour_episode,
        spec.behaviour_key,
        "behaviour",
        root,
        spec.behaviour_exploration,
    )
    w = spec.behaviour_periodic_weight
    if w == 0:
        return checkpoint
    env = tr.env_config(spec.problem, spec.training)
    assert isinstance(env, PatternEnvConfig)
    pattern = evenly_spaced_pattern(env.n_pulses, env.n_slots)
    periodic = FixedPattern(pattern, sigma=checkpoint.sigma)  # type: ignore[attr-defined]
    return MixturePolicy(periodic, checkpoint, w, name=spec.name)


@functools.lru_cache(maxsize=64)
def _checkpoint_policy(
    problem: str,
    training: tr.TrainingConfig,
    train_seed: int,
    config_name: str,
    episode: int,
    key: str,
    form: str,
    data_dir: str,
    exploration: float | None = None,
) -> Policy:
    """One stored controller as a Policy (memoised per process: policies are stateless, randomness is passed in)."""
    agent, art = tr.load_checkpoint(
        problem, config_name, episode, seed=train_seed, training=training, data_dir=data_dir
    )
    if art.key != key:
        raise ValueError(
            f"checkpoint {config_name}@{episode} has key {art.key[:12]}, the spec expects {key[:12]}: "
            "rebuild the specs with policy_specs"
        )
    pol = agent.policy(form, exploration)
    pol.name = f"{config_name}@{episode}"
    return pol


def reward_bound(env: EnvConfigT) -> float:
    """max |r| of the MDP (eqs. 4, 13): max(r_a, |r_c|) plus, for frequency control, C times the top frequency."""
    return problem_of(env).reward_bound(env)


def truncation_steps(env: EnvConfigT, tolerance: float) -> int:
    """T_gt of mdp.md §6: the smallest T with γ^T·max|r|/(1 − γ) ≤ ``tolerance``."""
    from dbsope.ope.dlmdp import truncation_horizon

    return truncation_horizon(env.gamma, reward_bound(env), tolerance)


def tail_bound(env: EnvConfigT, n_steps: int) -> float:
    """γ^T·max|r|/(1 − γ): the largest possible discounted reward after step ``n_steps``."""
    return float(env.gamma**n_steps * reward_bound(env) / (1.0 - env.gamma))


def keyed_env(env: EnvConfigT, data_dir: str | Path | None) -> EnvConfigT:
    """The env config with its thresholds resolved (ξ_β calibrated in ``data_dir``, its value in the key) and no
    thread setting."""
    return dataclasses.replace(env, reward=resolved_reward(env, data_dir), n_threads=None)


def stage_seed(seed: int, *spawn_key: int) -> int:
    """A 63-bit integer seed of one stream of the experiment, from SeedSequence(seed, spawn_key)."""
    state = np.random.SeedSequence(seed, spawn_key=tuple(spawn_key)).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def simulation_code_version(env: EnvConfigT) -> str:
    return versions.ope_simulation(env.simulator, env.precision)


def brain_seconds(env: EnvConfigT, n_episodes: int, n_steps: int) -> float:
    """Simulated brain time of ``n_episodes`` episodes of ``n_steps`` windows plus the warm-up (s)."""
    return n_episodes * (env.warmup_windows + n_steps) * env.window_ms / 1000.0


# ---------------------------------------------------------------------------------------------------- behaviour data
@dataclass(frozen=True)
class BehaviourDataTask:
    """μ_i (``policy``, logged as behaviour id ``policy_id``) for ``n_episodes`` episodes of ``env.horizon`` steps,
    brains and exploration from ``seed`` (repetition ``repetition`` of §5.1)."""

    env: EnvConfigT
    policy: PolicySpec
    policy_id: int
    repetition: int
    seed: int
    n_episodes: int

    @property
    def brain_seconds(self) -> float:
        return brain_seconds(self.env, self.n_episodes, self.env.horizon)


def produce_behaviour_data(
    task: BehaviourDataTask, out: Path, *, data_dir: str | None = None, batch_size: int = 8
) -> dict[str, Any]:
    """``dbsope.parallel`` producer: the logged episodes as ``trajectories.npz`` (+ sidecar)."""
    env = make_env(task.env)
    policy = build_policy(task.policy, data_dir)
    with task_threads():
        traj = rollout(env, policy, task.n_episodes, seed=task.seed, batch_size=batch_size, policy_id=task.policy_id)
    traj.save(
        out / TRAJECTORIES_FILE,
        config=_plain(task),
        units={
            "rewards": "eq. 4/13 reward per 2-s window",
            "states": "running EI (1) and beta power (mV^2), 20 samples",
            "behavior_logp": "log-probability (frequency) or log-density of the score vector (pattern)",
        },
    )
    return {
        "brain_seconds": task.brain_seconds,
        "n_episodes": task.n_episodes,
        "policy": task.policy.name,
        "mean_return_discounted": float(traj.episode_returns().mean()),
    }


def load_behaviour_data(art: cache.Artifact) -> Any:
    from dbsope.data import Trajectories

    return Trajectories.load(art.file(TRAJECTORIES_FILE))


# ---------------------------------------------------------------------------------------------------- ground truth
@dataclass(frozen=True)
class GroundTruthTask:
    """J(π) of ``policy`` (eq. 6) from ``n_episodes`` BGM episodes truncated at ``n_steps`` = T_gt (mdp.md §6)."""

    env: EnvConfigT
    policy: PolicySpec
    seed: int
    n_episodes: int
    n_steps: int

    @property
    def brain_seconds(self) -> float:
        return brain_seconds(self.env, self.n_episodes, self.n_steps)


def produce_ground_truth(
    task: GroundTruthTask, out: Path, *, data_dir: str | None = None, batch_size: int = 8
) -> dict[str, Any]:
    """``dbsope.parallel`` producer: per-episode rewards (n, T_gt) and returns, their mean and standard error."""
    env = make_env(task.env)
    with task_threads():
        traj = rollout(
            env,
            build_policy(task.policy, data_dir),
            task.n_episodes,
            seed=task.seed,
            batch_size=batch_size,
            n_steps=task.n_steps,
        )
    returns = traj.episode_returns()
    value, stderr = float(returns.mean()), float(returns.std(ddof=1) / math.sqrt(len(returns)))
    cache.save_arrays(
        out / GROUND_TRUTH_FILE, {"rewards": traj.rewards, "returns_discounted": returns, "brain_seeds": traj.seeds}
    )
    cache.save_json(
        out / "summary.json",
        {
            "policy": task.policy.name,
            "role": task.policy.role,
            "value": value,
            "stderr": stderr,
            "n_episodes": task.n_episodes,
            "n_steps": task.n_steps,
            "tail_bound": tail_bound(task.env, task.n_steps),
            "units": "raw discounted return sum_t gamma^t r_t, gamma 0.5, truncated at n_steps (|tail| <= tail_bound)",
        },
    )
    return {"brain_seconds": task.brain_seconds, "value": value, "stderr": stderr}


@contextlib.contextmanager
def task_threads(n_threads: int | None = None) -> Iterator[None]:
    """Torch intra-op threads = ``n_threads`` (default: ``DBSOPE_THREADS``, which ``dbsope.parallel`` sets around
    every task from the executor's ``n_threads``; an in-process torch ignores OMP_NUM_THREADS once started) for the
    duration of a task, restored afterwards; nothing changes when neither is set."""
    import torch

    value = str(n_threads) if n_threads is not None else os.environ.get("DBSOPE_THREADS", "")
    if not value.isdigit() or int(value) < 1:
        yield
        return
    saved = torch.get_num_threads()
    torch.set_num_threads(int(value))
    try:
        yield
    finally:
        torch.set_num_threads(saved)


def _plain(obj: Any) -> dict[str, Any]:
    from dbsope.config import to_dict

    return to_dict(obj)
