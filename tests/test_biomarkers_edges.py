"""Edges of dbsope.bgm.biomarkers that its mutation run (docs/mutation.md) showed untested."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from dbsope.bgm import biomarkers as bm


def test_onsets_closer_than_a_millisecond_are_valid() -> None:
    """Strictly increasing is the only rule: pulses 0.5 ms apart are accepted (each A window is then [t_p, t_p+25))."""
    ei = bm.error_index(np.array([200.2]), np.array([0]), np.array([200.0, 200.5]), 400.0, n_cells=1)
    assert ei == 0.5  # p0: A = [200, 225) holds the spike; p1 (the last, b2): A = [200.5, 400) is empty: 1 error
    with pytest.raises(ValueError, match="^smc_onsets_ms must be strictly increasing$"):
        bm.error_index(np.zeros(0), np.zeros(0), np.array([200.0, 200.0]), 400.0)


def test_last_pulse_of_three_scored_has_an_empty_b() -> None:
    """Three scored pulses, the last one the run's last: its B is empty (a spike 30 ms after it is no error)."""
    onsets = np.array([200.0, 260.0, 320.0])
    times = np.array([205.0, 265.0, 325.0, 350.0])
    assert bm.error_index(times, np.zeros(4, np.int64), onsets, 400.0, n_cells=1) == pytest.approx(1 / 3)
    # the last A runs to tmax: 325 and 350 both in it, a burst: the one error


def test_band_power_of_a_scalar_names_the_problem() -> None:
    with pytest.raises(ValueError, match="band_power needs at least 2 samples along axis 0, got 0"):
        bm.band_power(np.float64(1.0), 1000.0)


def test_running_error_index_message() -> None:
    with pytest.raises(ValueError, match="^sample_times_ms must be strictly increasing$"):
        bm.running_error_index(np.zeros(0), np.zeros(0), np.array([1.0]), np.array([5.0, 5.0]))


# ---------------------------------------------------------------------------------------------------- full mutation run
def test_a_spike_of_cell_n_cells_is_rejected() -> None:
    """Cells are 0 .. n_cells - 1: a spike labelled n_cells is bad input, not silently dropped."""
    with pytest.raises(ValueError, match=r"spike_cells must be integers in \[0, 2\), got values in \[0, 2\]"):
        bm.error_index(np.array([205.0, 206.0]), np.array([0, 2]), np.array([200.0]), 400.0, n_cells=2)


def test_n_cells_message() -> None:
    with pytest.raises(ValueError, match="^n_cells must be >= 1, got 0$"):
        bm.error_index(np.zeros(0), np.zeros(0), np.array([200.0]), 400.0, n_cells=0)


def test_float32_onsets_are_compared_at_their_exact_values() -> None:
    """A float32 onset just above tmax - 25 (by 1e-5 ms) is not scored: the comparison uses its exact value, not
    tmax - 25 rounded to float32. Hand-derived: pulses 300 and 400 are scored and answered once each; the spike at
    690 ms lies after the unscored third onset, in no window: EI = 0 (scoring the third pulse would make it a burst
    with 680.01, EI 1/3)."""
    t_end = 700.01
    limit = t_end - bm.RESPONSE_MS
    onsets32 = np.array([300.0, 400.0, limit], dtype=np.float32)
    assert float(onsets32[-1]) > limit and np.float32(limit) == onsets32[-1]  # the premise of the test
    times, cells = np.array([305.0, 405.0, 680.01, 690.0]), np.zeros(4, np.int64)
    assert bm.error_index(times, cells, onsets32, t_end, n_cells=1) == 0.0
    assert bm.error_index(times, cells, onsets32.astype(np.float64), t_end, n_cells=1) == 0.0


def test_float32_sample_times_are_used_at_their_exact_values() -> None:
    """A float32 sample time t whose trailing bound t - 1000 ms is not a float32 number: an onset exactly at the
    (float64) bound is still in the window. Hand-derived: the one pulse is answered once, e = 0; out of the window
    e would repeat ``initial`` = 0.5."""
    t32 = np.array([0.2], dtype=np.float32)
    bound = float(t32[0]) - bm.TRAILING_MS
    assert float(t32[0] - np.float32(bm.TRAILING_MS)) > bound  # float32 arithmetic would round the bound up
    onsets = np.array([bound])
    e = bm.running_error_index(np.array([bound + 5.0]), np.array([0]), onsets, t32, n_cells=1, initial=0.5)
    assert e.tolist() == [0.0]


def test_running_error_index_without_pulses_is_initial() -> None:
    e = bm.running_error_index(np.array([3.0]), np.array([0]), np.zeros(0), np.array([10.0, 20.0]), initial=0.25)
    assert e.tolist() == [0.25, 0.25]


def _scipy_band_power(x: np.ndarray, fs_hz: float, band_hz: tuple[float, float]) -> np.ndarray:
    f, p = scipy.signal.periodogram(x, fs=fs_hz, window="hann", detrend="constant", scaling="density")
    band = (f >= band_hz[0]) & (f <= band_hz[1])
    return np.trapezoid(p[..., band], f[band], axis=-1)


def test_band_power_of_two_samples() -> None:
    """Two samples are enough (n >= 2): x = [1, -1] at 2 Hz has 0.5 mV² in [0, 1] Hz (by hand: Hann [0, 1], the
    windowed DFT is ±1 at 0 and 1 Hz, density 1/(2·1) each, trapezoid over 1 Hz), as scipy computes."""
    x = np.array([1.0, -1.0])
    assert bm.band_power(x, 2.0, (0.0, 1.0)) == pytest.approx(0.5, rel=1e-12)
    assert bm.band_power(x, 2.0, (0.0, 1.0)) == pytest.approx(float(_scipy_band_power(x, 2.0, (0.0, 1.0))))


def test_band_power_below_one_hz_sampling() -> None:
    """fs_hz only has to be positive: 0.5 Hz sampling (a signal of 40 samples, band 0.05-0.2 Hz) matches scipy."""
    x = np.random.default_rng(4).normal(size=40)
    assert bm.band_power(x, 0.5, (0.05, 0.2)) == pytest.approx(float(_scipy_band_power(x, 0.5, (0.05, 0.2))), rel=1e-10)


def test_band_power_messages() -> None:
    with pytest.raises(ValueError, match=r"^band_hz must be \(lo, hi\) with 0 <= lo < hi, got \(20.0, 20.0\)$"):
        bm.band_power(np.zeros(500), 1000.0, (20.0, 20.0))
    with pytest.raises(ValueError, match="^fs_hz must be > 0, got 0.0$"):
        bm.band_power(np.zeros(500), 0.0)


def test_beta_power_uses_the_band_it_is_given() -> None:
    """A 5-Hz sinusoid of amplitude 2 has A²/2 = 2 mV² in a 1-10 Hz band, nothing in the default 13-35 Hz band."""
    v = (2.0 * np.sin(2 * np.pi * 5.0 * np.arange(1000) / 1000.0))[:, None] * np.ones((1, 3))
    assert bm.beta_power(v, band_hz=(1.0, 10.0)) == pytest.approx(2.0, rel=0.02)
    assert bm.beta_power(v) < 1e-3


def _noisy(n_brains: int, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 1000.0
    return -60.0 + rng.normal(0, 2.0, (n_brains, n, 4)) + 3.0 * np.sin(2 * np.pi * 19.7 * t)[None, :, None]


def _direct(v: np.ndarray, ends: np.ndarray, n: int, band_hz: tuple[float, float] = bm.BETA_BAND_HZ) -> np.ndarray:
    return np.stack([bm.beta_power(v[:, max(0, e - n) : e, :], band_hz=band_hz) for e in ends], axis=1)


@pytest.mark.parametrize(
    ("ends", "trailing", "band_hz"),
    [
        ([1130, 1370, 2999, 3000], 1000, bm.BETA_BAND_HZ),  # first segment start 130: off every block grid
        ([500, 730, 1000, 2750], 500, bm.BETA_BAND_HZ),  # 500-sample windows: 2-Hz bins
        ([1000, 1250, 3000], 1000, (1.0, 35.0)),  # the band reaches the first bin above DC
        ([300, 700, 1000, 2000], 1000, (5.0, 30.0)),  # partial windows at the start, another band
    ],
)
def test_running_beta_power_matches_the_direct_form(ends: list[int], trailing: int, band_hz) -> None:  # type: ignore[no-untyped-def]
    """The sliding form equals ``beta_power`` of each trailing segment for every brain (3 brains of seeded noise,
    a sinusoid and a -60 mV offset; rtol 1e-9), whatever the segment grid, window length or band."""
    v = _noisy(3, 3000, seed=len(ends) + trailing)
    got = bm.running_beta_power(v, np.array(ends), trailing_samples=trailing, band_hz=band_hz)
    np.testing.assert_allclose(got, _direct(v, np.array(ends), trailing, band_hz), rtol=1e-9)


def test_running_beta_power_accepts_whole_float_sample_ends() -> None:
    v = _noisy(2, 2000, seed=1)
    ends = np.array([1000, 1500, 2000])
    np.testing.assert_array_equal(bm.running_beta_power(v, ends.astype(np.float64)), bm.running_beta_power(v, ends))


def test_running_beta_power_messages() -> None:
    v = np.zeros((2, 1500, 3))
    with pytest.raises(ValueError, match=r"^sample_ends must lie in \[100, 1500\], got \[1600, 1600\]$"):
        bm.running_beta_power(v, np.array([1600]))
    with pytest.raises(ValueError, match=r"^gpi_v_mv must have shape \(B, n_samples, n_cells\), got \(1500, 3\)$"):
        bm.running_beta_power(v[0], np.array([1000]))
