"""The gymnasium environments ``dbsope/Pattern-v0`` and ``dbsope/Frequency-v0`` pass gymnasium's checker."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dbsope.envs  # noqa: F401  (registers the ids)

REWARD = {"xi_e": 0.1, "xi_beta_mv2": 5.0}


@pytest.mark.parametrize("env_id", ["dbsope/Pattern-v0", "dbsope/Frequency-v0"])
def test_check_env_synthetic(env_id: str) -> None:
    env = gym.make(env_id, simulator="synthetic", horizon=3, reward=REWARD)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's advice on unbounded / non-symmetric boxes
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", ["dbsope/Pattern-v0", "dbsope/Frequency-v0"])
def test_check_env_bgm_small(env_id: str) -> None:
    """The real simulator with 200-ms windows (2 state samples, 20 slots, 9 pulses) to keep the checker fast."""
    extra = {"slot_ms": 10.0, "n_pulses": 9} if "Pattern" in env_id else {}
    env = gym.make(env_id, window_ms=200.0, horizon=2, reward=REWARD, **extra)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped, skip_render_check=True)


def test_episode_truncates_at_horizon_and_seeding() -> None:
    env = gym.make("dbsope/Frequency-v0", simulator="synthetic", horizon=3, reward=REWARD)
    obs, info = env.reset(seed=5)
    assert obs.shape == (2, 20) and env.observation_space.contains(obs)
    flags = [env.step(12)[3] for _ in range(3)]
    assert flags == [False, False, True]
    obs2, info2 = env.reset(seed=5)
    np.testing.assert_array_equal(obs, obs2)
    assert info["brain_seed"] == info2["brain_seed"]
    obs3, info3 = env.reset(options={"brain_seed": info["brain_seed"]})
    np.testing.assert_array_equal(obs, obs3)


def test_pattern_scores_are_projected() -> None:
    env = gym.make("dbsope/Pattern-v0", simulator="synthetic", horizon=2, reward=REWARD)
    env.reset(seed=1)
    scores = np.linspace(0, 1, 200, dtype=np.float32)
    _, _, _, _, info = env.step(scores)
    assert info["n_pulses"] == 90
    with pytest.raises(ValueError, match="score vector of shape"):
        env.step(np.zeros(10, dtype=np.float32))
