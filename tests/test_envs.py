"""The batched DBS environments on the synthetic stand-in simulator: state assembly, rewards (truth tables),
input validation, episodes, rollouts and determinism (paper §3, mdp.md §1-4)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dbsope.agents import FixedPattern, NoStimulation, PeriodicFrequency, evenly_spaced_pattern
from dbsope.bgm.biomarkers import running_beta_power, running_error_index
from dbsope.envs import (
    FREQUENCIES_HZ,
    FrequencyEnv,
    FrequencyEnvConfig,
    PatternEnv,
    PatternEnvConfig,
    RewardConfig,
    StateTracker,
    episode_seeds,
    frequency_action,
    frequency_reward,
    qoc_reward,
    rollout,
    window_means,
)
from dbsope.envs.synthetic import SyntheticBrainBatch

REWARD = RewardConfig(xi_e=0.1, xi_beta_mv2=5.0)


def freq_env(**kw) -> FrequencyEnv:
    return FrequencyEnv(FrequencyEnvConfig(simulator="synthetic", horizon=4, reward=REWARD, **kw))


def pattern_env(**kw) -> PatternEnv:
    return PatternEnv(PatternEnvConfig(simulator="synthetic", horizon=4, reward=REWARD, **kw))


def const_states(e_bar: float, beta_bar: float, B: int = 1, n_samples: int = 20) -> np.ndarray:
    s = np.empty((B, 2, n_samples), dtype=np.float32)
    s[:, 0], s[:, 1] = e_bar, beta_bar
    return s


# ξ_e = 0.1, ξ_β = 5 mV²; thresholds are strict (<), so ē = ξ_e or β̄ = ξ_β fails the test.
TRUTH_EQ4 = [
    (0.05, 2.0, 1.0),
    (0.20, 2.0, 0.1),
    (0.05, 8.0, 0.1),
    (0.20, 8.0, -1.0),
    (0.10, 2.0, 0.1),
    (0.05, 5.0, 0.1),
    (0.10, 5.0, -1.0),
]


class TestRewards:
    @pytest.mark.parametrize("e_bar,beta_bar,expected", TRUTH_EQ4)
    def test_eq4_truth_table(self, e_bar: float, beta_bar: float, expected: float) -> None:
        assert qoc_reward(np.array([e_bar]), np.array([beta_bar]), REWARD)[0] == pytest.approx(expected)
        env = pattern_env()
        pattern = evenly_spaced_pattern()[None, :]
        assert env.reward(const_states(e_bar, beta_bar), pattern)[0] == pytest.approx(expected)

    @pytest.mark.parametrize(
        "e_bar,beta_bar,freq_hz,expected",
        [
            (0.05, 2.0, 180.0, 0.64),
            (0.05, 2.0, 0.0, 1.0),
            (0.2, 2.0, 45.0, 0.01),
            (0.05, 8.0, 15.0, 0.07),
            (0.2, 8.0, 0.0, -1.0),
            (0.2, 8.0, 180.0, -1.36),
        ],
    )
    def test_eq13_truth_table(self, e_bar: float, beta_bar: float, freq_hz: float, expected: float) -> None:
        got = frequency_reward(np.array([e_bar]), np.array([beta_bar]), np.array([freq_hz]), REWARD, 0.002)
        assert got[0] == pytest.approx(expected)
        env = freq_env()
        assert env.reward(const_states(e_bar, beta_bar), np.array([env.action_of(freq_hz)]))[0] == pytest.approx(
            expected
        )

    def test_window_means_use_all_samples(self) -> None:
        s = np.zeros((1, 2, 20))
        s[0, 0, :10] = 0.2  # ē = 0.1
        s[0, 1, -1] = 100.0  # β̄ = 5
        e, b = window_means(s)
        assert (e[0], b[0]) == pytest.approx((0.1, 5.0))

    def test_unset_xi_beta_is_an_error(self) -> None:
        with pytest.raises(ValueError, match="xi_beta"):
            qoc_reward(np.array([0.0]), np.array([0.0]), RewardConfig())

    def test_reward_levels_ordered(self) -> None:
        with pytest.raises(ValueError, match="r_a > r_b > 0 > r_c"):
            RewardConfig(r_b=-0.1)


class TestValidation:
    def test_pattern_pulse_count(self) -> None:
        env = pattern_env()
        env.reset([1])
        for n in (89, 91, 0):
            a = np.zeros((1, 200), dtype=np.int8)
            a[0, :n] = 1
            with pytest.raises(ValueError, match=f"exactly n_pulses=90 pulses; row 0 has {n}"):
                env.step(a)
        with pytest.raises(ValueError, match="only 0 and 1"):
            env.step(evenly_spaced_pattern()[None, :] * 2)
        with pytest.raises(ValueError, match=r"shape \(B=1, n_slots=200\)"):
            env.step(np.ones((1, 199)))

    def test_frequency_outside_allowed(self) -> None:
        env = freq_env()
        env.reset([1])
        for bad in (np.array([13]), np.array([-1]), np.array([2.0])):
            with pytest.raises(ValueError, match=r"integer indices in \[0, 13\)"):
                env.step(bad)
        for f in (130.0, 20.0, 200.0):
            with pytest.raises(ValueError, match="one of the 13 allowed frequencies"):
                frequency_action(f)
            with pytest.raises(ValueError, match="allowed frequencies"):
                PeriodicFrequency(f)
        assert [frequency_action(f) for f in FREQUENCIES_HZ] == list(range(13))

    def test_state_shape(self) -> None:
        env = freq_env()
        for bad in (np.zeros((2, 20)), np.zeros((1, 3, 20)), np.zeros((1, 2, 19))):
            with pytest.raises(ValueError, match="next_states must have shape"):
                env.reward(bad, np.array([0]))
        with pytest.raises(ValueError, match=r"states must have shape \(B, 2, l\)"):
            NoStimulation().act(np.zeros((20, 2)), np.random.default_rng(0))
        with pytest.raises(ValueError, match=r"shape \(\.\.\., 2, l\)"):
            window_means(np.zeros((4, 3, 20)))

    def test_config_errors(self) -> None:
        with pytest.raises(ValueError, match="multiple of state_period_ms"):
            FrequencyEnvConfig(window_ms=2050.0)
        with pytest.raises(ValueError, match="multiple of slot_ms"):
            PatternEnvConfig(window_ms=2005.0, state_period_ms=5.0)
        with pytest.raises(ValueError, match="n_pulses"):
            PatternEnvConfig(n_pulses=201)
        with pytest.raises(ValueError, match="condition"):
            FrequencyEnvConfig(condition="sick")

    def test_step_before_reset_and_after_end(self) -> None:
        env = freq_env()
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.array([0]))
        env.reset([3])
        for t in range(4):
            res = env.step(np.array([0]))
            assert res.done == (t == 3)
        with pytest.raises(RuntimeError, match="horizon=4"):
            env.step(np.array([0]))


class TestStateAssembly:
    def test_tracker_equals_whole_record_biomarkers(self) -> None:
        """Windows folded one at a time give the same e(t), β(t) as the running forms on the whole record."""
        sim = SyntheticBrainBatch("pd", [5, 6])
        tracker = StateTracker(2)
        recs, states = [], []
        for f in (0.0, 60.0, 180.0):
            recs.append(sim.run(2000.0, dbs_hz=f))
            states.append(tracker.update(recs[-1]))
        got = np.concatenate(states, axis=2)  # (B, 2, 60)
        sample_t = 100.0 * np.arange(1, 61)
        gpi = np.concatenate([r.gpi_v_1khz for r in recs], axis=1)
        np.testing.assert_allclose(got[:, 1], running_beta_power(gpi, np.arange(100, 6001, 100)), rtol=1e-5)
        for b in range(2):
            t = np.concatenate([r.spike_times("th", b)[0] for r in recs])
            c = np.concatenate([r.spike_times("th", b)[1] for r in recs])
            smc = np.concatenate([r.smc_onsets_ms[b] for r in recs])
            np.testing.assert_allclose(got[b, 0], running_error_index(t, c, smc, sample_t), rtol=1e-6)

    def test_windows_must_abut(self) -> None:
        sim = SyntheticBrainBatch("pd", [5])
        tracker = StateTracker(1)
        tracker.update(sim.run(2000.0))
        sim.run(100.0)
        with pytest.raises(ValueError, match="windows must abut"):
            tracker.update(sim.run(2000.0))

    def test_state_shape_and_warmup(self) -> None:
        env = freq_env()
        s0 = env.reset([1, 2, 3])
        assert s0.shape == (3, 2, 20) and s0.dtype == np.float32
        assert env.sim is not None and env.sim.t_ms == 2000.0  # one 2-s warm-up window
        res = env.step(np.array([0, 12, 3]))
        assert env.sim.t_ms == 4000.0 and res.states.shape == (3, 2, 20)
        assert res.info["n_pulses"].tolist() == [0, 360, 91]  # 0, 180, 45 Hz (period 22.22 ms, first pulse at 2000 ms)


class TestRollout:
    def test_schema_and_pattern_projection(self) -> None:
        env = pattern_env()
        pol = FixedPattern(evenly_spaced_pattern(), n_pulses=90, sigma=0.1)
        data = rollout(env, pol, 3, seed=4, batch_size=2, policy_id=7)
        assert data.kind == "scores" and data.states.shape == (3, 4, 2, 20)
        assert data.actions.shape == (3, 4, 200) and data.actions.dtype == np.float32
        assert data.env_actions is not None and np.all(data.env_actions.sum(axis=-1) == 90)
        np.testing.assert_array_equal(data.env_actions[0, 0], evenly_spaced_pattern())
        np.testing.assert_allclose(data.states[:, 1:], data.next_states[:, :-1])
        s = data.states.reshape(-1, 2, 20)
        np.testing.assert_allclose(
            data.behavior_logp.ravel(), pol.log_prob(s, data.actions.reshape(-1, 200)), rtol=1e-6
        )
        assert data.policy_ids.tolist() == [7, 7, 7]
        assert data.meta["reward_in_force"]["xi_beta_mv2"] == 5.0

    def test_open_loop_rewards_separate(self) -> None:
        env = freq_env()
        none = rollout(env, NoStimulation(), 2, seed=1)
        high = rollout(env, PeriodicFrequency(180.0), 2, seed=1)
        assert np.all(none.rewards == -1.0)
        np.testing.assert_allclose(high.rewards[:, 1:], 1.0 - 0.36)
        np.testing.assert_array_equal(none.seeds, high.seeds)
        np.testing.assert_array_equal(none.states[:, 0], high.states[:, 0])  # same brains, same s_0

    @pytest.mark.parametrize("make", [freq_env, pattern_env])
    def test_same_seed_same_episodes_whatever_batch(self, make) -> None:
        env = make()
        pol = PeriodicFrequency(90.0) if env.kind == "discrete" else FixedPattern(evenly_spaced_pattern(), sigma=0.3)
        runs = [rollout(env, pol, 5, seed=11, batch_size=b) for b in (5, 2, 1)]
        for other in runs[1:]:
            for name in ("states", "actions", "rewards", "next_states", "behavior_logp", "seeds"):
                np.testing.assert_array_equal(getattr(runs[0], name), getattr(other, name), err_msg=name)
        assert not np.array_equal(runs[0].states[0], runs[0].states[1])  # distinct brains
        again = rollout(env, pol, 2, seed=12)
        assert not np.array_equal(again.states[:, 0], runs[0].states[:2, 0])

    def test_truncation_and_offsets(self) -> None:
        env = freq_env()
        short = rollout(env, NoStimulation(), 2, seed=3, n_steps=2)
        assert short.horizon == 2
        tail = rollout(env, NoStimulation(), 2, seed=3, first_episode=1)
        np.testing.assert_array_equal(tail.seeds, episode_seeds(3, 3)[1:])
        with pytest.raises(ValueError, match="n_steps"):
            rollout(env, NoStimulation(), 1, seed=3, n_steps=5)
        with pytest.raises(ValueError, match="kind"):
            rollout(env, FixedPattern(evenly_spaced_pattern()), 1, seed=3)

    def test_save_load_roundtrip(self, tmp_path) -> None:
        data = rollout(freq_env(), PeriodicFrequency(45.0), 2, seed=2)
        from dbsope.data import Trajectories

        back = Trajectories.load(data.save(tmp_path / "d.npz"))
        np.testing.assert_array_equal(back.states, data.states)
        assert back.meta["env"]["cost_per_hz"] == 0.002


def test_episode_seeds_prefix_stable() -> None:
    np.testing.assert_array_equal(episode_seeds(9, 3), episode_seeds(9, 10)[:3])
    assert len(set(episode_seeds(9, 100).tolist())) == 100 and episode_seeds(9, 5).min() >= 0


def test_configs_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        FrequencyEnvConfig().horizon = 3  # type: ignore[misc]
