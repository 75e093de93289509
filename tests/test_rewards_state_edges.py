"""Edges of dbsope.envs.rewards (paper eqs. 4, 13) and dbsope.envs.state that their mutation runs
(docs/mutation.md) showed untested: strict thresholds, the reward ordering at its bounds, exact messages, the
state tracker's argument checks and its trailing buffers."""

from __future__ import annotations

import re

import numpy as np
import pytest

from dbsope.envs.rewards import RewardConfig, frequency_reward, qoc_reward, window_means
from dbsope.envs.state import StateTracker, stack_onsets
from dbsope.envs.synthetic import SyntheticBrainBatch

CFG = RewardConfig(xi_e=0.1, xi_beta_mv2=5.0)


def test_thresholds_are_strict() -> None:
    """Eq. 4: ē < ξ_e and β̄ < ξ_β; a mean exactly at its threshold does not count as controlled."""
    e = np.array([0.1, 0.0999, 0.1, 0.0999, 0.2])
    b = np.array([5.0, 5.0, 4.999, 4.999, 6.0])
    np.testing.assert_array_equal(qoc_reward(e, b, CFG), [-1.0, 0.1, 0.1, 1.0, -1.0])
    assert qoc_reward(e, b, CFG).dtype == np.float64


def test_custom_reward_levels_are_used() -> None:
    cfg = RewardConfig(xi_e=0.1, xi_beta_mv2=5.0, r_a=3.0, r_b=0.5, r_c=-2.0)
    np.testing.assert_array_equal(
        qoc_reward(np.array([0.0, 0.0, 1.0]), np.array([0.0, 9.0, 9.0]), cfg), [3.0, 0.5, -2.0]
    )
    got = frequency_reward(np.array([0.0]), np.array([0.0]), np.array([100], dtype=np.int64), cfg, 0.002)
    assert got.dtype == np.float64 and got[0] == pytest.approx(3.0 - 0.2)
    f32 = frequency_reward(np.zeros(2), np.zeros(2), np.array([130.0, 45.0], dtype=np.float32), cfg, 0.002)
    np.testing.assert_array_equal(f32, 3.0 - 0.002 * np.array([130.0, 45.0]))  # the cost in float64, not float32


@pytest.mark.parametrize("levels", [(1.0, 1.0, -1.0), (1.0, 0.0, -1.0), (1.0, 0.1, 0.0), (0.1, 1.0, -1.0)])
def test_reward_ordering_bounds(levels: tuple[float, float, float]) -> None:
    r_a, r_b, r_c = levels
    with pytest.raises(
        ValueError, match=re.escape(f"rewards must satisfy r_a > r_b > 0 > r_c, got {r_a}, {r_b}, {r_c}")
    ):
        RewardConfig(r_a=r_a, r_b=r_b, r_c=r_c)
    RewardConfig(r_a=1.0, r_b=1e-9, r_c=-1e-9)


def test_unset_or_infinite_beta_threshold_is_refused() -> None:
    msg = "RewardConfig.xi_beta_mv2 is not set: pass the calibrated ξ_β (dbsope.envs.calibration)"
    with pytest.raises(ValueError, match="^" + re.escape(msg) + "$"):
        qoc_reward(np.zeros(1), np.zeros(1), RewardConfig(xi_beta_mv2=float("nan")))
    with pytest.raises(
        ValueError, match=r"^xi_beta_mv2 must be NaN \(use the calibrated value\) or a finite number > 0"
    ):
        RewardConfig(xi_beta_mv2=float("inf"))


def test_window_means_rows_and_messages() -> None:
    s = np.zeros((3, 2, 4))
    s[:, 0] = [[1, 2, 3, 4]]
    s[:, 1] = [[10, 10, 10, 14]]
    e, b = window_means(s)
    np.testing.assert_array_equal(e, [2.5] * 3)
    np.testing.assert_array_equal(b, [11.0] * 3)
    e, b = window_means(s[0])
    assert float(e) == 2.5 and float(b) == 11.0
    e, b = window_means(np.broadcast_to(s, (5, 3, 2, 4)))  # any leading shape
    assert e.shape == b.shape == (5, 3)
    np.testing.assert_array_equal(e, 2.5)
    np.testing.assert_array_equal(b, 11.0)
    for bad in (np.zeros(4), np.zeros((3, 4))):
        with pytest.raises(
            ValueError, match=re.escape(f"states must have shape (..., 2, l) (EI row, beta row), got {bad.shape}")
        ):
            window_means(bad)


def test_state_tracker_arguments() -> None:
    with pytest.raises(ValueError, match=r"^n_brains must be >= 1, got 0$"):
        StateTracker(0)
    StateTracker(1, state_period_ms=1.0)
    for period in (0.0, -100.0, 100.5):
        with pytest.raises(
            ValueError, match=re.escape(f"state_period_ms must be a positive whole number of ms, got {period}")
        ):
            StateTracker(1, state_period_ms=period)
    tracker = StateTracker(1)
    assert tracker.n_samples(100.0) == 1 and tracker.n_samples(2000.0) == 20
    for duration in (50.0, 150.0, 0.0):
        with pytest.raises(
            ValueError,
            match=re.escape(f"the window ({duration} ms) must be a whole number of state periods (100.0 ms)"),
        ):
            tracker.n_samples(duration)


def test_state_tracker_checks_the_recording() -> None:
    sim = SyntheticBrainBatch("pd", [5, 6])
    with pytest.raises(ValueError, match=r"^recording has 2 brains, the tracker 1$"):
        StateTracker(1).update(sim.run(100.0))
    tracker = StateTracker(2)
    tracker.update(sim.run(200.0))
    sim.run(100.0)
    with pytest.raises(
        ValueError, match=re.escape("recording starts at 400.0 ms, expected 300.0 ms (windows must abut)")
    ):
        tracker.update(sim.run(100.0))


def test_state_tracker_keeps_exactly_the_trailing_interval() -> None:
    """After each window the tracker holds the last 1000 ms of GPi samples, spikes and SMC onsets, nothing older."""
    sim = SyntheticBrainBatch("pd", [3])
    tracker = StateTracker(1)
    for _ in range(3):
        rec = sim.run(700.0)
        state = tracker.update(rec)
        assert state.shape == (1, 2, 7) and state.dtype == np.float32
    t_end = sim.t_ms
    assert tracker._gpi.shape == (1, 1000, 10)
    assert tracker._smc[0].size and tracker._smc[0].min() >= t_end - 1000.0
    assert tracker._spk_t[0].size and tracker._spk_t[0].min() >= t_end - 1000.0
    assert tracker._spk_t[0].max() < t_end


def test_stack_onsets() -> None:
    slots = np.array([[1, 0, 1, 0], [0, 0, 0, 1]])
    got = stack_onsets(slots, 2.5)
    np.testing.assert_array_equal(got[0], [0.0, 5.0])
    np.testing.assert_array_equal(got[1], [7.5])


class _FakeRecording:
    """A RecordingLike window: 3 TH cells, given SMC onsets and TH spikes, flat GPi."""

    def __init__(self, t_start_ms: float, duration_ms: float, smc: list[float], spikes: list[tuple[float, int]]):
        self.t_start_ms, self.duration_ms = t_start_ms, duration_ms
        self.gpi_v_1khz = (
            np.random.default_rng(int(t_start_ms)).normal(size=(1, int(duration_ms), 3)).astype(np.float32)
        )
        self.smc_onsets_ms = [np.array(smc, dtype=np.float64)]
        self.dbs_onsets_ms = [np.zeros(0)]
        self._spikes = spikes

    def spike_times(self, nucleus: str, brain: int) -> tuple[np.ndarray, np.ndarray]:
        assert nucleus == "th" and brain == 0
        return np.array([t for t, _ in self._spikes], dtype=np.float64), np.array(
            [c for _, c in self._spikes], np.int64
        )


def test_state_tracker_carries_the_last_ei_into_a_window_without_scored_pulses() -> None:
    """Trailing 150 ms, 3 cells. Window 1 (0–300 ms): pulse at 50 ms answered by no cell (3 misses), pulse at 160 ms
    answered once by every cell. e(100) = 3/3 = 1, e(200) = 3/6 = 0.5, e(300) = 0/3 = 0 (only the 160-ms pulse is
    in [150, 275]). Window 2 (300–600 ms) has no pulse: no pulse is scored at 400, 500, 600, so e repeats the
    last value of window 1, 0 (not the one before it, and not NaN)."""
    tracker = StateTracker(1, trailing_ms=150.0, n_cells=3)
    s1 = tracker.update(_FakeRecording(0.0, 300.0, [50.0, 160.0], [(165.0, c) for c in range(3)]))
    np.testing.assert_allclose(s1[0, 0], [1.0, 0.5, 0.0])
    s2 = tracker.update(_FakeRecording(300.0, 300.0, [], []))
    np.testing.assert_array_equal(s2[0, 0], [0.0, 0.0, 0.0])
    assert np.isfinite(s2).all() and s2.shape == (1, 2, 3)


def test_state_tracker_uses_its_response_window() -> None:
    """response_ms = 10: a spike 15 ms after the pulse is a miss plus a spurious spike (2 errors per cell, not 0)."""
    tracker = StateTracker(1, trailing_ms=150.0, response_ms=10.0, n_cells=3)
    s = tracker.update(_FakeRecording(0.0, 100.0, [50.0], [(65.0, c) for c in range(3)]))
    np.testing.assert_allclose(s[0, 0], [2.0])


def test_state_tracker_stores_gpi_as_float32() -> None:
    """A float64 GPi trace gives the state of the same trace rounded to float32 (the Recording's dtype), bit for bit."""
    rec64 = _FakeRecording(0.0, 300.0, [50.0, 160.0], [(165.0, c) for c in range(3)])
    rec64.gpi_v_1khz = np.random.default_rng(5).normal(scale=3.0, size=(1, 300, 3))  # float64
    rec32 = _FakeRecording(0.0, 300.0, [50.0, 160.0], [(165.0, c) for c in range(3)])
    rec32.gpi_v_1khz = rec64.gpi_v_1khz.astype(np.float32)
    a = StateTracker(1, trailing_ms=150.0, n_cells=3)
    b = StateTracker(1, trailing_ms=150.0, n_cells=3)
    np.testing.assert_array_equal(a.update(rec64), b.update(rec32))
    assert a._gpi.dtype == np.float32


def test_state_tracker_refuses_a_window_half_a_millisecond_off() -> None:
    tracker = StateTracker(1, trailing_ms=150.0, n_cells=3)
    tracker.update(_FakeRecording(0.0, 100.0, [], []))
    msg = "recording starts at 100.5 ms, expected 100.0 ms (windows must abut)"
    with pytest.raises(ValueError, match=re.escape(msg)):
        tracker.update(_FakeRecording(100.5, 100.0, [], []))


def test_state_tracker_carries_a_nonzero_ei_into_a_window_without_pulses() -> None:
    """Trailing 150 ms, 3 cells. Window 1 (0–300 ms): the pulse at 160 ms is answered by two cells of three, so
    e(300) = 1/3 (only that pulse is in [150, 275]). Window 2 (300–600 ms) has no pulse: e repeats 1/3."""
    tracker = StateTracker(1, trailing_ms=150.0, n_cells=3)
    s1 = tracker.update(_FakeRecording(0.0, 300.0, [160.0], [(165.0, 0), (166.0, 1)]))
    np.testing.assert_allclose(s1[0, 0], [0.0, 1 / 3, 1 / 3], rtol=1e-6)
    s2 = tracker.update(_FakeRecording(300.0, 300.0, [], []))
    np.testing.assert_allclose(s2[0, 0], [1 / 3] * 3, rtol=1e-6)


@pytest.mark.parametrize(("trailing_ms", "period_ms", "duration_ms"), [(150.0, 100.0, 300.0), (1000.0, 1000.0, 2000.0)])
def test_state_tracker_beta_is_the_band_power_of_each_trailing_window(
    trailing_ms: float, period_ms: float, duration_ms: float
) -> None:
    """β(t) of the state is ``beta_power`` of the GPi samples of [max(0, t - trailing), t) (1 kHz), over two abutting
    windows (the second reaches back into the first); float32 state, rtol 1e-5."""
    from dbsope.bgm.biomarkers import beta_power

    tracker = StateTracker(1, state_period_ms=period_ms, trailing_ms=trailing_ms, n_cells=3)
    recs = [_FakeRecording(i * duration_ms, duration_ms, [], []) for i in range(2)]
    gpi = np.concatenate([r.gpi_v_1khz for r in recs], axis=1)
    got = np.concatenate([tracker.update(r)[0, 1] for r in recs])
    ends = np.arange(period_ms, 2 * duration_ms + 1, period_ms).astype(int)
    expected = [beta_power(gpi[0, max(0, e - int(trailing_ms)) : e]) for e in ends]
    np.testing.assert_allclose(got, expected, rtol=1e-5)


@pytest.mark.parametrize("value", ["0.1", float("inf"), float("nan"), True, None])
def test_reward_config_numbers_must_be_finite_numbers(value) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="^" + re.escape(f"xi_e must be a finite number, got {value!r}") + "$"):
        RewardConfig(xi_e=value)


@pytest.mark.parametrize("value", [0.0, -1.0, True, "5", float("-inf")])
def test_beta_threshold_must_be_positive_or_nan(value) -> None:  # type: ignore[no-untyped-def]
    msg = f"xi_beta_mv2 must be NaN (use the calibrated value) or a finite number > 0 mV², got {value!r}"
    with pytest.raises(ValueError, match="^" + re.escape(msg) + "$"):
        RewardConfig(xi_beta_mv2=value)


def test_small_positive_beta_thresholds_are_accepted() -> None:
    assert RewardConfig(xi_beta_mv2=0.5).xi_beta_mv2 == 0.5
    assert RewardConfig(xi_beta_mv2=np.float32(1e-3)).xi_beta_mv2 == np.float32(1e-3)
