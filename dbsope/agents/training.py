"""Training loops for the RL controllers over the batched environment (paper §3.1-3.2, §5.1; mdp.md §5-6, §8).

Several controllers (named configs of ``actor_critic.CONFIGS`` or ``dqn.CONFIGS``, any seeds) train together on
one ``dbsope.envs`` batch: controller c acts on its own ``brains_per_controller`` rows of the batch, so the
simulator advances all their brains in one call per window. After every episode each controller is stored as a
``dbsope.cache`` artifact of kind ``rl_checkpoint``::

    policy.pt       agent.weights(): the actor (pattern) or Q-network (frequency) (torch.load weights_only)
    episode.npz     this episode's transitions (raw states, policy actions, rewards, next states, log-propensities,
                    executed pulses / frequencies, brain seeds): the replay buffer is rebuilt from these on resume
    curve.npz       the learning curve of episodes 1..k (one row per episode, ``CURVE_FIELDS``)
    summary.json    problem, config, episode, state scale, thresholds, the last curve row

The key holds the problem, the config name and values, the environment config in force (horizon, simulator,
thresholds), ``brains_per_controller``, the seed and the episode number, not the number of episodes planned, so
the 10-episode checkpoint of a 50-episode run is the behaviour policy μ_i of §5.1 and a run can be extended.
The full learner state (critic, target networks, optimisers, torch generator: ~4× the policy's size) is needed
only to resume, so it is not kept per episode: one file per run, ``<data_dir>/rl_learner/<run key>.pt`` plus a
sha256 sidecar naming the checkpoint it belongs to, overwritten after every episode (keep ``data/rl_learner/``
out of version control). An interrupted run resumes from the last episode whose checkpoint and learner state
match and gives the same result as an uninterrupted one (exploration streams are per (seed, controller,
episode), brains per (seed, episode)); without a matching learner state (e.g. data/ copied without it) training
restarts from episode 0 and, being deterministic, rewrites the same checkpoints.

One call trains a whole profile, e.g. the paper's 4 configs × 50 episodes × 200 steps of one problem::

    runs = train_controllers("frequency", profile="paper", seed=0)
    policy = controller_policy("frequency", "dqn_aq1e-4", episode=10, profile="paper", form="behaviour")
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence, Union

import numpy as np
import torch

from dbsope import cache
from dbsope.agents import actor_critic, dqn
from dbsope.config import resolve, to_dict
from dbsope.data import Trajectories
from dbsope.envs.core import (DBSEnv, EnvConfig, FrequencyEnvConfig, PatternEnv, PatternEnvConfig, make_env,
                              resolved_reward)
from dbsope.envs.rewards import RewardConfig, qoc_reward, window_means
from dbsope.io import ChecksumError, atomic_write_bytes, atomic_write_json, read_verified, sha256_bytes
from dbsope.policy import Policy, project_scores

Problem = Literal["pattern", "frequency"]
PROBLEMS: tuple[str, ...] = ("pattern", "frequency")
ARTIFACT_KIND = "rl_checkpoint"
Agent = Union[actor_critic.ActorCriticAgent, dqn.DQNAgent]
AgentConfig = Union[actor_critic.ActorCriticConfig, dqn.DQNConfig]

CURVE_FIELDS: tuple[str, ...] = (
    "episode", "return_discounted", "return_undiscounted", "reward_mean", "qoc_reward_mean", "frac_r_a",
    "e_bar_mean", "beta_bar_mean_mv2", "pulse_hz_mean", "loss_mean", "n_updates", "wall_s", "env_s", "agent_s",
)  # fmt: skip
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

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or self.horizon < 1 or self.brains_per_controller < 1:
            raise ValueError("n_episodes, horizon and brains_per_controller must be >= 1, got "
                             f"{self.n_episodes}, {self.horizon}, {self.brains_per_controller}")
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
    return list(_module(problem).CONFIGS)


def agent_config(problem: str, config_name: str) -> AgentConfig:
    return _module(problem).get_config(config_name)


def _module(problem: str) -> Any:
    if problem not in PROBLEMS:
        raise ValueError(f"problem must be one of {list(PROBLEMS)}, got {problem!r}")
    return actor_critic if problem == "pattern" else dqn


def env_config(problem: str, training: TrainingConfig, n_threads: int | None = None) -> EnvConfig:
    """The environment of a training run (mdp.md §1-4 defaults; horizon and simulator from ``training``)."""
    kw = dict(horizon=training.horizon, simulator=training.simulator, warmup_windows=training.warmup_windows,
              reward=RewardConfig(xi_beta_mv2=training.xi_beta_mv2), n_threads=n_threads)  # fmt: skip
    return PatternEnvConfig(**kw) if _module(problem) is actor_critic else FrequencyEnvConfig(**kw)


def controller_tag(config_name: str) -> int:
    """A stable integer for a config name (its CRC-32), used in SeedSequence spawn keys."""
    return zlib.crc32(config_name.encode())


def training_brain_seeds(seed: int, episode: int, n_brains: int) -> np.ndarray:
    """Brain seeds of training episode ``episode`` (0-based) of run ``seed``; shared by every controller."""
    return np.array([int(np.random.SeedSequence(seed, spawn_key=(_TRAIN_BRAIN, episode, b)).generate_state(
        1, np.uint64)[0] >> np.uint64(1)) for b in range(n_brains)], dtype=np.int64)  # fmt: skip


def exploration_rng(seed: int, config_name: str, episode: int) -> np.random.Generator:
    """The exploration stream of one controller in one training episode (independent of brains and weights)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_EXPLORE, controller_tag(config_name),
                                                                         episode)))


def new_agent(problem: str, config_name: str, seed: int, state_scale: tuple[float, float], *,
              env_gamma: float) -> Agent:
    """A fresh agent for a named config; weights and minibatches from SeedSequence(seed, (torch, tag)). The agent
    discounts as the environment it acts in (``env_gamma``, ``check_gamma``)."""
    cfg = agent_config(problem, config_name)
    check_gamma(cfg, env_gamma, config_name)
    ss = np.random.SeedSequence(seed, spawn_key=(_TORCH, controller_tag(config_name)))
    return _module(problem).make_agent(cfg, state_scale, ss)


def check_gamma(agent_cfg: Any, env_gamma: float, name: str) -> None:
    """The agent's TD targets must discount with the MDP's γ (paper §3: γ = 0.5), else its values mean nothing."""
    if agent_cfg.gamma != env_gamma:
        raise ValueError(f"agent config {name!r} has gamma={agent_cfg.gamma}, the environment's gamma is {env_gamma}; "
                         "they must be equal")


def state_scale_of(reward: RewardConfig) -> tuple[float, float]:
    """Network input scaling (ξ_e, ξ_β): the thresholds, so both state rows are O(1)."""
    return (float(reward.xi_e), float(reward.xi_beta_mv2))


def checkpoint_config(problem: str, config_name: str, env_cfg: EnvConfig, reward: RewardConfig,
                      brains_per_controller: int, seed: int, episode: int) -> dict[str, Any]:
    """The cache-key config of a controller after ``episode`` (1-based) training episodes."""
    keyed_env = dataclasses.replace(env_cfg, n_threads=None, reward=reward)
    return {"problem": problem, "config_name": config_name, "agent": to_dict(agent_config(problem, config_name)),
            "env": to_dict(keyed_env), "env_class": type(env_cfg).__name__,
            "brains_per_controller": int(brains_per_controller), "seed": int(seed),
            "episode": int(episode)}  # fmt: skip


# ---------------------------------------------------------------------------------------------------- runs


@dataclass
class TrainingRun:
    """One controller's training: the agent after the last episode and its learning curve."""

    problem: str
    config_name: str
    seed: int
    agent: Agent
    curve: dict[str, np.ndarray]
    checkpoint_keys: list[str] = field(default_factory=list)
    """Cache keys of the checkpoints after episodes 1..n."""
    resumed_from: int = 0
    """Episodes restored from the cache (checkpoints + learner state) instead of trained in this call."""


@dataclass
class _Controller:
    name: str
    agent: Agent
    curve: dict[str, list[float]]
    start: int
    keys: list[str]


def train_controllers(
    problem: str,
    config_name: str | Sequence[str] | None = None,
    profile: str = "smoke",
    seed: int = 0,
    *,
    training: TrainingConfig | None = None,
    data_dir: str | Path | None = None,
    fresh: bool = False,
    n_threads: int | None = None,
    progress: bool = False,
) -> dict[str, TrainingRun]:
    """Train ``config_name`` (one name, several, or None for the problem's four) of ``problem`` together on one
    batch of brains.

    Each controller resumes from its last stored checkpoint (``fresh``: retrain from scratch, replacing them);
    returns the runs by config name. ``training`` overrides the profile's ``TrainingConfig``.
    """
    training = training or training_config(profile)
    if config_name is None:
        names = config_names(problem)
    else:
        names = [config_name] if isinstance(config_name, str) else list(config_name)
    for n in names:
        agent_config(problem, n)
    if len(set(names)) != len(names):
        raise ValueError(f"config names must be distinct, got {names}")
    env_cfg = env_config(problem, training, n_threads)
    env = make_env(env_cfg, resolved_reward(env_cfg, data_dir))
    store = cache.Cache(data_dir)
    with contextlib.ExitStack() as held:  # one run per controller at a time: a second identical run waits, then loads
        run_keys = [store.key("rl_learner", checkpoint_config(problem, n, env.config, env.reward_config,
                                                              training.brains_per_controller, seed, 0)) for n in names]
        for key in sorted(run_keys):
            held.enter_context(store.lock(f"train-{key}"))
        ctrls = [_restore(store, problem, n, env, training, seed, fresh) for n in names]
        for start in sorted({c.start for c in ctrls}):
            group = [c for c in ctrls if c.start == start]
            if start < training.n_episodes:
                _train_group(store, problem, group, env, training, seed, start, progress)
    runs = {}
    for c in ctrls:
        curve = {k: np.asarray(v) for k, v in c.curve.items()}
        runs[c.name] = TrainingRun(problem, c.name, seed, c.agent, curve, c.keys, resumed_from=c.start)
    return runs


def _restore(store: cache.Cache, problem: str, name: str, env: DBSEnv, training: TrainingConfig, seed: int,
             fresh: bool) -> _Controller:
    """A controller at its last resumable episode (≤ n_episodes), the replay buffer rebuilt from the stored
    episodes: the last episode j whose checkpoint is stored and matches the run's learner state, else 0.

    A run whose final checkpoint is stored is finished even without a matching learner state (data/ copied or
    pruned by ``prune_checkpoints``): it is loaded, not retrained, and its agent holds the policy weights only."""
    agent = new_agent(problem, name, seed, state_scale_of(env.reward_config), env_gamma=env.config.gamma)
    cfgs = [checkpoint_config(problem, name, env.config, env.reward_config, training.brains_per_controller, seed, ep)
            for ep in range(1, training.n_episodes + 1)]  # fmt: skip
    keys: list[str] = []
    if not fresh:
        for cfg in cfgs:
            if not store.exists(ARTIFACT_KIND, cfg):
                break
            keys.append(store.key(ARTIFACT_KIND, cfg))
    curve: dict[str, list[float]] = {k: [] for k in CURVE_FIELDS}
    learner = _read_learner(store, problem, name, env, training, seed)
    start = 0
    if learner is not None and 1 <= learner[0] <= len(keys) and keys[learner[0] - 1] == learner[1]:
        start = learner[0]
        agent.load_state_dict(learner[2])
        art = store.load_key(ARTIFACT_KIND, keys[start - 1])
        curve = {k: v.tolist() for k, v in art.arrays("curve.npz").items()}
        for key in keys[:start]:
            _observe_episode(agent, store.load_key(ARTIFACT_KIND, key).arrays("episode.npz"))
    elif not fresh and store.exists(ARTIFACT_KIND, cfgs[-1]):
        art = store.load(ARTIFACT_KIND, cfgs[-1])
        agent.load_weights(_load_weights(art))
        curve = {k: v.tolist() for k, v in art.arrays("curve.npz").items()}
        return _Controller(name, agent, curve, training.n_episodes, [store.key(ARTIFACT_KIND, c) for c in cfgs])
    return _Controller(name, agent, curve, start, keys[:start])


def learner_path(store: cache.Cache, problem: str, name: str, env: DBSEnv, training: TrainingConfig,
                 seed: int) -> Path:
    """``<data_dir>/rl_learner/<run key>.pt``: the full learner state of a run's last episode (for resuming)."""
    run_cfg = checkpoint_config(problem, name, env.config, env.reward_config, training.brains_per_controller, seed, 0)
    return store.root / "rl_learner" / f"{store.key('rl_learner', run_cfg)}.pt"


def _write_learner(store: cache.Cache, problem: str, c: _Controller, env: DBSEnv, training: TrainingConfig,
                   seed: int, episode: int, checkpoint_key: str) -> None:
    buf = io.BytesIO()
    torch.save(c.agent.state_dict(), buf)
    payload = buf.getvalue()
    path = learner_path(store, problem, c.name, env, training, seed)
    atomic_write_bytes(path, payload)
    atomic_write_json(path.with_name(path.name + ".json"), {"episode": episode, "checkpoint_key": checkpoint_key,
                                                           "sha256": sha256_bytes(payload), "config_name": c.name})


def _read_learner(store: cache.Cache, problem: str, name: str, env: DBSEnv, training: TrainingConfig,
                  seed: int) -> tuple[int, str, dict[str, Any]] | None:
    """(episode, checkpoint key, state) of the run's stored learner state, or None if absent or corrupt."""
    path = learner_path(store, problem, name, env, training, seed)
    side = path.with_name(path.name + ".json")
    if not (path.is_file() and side.is_file()):
        return None
    try:
        meta = json.loads(side.read_text())
        state = torch.load(io.BytesIO(read_verified(path, meta["sha256"])), weights_only=True)
    except (ChecksumError, ValueError, KeyError, RuntimeError):
        return None
    return int(meta["episode"]), str(meta["checkpoint_key"]), state


def _load_weights(art: cache.Artifact) -> dict[str, Any]:
    return torch.load(io.BytesIO(art.read_bytes("policy.pt")), weights_only=True)


def _observe_episode(agent: Agent, ep: dict[str, np.ndarray]) -> None:
    """Feed a stored episode's transitions to the replay buffer in the order training added them (step-major)."""
    nb, T = ep["rewards"].shape
    for t in range(T):
        agent.observe(ep["states"][:, t], ep["actions"][:, t], ep["rewards"][:, t], ep["next_states"][:, t])


def _train_group(store: cache.Cache, problem: str, group: list[_Controller], env: DBSEnv, training: TrainingConfig,
                 seed: int, start: int, progress: bool) -> None:
    nb = training.brains_per_controller
    rows = [slice(i * nb, (i + 1) * nb) for i in range(len(group))]
    episodes = range(start, training.n_episodes)
    if progress:
        from dbsope.config import progress as bar

        episodes = bar(episodes, desc=f"{problem} episodes", unit="ep")
    for ep in episodes:
        t_wall = time.perf_counter()
        brain_seeds = training_brain_seeds(seed, ep, nb)
        t0 = time.perf_counter()
        s = env.reset(np.tile(brain_seeds, len(group)))
        env_s = time.perf_counter() - t0
        agent_s = 0.0
        rngs = [exploration_rng(seed, c.name, ep) for c in group]
        T, B = training.horizon, env.n_brains
        log = _EpisodeLog(T, B, s.shape[1:], problem)
        losses: list[list[float]] = [[] for _ in group]
        for t in range(T):
            t0 = time.perf_counter()
            acts, logps = [], []
            for c, r, rng in zip(group, rows, rngs):
                a, lp = c.agent.act(s[r], rng)
                acts.append(a)
                logps.append(lp)
            a = np.concatenate(acts)
            executed = project_scores(a, env.config.n_pulses) if isinstance(env, PatternEnv) else a
            t1 = time.perf_counter()
            res = env.step(executed)
            t2 = time.perf_counter()
            log.record(t, s, a, np.concatenate(logps), executed, res)
            for i, (c, r) in enumerate(zip(group, rows)):
                c.agent.observe(s[r], a[r], res.rewards[r], res.states[r])
                for _ in range(c.agent.cfg.updates_per_step):
                    out = c.agent.update()
                    if out is not None:
                        losses[i].append(next(iter(out.values())))
            s = res.states
            env_s += t2 - t1
            agent_s += (t1 - t0) + (time.perf_counter() - t2)
        wall = time.perf_counter() - t_wall
        for i, (c, r) in enumerate(zip(group, rows)):
            row = log.curve_row(r, env, ep + 1, losses[i], c.agent.n_updates, wall, env_s, agent_s)
            for k in CURVE_FIELDS:
                c.curve[k].append(row[k])
            c.keys.append(_save_checkpoint(store, problem, c, env, training, seed, ep + 1,
                                           log.episode_arrays(r, brain_seeds)))  # fmt: skip
            _write_learner(store, problem, c, env, training, seed, ep + 1, c.keys[-1])


class _EpisodeLog:
    """The transitions of one episode for the whole batch."""

    def __init__(self, T: int, B: int, state_shape: tuple[int, ...], problem: str) -> None:
        self.states = np.zeros((B, T, *state_shape), dtype=np.float32)
        self.next_states = np.zeros_like(self.states)
        self.rewards = np.zeros((B, T))
        self.logp = np.zeros((B, T))
        self.e_bar = np.zeros((B, T))
        self.beta_bar = np.zeros((B, T))
        self.n_pulses = np.zeros((B, T), dtype=np.int64)
        self.actions: np.ndarray | None = None
        self.executed: np.ndarray | None = None

    def record(self, t: int, s: np.ndarray, a: np.ndarray, logp: np.ndarray, executed: np.ndarray, res: Any) -> None:
        if self.actions is None:
            B, T = self.rewards.shape
            self.actions = np.zeros((B, T, *a.shape[1:]), dtype=a.dtype)
            self.executed = np.zeros((B, T, *executed.shape[1:]), dtype=executed.dtype)
        assert self.executed is not None
        self.states[:, t], self.next_states[:, t], self.rewards[:, t] = s, res.states, res.rewards
        self.actions[:, t], self.executed[:, t], self.logp[:, t] = a, executed, logp
        self.e_bar[:, t], self.beta_bar[:, t] = res.info["e_bar"], res.info["beta_bar"]
        self.n_pulses[:, t] = res.info["n_pulses"]

    def episode_arrays(self, r: slice, brain_seeds: np.ndarray) -> dict[str, np.ndarray]:
        assert self.actions is not None and self.executed is not None
        return {"states": self.states[r], "actions": self.actions[r], "rewards": self.rewards[r],
                "next_states": self.next_states[r], "behavior_logp": self.logp[r], "env_actions": self.executed[r],
                "e_bar": self.e_bar[r], "beta_bar_mv2": self.beta_bar[r], "n_pulses": self.n_pulses[r],
                "brain_seeds": brain_seeds}  # fmt: skip

    def curve_row(self, r: slice, env: DBSEnv, episode: int, losses: list[float], n_updates: int, wall: float,
                  env_s: float, agent_s: float) -> dict[str, float]:
        rew = self.rewards[r]
        T = rew.shape[1]
        disc = env.config.gamma ** np.arange(T)
        qoc = qoc_reward(self.e_bar[r], self.beta_bar[r], env.reward_config)
        return {
            "episode": float(episode), "return_discounted": float((rew @ disc).mean()),
            "return_undiscounted": float(rew.sum(axis=1).mean()), "reward_mean": float(rew.mean()),
            "qoc_reward_mean": float(qoc.mean()), "frac_r_a": float(np.mean(qoc == env.reward_config.r_a)),
            "e_bar_mean": float(self.e_bar[r].mean()), "beta_bar_mean_mv2": float(self.beta_bar[r].mean()),
            "pulse_hz_mean": float(self.n_pulses[r].mean() / (env.config.window_ms / 1000.0)),
            "loss_mean": float(np.mean(losses)) if losses else float("nan"), "n_updates": float(n_updates),
            "wall_s": wall, "env_s": env_s, "agent_s": agent_s,
        }  # fmt: skip


def _save_checkpoint(store: cache.Cache, problem: str, c: _Controller, env: DBSEnv, training: TrainingConfig,
                     seed: int, episode: int, ep_arrays: dict[str, np.ndarray]) -> str:
    cfg = checkpoint_config(problem, c.name, env.config, env.reward_config, training.brains_per_controller, seed,
                            episode)  # fmt: skip

    def compute(out: Path) -> dict[str, Any]:
        buf = io.BytesIO()
        torch.save(c.agent.weights(), buf)
        (out / "policy.pt").write_bytes(buf.getvalue())
        cache.save_arrays(out / "episode.npz", ep_arrays)
        cache.save_arrays(out / "curve.npz", {k: np.asarray(v, dtype=np.float64) for k, v in c.curve.items()})
        last = {k: v[-1] for k, v in c.curve.items()}
        cache.save_json(out / "summary.json", {
            "problem": problem, "config_name": c.name, "episode": episode, "seed": seed,
            "agent_config": to_dict(c.agent.cfg), "state_scale": list(c.agent.state_scale),
            "reward_in_force": to_dict(env.reward_config), "last_episode": _finite(last),
            "units": {"beta_bar_mean_mv2": "mV^2", "pulse_hz_mean": "Hz", "wall_s": "s", "returns": "raw sums"},
        })  # fmt: skip
        return {"episode": episode, "return_discounted": _finite(last)["return_discounted"]}

    return store.get_or_compute(ARTIFACT_KIND, cfg, compute, fresh=True).key


def _finite(d: dict[str, float]) -> dict[str, float | None]:
    return {k: (float(v) if math.isfinite(v) else None) for k, v in d.items()}


# ---------------------------------------------------------------------------------------------------- loading


def load_checkpoint(problem: str, config_name: str, episode: int | None = None, profile: str = "smoke",
                    seed: int = 0, *, training: TrainingConfig | None = None,
                    data_dir: str | Path | None = None) -> tuple[Agent, cache.Artifact]:
    """The agent stored after ``episode`` (default: the profile's last) training episodes, and its artifact.

    Only the policy's weights are loaded (actor or Q-network): enough to act, not to continue training.

    A ``dbsope.cache.CacheMiss`` names what to run when the checkpoint is not stored.
    """
    training = training or training_config(profile)
    ep = training.n_episodes if episode is None else int(episode)
    if not 1 <= ep:
        raise ValueError(f"episode must be >= 1, got {episode}")
    env_cfg = env_config(problem, training)
    reward = resolved_reward(env_cfg, data_dir)
    cfg = checkpoint_config(problem, config_name, env_cfg, reward, training.brains_per_controller, seed, ep)
    store = cache.Cache(data_dir)
    try:
        art = store.load(ARTIFACT_KIND, cfg)
    except cache.CacheMiss as e:
        raise cache.CacheMiss(f"{e}; train it with train_controllers({problem!r}, [{config_name!r}], "
                              f"profile={profile!r}, seed={seed})") from None
    agent = new_agent(problem, config_name, seed, state_scale_of(reward), env_gamma=env_cfg.gamma)
    agent.load_weights(_load_weights(art))
    return agent, art


def controller_policy(problem: str, config_name: str, episode: int | None = None, profile: str = "smoke",
                      seed: int = 0, form: str = "target", *, training: TrainingConfig | None = None,
                      data_dir: str | Path | None = None, train_if_missing: bool = False) -> Policy:
    """A stored controller as a ``dbsope.policy`` Policy (mdp.md §5).

    ``form``: "behaviour" (DQN ε-greedy ε = 0.1; actor + N(0, 0.1²I)) or "target" (DQN greedy; the same
    Gaussian-smoothed actor). E.g. μ_i = ``controller_policy(p, name, episode=10, form="behaviour")``.
    ``train_if_missing``: train (resuming) up to the profile's episodes when the checkpoint is not stored.
    """
    try:
        agent, _ = load_checkpoint(problem, config_name, episode, profile, seed, training=training,
                                   data_dir=data_dir)  # fmt: skip
    except cache.CacheMiss:
        if not train_if_missing:
            raise
        train_controllers(problem, [config_name], profile, seed, training=training, data_dir=data_dir)
        agent, _ = load_checkpoint(problem, config_name, episode, profile, seed, training=training,
                                   data_dir=data_dir)  # fmt: skip
    pol = agent.policy(form)
    pol.name = f"{config_name}@{episode or 'final'}"
    return pol


def learning_curve(problem: str, config_name: str, episode: int | None = None, profile: str = "smoke",
                   seed: int = 0, *, training: TrainingConfig | None = None,
                   data_dir: str | Path | None = None) -> dict[str, np.ndarray]:
    """The learning curve stored with a checkpoint (rows: episodes 1..episode; columns ``CURVE_FIELDS``)."""
    _, art = load_checkpoint(problem, config_name, episode, profile, seed, training=training, data_dir=data_dir)
    return art.arrays("curve.npz")


# ---------------------------------------------------------------------------------------------------- evaluation


def evaluate_policy(env: DBSEnv, policy: Policy, n_episodes: int, seed: int, n_steps: int | None = None,
                    batch_size: int = 8) -> dict[str, float]:
    """Mean return (eq. 5, raw discounted and undiscounted), mean pulse frequency, ē and β̄ of ``policy``."""
    from dbsope.envs.rollout import rollout

    data = rollout(env, policy, n_episodes, seed=seed, batch_size=batch_size, n_steps=n_steps)
    e_bar, beta_bar = window_means(data.next_states)
    qoc = qoc_reward(e_bar, beta_bar, env.reward_config)
    pulses = pulses_per_window(env, data)
    return {
        "return_discounted": float(data.episode_returns().mean()),
        "return_discounted_std": float(data.episode_returns().std()),
        "return_undiscounted": float(data.rewards.sum(axis=1).mean()),
        "qoc_return_discounted": float((qoc @ (env.config.gamma ** np.arange(qoc.shape[1]))).mean()),
        "pulse_hz_mean": float(np.mean(pulses) / (env.config.window_ms / 1000.0)),
        "e_bar_mean": float(e_bar.mean()), "beta_bar_mean_mv2": float(beta_bar.mean()),
        "frac_r_a": float(np.mean(qoc == env.reward_config.r_a)), "n_episodes": n_episodes,
        "n_steps": int(data.horizon),
    }  # fmt: skip


def pulses_per_window(env: DBSEnv, data: Trajectories) -> np.ndarray:
    """(episodes, steps): the DBS pulses each window of a rollout delivered."""
    if isinstance(env, PatternEnv):
        return data.executed_actions.sum(axis=-1)
    freqs = np.asarray(env.config.freqs_hz)[data.actions]  # type: ignore[attr-defined]
    return freqs * env.config.window_ms / 1000.0


def baseline_policies() -> dict[str, Policy]:
    """The open-loop references of Must-show 2 on the frequency MDP: no DBS, periodic 45 Hz and 180 Hz."""
    from dbsope.agents.open_loop import NoStimulation, PeriodicFrequency

    return {"no DBS": NoStimulation(), "periodic 45 Hz": PeriodicFrequency(45.0),
            "periodic 180 Hz": PeriodicFrequency(180.0)}


@dataclass(frozen=True)
class EvaluationConfig:
    """Sizes of the final-controller evaluation of Must-show 2 (mdp.md §6: T_gt = 15 steps bounds the γ = 0.5 tail
    of the return by 1e-4)."""

    n_episodes: int = 10
    n_steps: int = 15
    seed: int = 20221
    """Seed of the evaluation brains (distinct from every training brain: those use spawn key 7)."""
    batch_size: int = 10


EVALUATION_PROFILES = {
    "smoke": {"n_episodes": 1, "n_steps": 1, "batch_size": 1},
    "paper": {},
}
"""Evaluation sizes per training profile (paper: the ``EvaluationConfig`` defaults)."""


def evaluation_config(profile: str) -> EvaluationConfig:
    """The evaluation sizes that go with a training profile (the defaults for a profile not listed)."""
    if profile not in EVALUATION_PROFILES:
        return EvaluationConfig()
    return resolve(EvaluationConfig, EVALUATION_PROFILES, profile)


def evaluate_controllers(problem: str, profile: str = "smoke", seed: int = 0, episode: int | None = None, *,
                         evaluation: EvaluationConfig | None = None, training: TrainingConfig | None = None,
                         data_dir: str | Path | None = None, fresh: bool = False) -> dict[str, Any]:
    """Mean return, mean pulse frequency, ē and β̄ of each of the problem's four stored controllers (target
    form) next to no DBS, periodic 45 Hz and 180 Hz, on the same evaluation brains; a cached ``rl_evaluation``
    artifact (``evaluation.json``) whose config names the evaluated checkpoints."""
    evaluation = evaluation or evaluation_config(profile)
    training = training or training_config(profile)
    env_cfg = env_config(problem, training)
    names = config_names(problem)
    policies: dict[str, Policy] = {}
    keys: dict[str, str] = {}
    for name in names:
        agent, art = load_checkpoint(problem, name, episode, profile, seed, training=training, data_dir=data_dir)
        policies[name], keys[name] = agent.policy("target"), art.key
    key_cfg = {"problem": problem, "checkpoints": keys, "evaluation": to_dict(evaluation)}

    def compute(out: Path) -> dict[str, Any]:
        horizon = max(env_cfg.horizon, evaluation.n_steps)
        env = make_env(dataclasses.replace(env_cfg, horizon=horizon), resolved_reward(env_cfg, data_dir))
        freq_cfg = dataclasses.replace(env_config("frequency", training), horizon=horizon)
        freq_env = make_env(freq_cfg, resolved_reward(freq_cfg, data_dir))
        rows: dict[str, Any] = {}
        for name, pol in policies.items():
            rows[name] = evaluate_policy(env, pol, evaluation.n_episodes, evaluation.seed, evaluation.n_steps,
                                         evaluation.batch_size)  # fmt: skip
        for name, pol in baseline_policies().items():
            rows[name] = {**evaluate_policy(freq_env, pol, evaluation.n_episodes, evaluation.seed,
                                            evaluation.n_steps, evaluation.batch_size),
                          "note": "frequency MDP (eq. 13 reward, C = 0.002/Hz); qoc_return_discounted is eq. 4"}
        cache.save_json(out / "evaluation.json", {
            "problem": problem, "rows": _finite_rows(rows), "checkpoints": keys,
            "reward_in_force": to_dict(env.reward_config), "evaluation": to_dict(evaluation),
            "units": {"returns": "raw discounted sums, gamma 0.5", "pulse_hz_mean": "Hz", "beta": "mV^2"},
        })  # fmt: skip
        return {"n_policies": len(rows)}

    art = cache.get_or_compute("rl_evaluation", key_cfg, compute, fresh=fresh, data_dir=data_dir)
    return art.json("evaluation.json")


def controllers_stored(problem: str, profile: str = "smoke", seed: int = 0, episode: int | None = None,
                       names: Sequence[str] | None = None, *, data_dir: str | Path | None = None) -> bool:
    """Whether the checkpoints of ``names`` (default: the problem's four) after ``episode`` are all stored."""
    try:
        for name in names or config_names(problem):
            load_checkpoint(problem, name, episode, profile, seed, data_dir=data_dir)
    except cache.CacheMiss:
        return False
    return True


def train_command(problem: str, profile: str) -> str:
    """The shell command that trains (resuming) a problem's four controllers at a profile."""
    return f"python -m dbsope.agents.training --profile {profile} --problem {problem}"


def resolve_controller(problem: str, config_name: str | None = None, profile: str = "smoke", seed: int = 0,
                       episode: int | None = None, *, data_dir: str | Path | None = None,
                       train_if_missing: bool = False) -> tuple[Agent, cache.Artifact]:
    """The stored controller ``config_name`` (None: ``best_controller``) and its checkpoint artifact, trained first
    when missing and ``train_if_missing`` (all four configs when the best one is asked for). Raises
    ``CacheMiss`` (or ``ArtifactMissing`` in cached-only mode) when it is not stored and not trained here."""
    needed = None if config_name is None else [config_name]
    if train_if_missing and not controllers_stored(problem, profile, seed, episode, needed, data_dir=data_dir):
        train_controllers(problem, needed, profile, seed, data_dir=data_dir)
    name = config_name or best_controller(problem, profile, seed, episode, data_dir=data_dir)
    return load_checkpoint(problem, name, episode, profile, seed, data_dir=data_dir)


def best_controller(problem: str, profile: str = "smoke", seed: int = 0, episode: int | None = None, *,
                    evaluation: EvaluationConfig | None = None, training: TrainingConfig | None = None,
                    data_dir: str | Path | None = None) -> str:
    """The config name of the problem's stored controller with the largest held-out discounted return
    (``evaluate_controllers``: evaluation brains never used in training, so no selection on training data)."""
    rows = evaluate_controllers(problem, profile, seed, episode, evaluation=evaluation, training=training,
                                data_dir=data_dir)["rows"]  # fmt: skip
    return max(config_names(problem), key=lambda n: rows[n]["return_discounted"])


def prune_checkpoints(problem: str, profile: str = "smoke", seed: int = 0, keep_episodes: Sequence[int] = (10,),
                      *, training: TrainingConfig | None = None, data_dir: str | Path | None = None) -> list[str]:
    """Delete the problem's stored per-episode checkpoints except ``keep_episodes`` and the last one, and the
    runs' learner states; returns the removed artifact keys.

    What the figures and Experiment 5.1 read is the behaviour checkpoint (episode 10) and the final controller;
    the other 2 × 48 checkpoints of a paper run (~200 MB, mostly ``policy.pt`` and ``episode.npz``) only serve to
    resume or extend training. After pruning, ``train_controllers`` on the same run loads the final checkpoint
    instead of training; extending the run to more episodes retrains from episode 0 (deterministically, so the
    same checkpoints). Completeness is checked first: nothing is deleted unless every controller has all its
    ``n_episodes`` checkpoints.
    """
    import shutil

    training = training or training_config(profile)
    keep = {int(e) for e in keep_episodes} | {training.n_episodes}
    env_cfg = env_config(problem, training)
    reward = resolved_reward(env_cfg, data_dir)
    store = cache.Cache(data_dir)
    doomed: list[str] = []
    for name in config_names(problem):
        for ep in range(1, training.n_episodes + 1):
            cfg = checkpoint_config(problem, name, env_cfg, reward, training.brains_per_controller, seed, ep)
            if not store.exists(ARTIFACT_KIND, cfg):
                raise cache.CacheMiss(f"{problem} {name}: checkpoint of episode {ep} is not stored; finish training "
                                      f"before pruning (train_controllers({problem!r}, profile={profile!r}))")
            if ep not in keep:
                doomed.append(store.key(ARTIFACT_KIND, cfg))
    env = make_env(env_cfg, reward)
    for name in config_names(problem):
        path = learner_path(store, problem, name, env, training, seed)
        for f in (path, path.with_name(path.name + ".json")):
            f.unlink(missing_ok=True)
    for key in doomed:
        shutil.rmtree(store.artifact_dir(ARTIFACT_KIND, key))
    store.rebuild_manifest()
    return doomed


def _finite_rows(rows: dict[str, Any]) -> dict[str, Any]:
    return {k: {f: (None if isinstance(v, float) and not math.isfinite(v) else v) for f, v in r.items()}
            for k, r in rows.items()}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m dbsope.agents.training --profile paper [--problem frequency] [--config dqn_aq1e-4]``: train
    (resuming), then print the final controllers' evaluation table (Must-show 2)."""
    import argparse

    ap = argparse.ArgumentParser(description="Train the RL controllers (resumable) and evaluate the final ones.")
    ap.add_argument("--profile", default="smoke", choices=sorted(PROFILES))
    ap.add_argument("--problem", action="append", choices=list(PROBLEMS), help="default: both")
    ap.add_argument("--config", action="append", help="config name(s); default: the problem's four")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-threads", type=int, default=None, help="simulator threads")
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("--no-eval", action="store_true")
    ap.add_argument("--prune", action="store_true",
                    help="after training, delete the per-episode checkpoints except episode 10 and the last")
    args = ap.parse_args(argv)
    for problem in args.problem or list(PROBLEMS):
        t0 = time.perf_counter()
        runs = train_controllers(problem, args.config, args.profile, args.seed, data_dir=args.data_dir,
                                 n_threads=args.n_threads, progress=True)  # fmt: skip
        print(f"{problem}: trained in {time.perf_counter() - t0:.0f} s")
        for name, run in runs.items():
            print(f"  {name}: returns per episode {np.round(run.curve['return_discounted'], 2).tolist()}")
        if not args.no_eval and args.config is None:
            table = evaluate_controllers(problem, args.profile, args.seed, data_dir=args.data_dir)
            for name, row in table["rows"].items():
                print(f"  {name:18s} return {row['return_discounted']:6.2f}  pulses {row['pulse_hz_mean']:6.1f} Hz  "
                      f"ē {row['e_bar_mean']:.3f}  β̄ {row['beta_bar_mean_mv2']:.2f} mV²")
        if args.prune and args.config is None:
            removed = prune_checkpoints(problem, args.profile, args.seed, data_dir=args.data_dir)
            print(f"{problem}: pruned {len(removed)} intermediate checkpoints")


if __name__ == "__main__":
    main()
