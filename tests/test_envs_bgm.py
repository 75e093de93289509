"""The environments on the real simulator (compiled kernel), at small sizes: determinism whatever the batch size,
pulses where the action puts them, and the expected separation of PD from PD + 180 Hz."""

from __future__ import annotations

import numpy as np

from dbsope.agents import FixedPattern, NoStimulation, PeriodicFrequency, evenly_spaced_pattern
from dbsope.envs import FrequencyEnv, FrequencyEnvConfig, PatternEnv, PatternEnvConfig, RewardConfig, rollout
from dbsope.envs.open_loop import run_open_loop

REWARD = RewardConfig(xi_e=0.1, xi_beta_mv2=9.9)


class UniformFrequencies:
    """Uniformly random frequency (exercises the per-episode policy streams)."""

    kind = "discrete"
    n_actions = 13

    def act(self, states, rng):
        return rng.integers(0, 13, size=len(states)), np.full(len(states), -np.log(13.0))

    def log_prob(self, states, actions):
        return np.full(len(states), -np.log(13.0))

    def probs(self, states):
        return np.full((len(states), 13), 1 / 13)


def test_same_seed_same_episodes_whatever_batch_bgm() -> None:
    env = FrequencyEnv(FrequencyEnvConfig(window_ms=500.0, horizon=2, reward=REWARD))
    runs = [rollout(env, UniformFrequencies(), 3, seed=21, batch_size=b) for b in (3, 2, 1)]
    for other in runs[1:]:
        for name in ("states", "actions", "rewards", "next_states", "seeds"):
            np.testing.assert_array_equal(getattr(runs[0], name), getattr(other, name), err_msg=name)
    assert not np.array_equal(runs[0].states[0], runs[0].states[1])


def test_pattern_pulses_delivered() -> None:
    env = PatternEnv(PatternEnvConfig(horizon=1, reward=REWARD))
    env.reset([4])
    pattern = evenly_spaced_pattern()
    res = env.step(pattern[None, :])
    assert res.info["n_pulses"].tolist() == [90]
    data = rollout(env, FixedPattern(pattern, n_pulses=90), 1, seed=2)
    np.testing.assert_array_equal(data.env_actions[0, 0], pattern)


def test_pd_versus_180hz() -> None:
    """2 PD brains (seed 5) × 2 windows of 2 s after the warm-up: without DBS ē ≥ ξ_e in every window; with
    180 Hz β̄ falls below a third of the no-DBS value on average (reference: PD ≈ 15.6 mV², PD + 180 Hz ≈ 0.07 over
    a whole second, bgm_original.json; the first DBS window still carries 1 s of undriven trailing data)."""
    cfg = FrequencyEnvConfig(reward=REWARD)
    none = run_open_loop(cfg, "pd", 0.0, 2, 2, seed=5)
    high = run_open_loop(cfg, "pd", 180.0, 2, 2, seed=5)
    assert np.all(none.e_bar >= 0.1), none.e_bar
    assert high.beta_bar.mean() < none.beta_bar.mean() / 3, (high.beta_bar, none.beta_bar)
    assert np.all(high.e_bar[:, -1] < 0.1), high.e_bar
    np.testing.assert_array_equal(none.warmup_states, high.warmup_states)  # same brains until DBS starts
    env = FrequencyEnv(FrequencyEnvConfig(horizon=1, reward=REWARD))
    assert rollout(env, NoStimulation(), 1, seed=5).rewards[0, 0] == -1.0
    assert rollout(env, PeriodicFrequency(180.0), 1, seed=5).states.shape == (1, 1, 2, 20)
