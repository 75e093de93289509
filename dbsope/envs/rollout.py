"""Roll out any policy (``dbsope.policy``) on a batched DBS environment and log the episodes as
``dbsope.data.Trajectories`` (ope.md §1).

Episode i of a rollout seeded S uses brain ``episode_seeds(S, ·)[i]`` and policy stream ``episode_policy_rng(S, i)``;
the policy acts on each episode's state row with its own stream, so the same seed gives identical episodes
whatever ``batch_size``. The steps run in the shared loop (``dbsope.envs.step_loop``). For pattern control the
policy's score vectors are logged as ``actions`` and their top-k projection (the executed pulses) as ``env_actions``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from dbsope.data import Trajectories
from dbsope.envs.core import DBSEnv
from dbsope.envs.seeding import episode_policy_rng, episode_seeds
from dbsope.envs.step_loop import run_episodes
from dbsope.policy import Policy


def rollout(
    env: DBSEnv,
    policy: Policy,
    n_episodes: int,
    *,
    seed: int,
    batch_size: int = 8,
    policy_id: int = 0,
    n_steps: int | None = None,
    first_episode: int = 0,
    progress: bool = False,
) -> Trajectories:
    """``n_episodes`` episodes of ``policy`` on ``env`` (B = ``batch_size`` brains at a time).

    ``n_steps`` truncates every episode (default: the env's horizon), e.g. the T_gt of mdp.md §6.
    ``first_episode`` offsets the episode indices (to extend a dataset with new, distinct episodes).
    """
    T = env.config.horizon if n_steps is None else int(n_steps)
    if not 1 <= T <= env.config.horizon:
        raise ValueError(f"n_steps must be in [1, horizon={env.config.horizon}], got {n_steps}")
    if n_episodes < 1 or batch_size < 1:
        raise ValueError(f"n_episodes and batch_size must be >= 1, got {n_episodes}, {batch_size}")
    if policy.kind != env.kind:
        raise ValueError(f"policy kind {policy.kind!r} does not match the environment's {env.kind!r}")
    seeds = episode_seeds(seed, n_episodes, first=first_episode)
    rngs = [episode_policy_rng(seed, first_episode + i) for i in range(n_episodes)]
    parts = []
    chunks = range(0, n_episodes, batch_size)
    if progress:
        from tqdm.auto import tqdm

        chunks = tqdm(chunks, desc="episodes", unit="batch")
    for lo in chunks:
        idx = np.arange(lo, min(lo + batch_size, n_episodes))
        parts.append(_rollout_batch(env, policy, seeds[idx], [rngs[i] for i in idx], T))
    states, actions, env_actions, rewards, next_states, logp = (np.concatenate(x) for x in zip(*parts))
    return Trajectories(
        states=states,
        actions=actions,
        rewards=rewards,
        next_states=next_states,
        behavior_logp=logp,
        policy_ids=np.full(n_episodes, policy_id, dtype=np.int64),
        seeds=seeds,
        gamma=env.config.gamma,
        kind=env.kind,
        env_actions=env_actions if env.kind == "scores" else None,
        meta=rollout_meta(env),
    )


def rollout_meta(env: DBSEnv) -> dict[str, Any]:
    """The environment config and the thresholds in force, for the dataset sidecar."""
    return {
        "env": dataclasses.asdict(env.config),
        "reward_in_force": dataclasses.asdict(env.reward_config),
        "env_class": type(env).__name__,
    }


def _rollout_batch(
    env: DBSEnv, policy: Policy, seeds: np.ndarray, rngs: list[np.random.Generator], T: int
) -> tuple[np.ndarray, ...]:
    def act(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        acts, logp = [], np.empty(len(s))
        for b in range(len(s)):
            a, lp = policy.act(s[b : b + 1], rngs[b])
            acts.append(np.asarray(a)[0])
            logp[b] = float(np.asarray(lp).reshape(-1)[0])
        return np.stack(acts), logp

    rec = run_episodes(env, seeds, act, T)
    return rec.states, rec.actions, rec.env_actions, rec.rewards, rec.next_states, rec.behavior_logp
