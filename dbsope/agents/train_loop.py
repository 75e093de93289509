"""The training loop of the RL controllers over the batched environment (paper §3.1-3.2, §5.1; mdp.md §5-6, §8).

Several controllers (named configs of ``actor_critic.CONFIGS`` or ``dqn.CONFIGS``, any seeds) train together on
one ``dbsope.envs`` batch: controller c acts on its own ``brains_per_controller`` rows of the batch, so the
simulator advances all their brains in one call per window (``dbsope.envs.step_loop``). After every episode each
controller is stored (``dbsope.agents.checkpoints``); an interrupted run resumes from the last episode whose
checkpoint and learner state match, with the same result as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dbsope import cache
from dbsope.agents.checkpoints import load_weights, read_learner, save_checkpoint, write_learner
from dbsope.agents.training_setup import (
    ARTIFACT_KIND,
    CURVE_FIELDS,
    Agent,
    TrainingConfig,
    agent_config,
    checkpoint_config,
    config_names,
    env_config,
    exploration_rng,
    new_agent,
    state_scale_of,
    training_brain_seeds,
    training_config,
)
from dbsope.envs.calibration import resolved_reward
from dbsope.envs.core import DBSEnv, StepResult, make_env
from dbsope.envs.rewards import qoc_reward
from dbsope.envs.step_loop import Act, EpisodeRecord, OnStep, run_episodes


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
        run_keys = [
            store.key(
                "rl_learner",
                checkpoint_config(problem, n, env.config, env.reward_config, training.brains_per_controller, seed, 0),
            )
            for n in names
        ]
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


def _restore(
    store: cache.Cache, problem: str, name: str, env: DBSEnv, training: TrainingConfig, seed: int, fresh: bool
) -> _Controller:
    """A controller at its last resumable episode (≤ n_episodes), the replay buffer rebuilt from the stored
    episodes: the last episode j whose checkpoint is stored and matches the run's learner state, else 0.

    A run whose final checkpoint is stored is finished even without a matching learner state (data/ copied or
    pruned by ``prune_checkpoints``): it is loaded, not retrained, and its agent holds the policy weights only."""
    agent = new_agent(problem, name, seed, state_scale_of(env.reward_config), env_gamma=env.config.gamma)
    cfgs = [
        checkpoint_config(problem, name, env.config, env.reward_config, training.brains_per_controller, seed, ep)
        for ep in range(1, training.n_episodes + 1)
    ]
    keys: list[str] = []
    if not fresh:
        for cfg in cfgs:
            if not store.exists(ARTIFACT_KIND, cfg):
                break
            keys.append(store.key(ARTIFACT_KIND, cfg))
    curve: dict[str, list[float]] = {k: [] for k in CURVE_FIELDS}
    learner = read_learner(store, problem, name, env, training, seed)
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
        agent.load_weights(load_weights(art))
        curve = {k: v.tolist() for k, v in art.arrays("curve.npz").items()}
        return _Controller(name, agent, curve, training.n_episodes, [store.key(ARTIFACT_KIND, c) for c in cfgs])
    return _Controller(name, agent, curve, start, keys[:start])


def _observe_episode(agent: Agent, ep: dict[str, np.ndarray]) -> None:
    """Feed a stored episode's transitions to the replay buffer in the order training added them (step-major)."""
    nb, T = ep["rewards"].shape
    for t in range(T):
        agent.observe(ep["states"][:, t], ep["actions"][:, t], ep["rewards"][:, t], ep["next_states"][:, t])


def _train_group(
    store: cache.Cache,
    problem: str,
    group: list[_Controller],
    env: DBSEnv,
    training: TrainingConfig,
    seed: int,
    start: int,
    progress: bool,
) -> None:
    nb = training.brains_per_controller
    rows = [slice(i * nb, (i + 1) * nb) for i in range(len(group))]
    episodes: Any = range(start, training.n_episodes)
    if progress:
        from dbsope.config import progress as bar

        episodes = bar(episodes, desc=f"{problem} episodes", unit="ep")
    for ep in episodes:
        t_wall = time.perf_counter()
        brain_seeds = training_brain_seeds(seed, ep, nb)
        rngs = [exploration_rng(seed, c.name, ep) for c in group]
        losses: list[list[float]] = [[] for _ in group]
        act, learn = _group_actor(group, rows, rngs), _group_learner(group, rows, losses)
        rec = run_episodes(env, np.tile(brain_seeds, len(group)), act, training.horizon, learn)
        wall = time.perf_counter() - t_wall
        for i, (c, r) in enumerate(zip(group, rows, strict=True)):
            row = curve_row(rec, r, env, ep + 1, losses[i], c.agent.n_updates, wall)
            for k in CURVE_FIELDS:
                c.curve[k].append(row[k])
            c.keys.append(
                save_checkpoint(
                    store,
                    problem,
                    c.name,
                    c.agent,
                    c.curve,
                    env,
                    training,
                    seed,
                    ep + 1,
                    episode_arrays(rec, r, brain_seeds),
                )
            )
            write_learner(store, problem, c.name, c.agent, env, training, seed, ep + 1, c.keys[-1])


def _group_actor(group: list[_Controller], rows: list[slice], rngs: list[np.random.Generator]) -> Act:
    """Controller c acts on its rows of the batch with its own exploration stream."""

    def act(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        acts, logps = zip(*(c.agent.act(s[r], rng) for c, r, rng in zip(group, rows, rngs, strict=True)), strict=True)
        return np.concatenate(acts), np.concatenate(logps)

    return act


def _group_learner(group: list[_Controller], rows: list[slice], losses: list[list[float]]) -> OnStep:
    """After each step controller c observes its rows' transitions and makes ``updates_per_step`` updates."""

    def learn(s: np.ndarray, a: np.ndarray, res: StepResult) -> None:
        for i, (c, r) in enumerate(zip(group, rows, strict=True)):
            c.agent.observe(s[r], a[r], res.rewards[r], res.states[r])
            for _ in range(c.agent.cfg.updates_per_step):
                out = c.agent.update()
                if out is not None:
                    losses[i].append(next(iter(out.values())))

    return learn


def episode_arrays(rec: EpisodeRecord, r: slice, brain_seeds: np.ndarray) -> dict[str, np.ndarray]:
    """What a checkpoint's ``episode.npz`` keeps of rows ``r`` of an episode (the replay buffer on resume)."""
    return {
        "states": rec.states[r],
        "actions": rec.actions[r],
        "rewards": rec.rewards[r],
        "next_states": rec.next_states[r],
        "behavior_logp": rec.behavior_logp[r],
        "env_actions": rec.env_actions[r],
        "e_bar": rec.e_bar[r],
        "beta_bar_mv2": rec.beta_bar_mv2[r],
        "n_pulses": rec.n_pulses[r],
        "brain_seeds": brain_seeds,
    }


def curve_row(
    rec: EpisodeRecord, r: slice, env: DBSEnv, episode: int, losses: list[float], n_updates: int, wall: float
) -> dict[str, float]:
    """One learning-curve row (``CURVE_FIELDS``) of the controller on rows ``r``: means over its brains and steps,
    eq. (5) returns, the fraction of windows earning r_a; times of the whole batch."""
    rew = rec.rewards[r]
    T = rew.shape[1]
    disc = env.config.gamma ** np.arange(T)
    e_bar, beta_bar = rec.e_bar[r], rec.beta_bar_mv2[r]
    qoc = qoc_reward(e_bar, beta_bar, env.reward_config)
    return {
        "episode": float(episode),
        "return_discounted": float((rew @ disc).mean()),
        "return_undiscounted": float(rew.sum(axis=1).mean()),
        "reward_mean": float(rew.mean()),
        "qoc_reward_mean": float(qoc.mean()),
        "frac_r_a": float(np.mean(qoc == env.reward_config.r_a)),
        "e_bar_mean": float(e_bar.mean()),
        "beta_bar_mean_mv2": float(beta_bar.mean()),
        "pulse_hz_mean": float(rec.n_pulses[r].mean() / (env.config.window_ms / 1000.0)),
        "loss_mean": float(np.mean(losses)) if losses else float("nan"),
        "n_updates": float(n_updates),
        "wall_s": wall,
        "env_s": rec.env_s,
        "agent_s": rec.agent_s,
    }
