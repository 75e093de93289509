"""Per-episode seeds: episode i of a run seeded S gets the same brain and the same policy stream whatever the
batch size or the number of workers (architecture.md §Conventions)."""

from __future__ import annotations

import numpy as np

_BRAIN, _POLICY = 0, 1


def episode_seeds(seed: int, n_episodes: int, first: int = 0) -> np.ndarray:
    """Integer brain seeds (int64, non-negative) of episodes ``first .. first + n_episodes - 1`` of run ``seed``."""
    if n_episodes < 0 or first < 0:
        raise ValueError(f"n_episodes and first must be >= 0, got {n_episodes}, {first}")
    return np.array(
        [
            int(np.random.SeedSequence(seed, spawn_key=(_BRAIN, i)).generate_state(1, np.uint64)[0] >> np.uint64(1))
            for i in range(first, first + n_episodes)
        ],
        dtype=np.int64,
    )


def episode_policy_rng(seed: int, episode: int) -> np.random.Generator:
    """The policy's random stream for one episode of run ``seed`` (independent of the brain's)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_POLICY, episode)))
