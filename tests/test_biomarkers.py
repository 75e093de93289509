"""Biomarkers on hand-made spike trains and synthetic signals (bgm.md §7, mdp.md §2)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from dbsope.bgm.biomarkers import (
    band_power,
    beta_power,
    error_index,
    running_beta_power,
    running_error_index,
)


def matlab_calculate_ei(times_by_cell: list[np.ndarray], timespike: np.ndarray, tmax: float) -> float:
    """Literal loop transcription of the original calculateEI (So, Kent & Grill 2012), the oracle."""
    b1 = int(np.flatnonzero(timespike >= 200)[0])
    b2 = int(np.flatnonzero(timespike <= tmax - 25)[-1])
    e = np.zeros(len(times_by_cell))
    for i, compare in enumerate(times_by_cell):
        for p in range(b1, b2 + 1):
            if p != b2:
                a = [c for c in compare if timespike[p] <= c < timespike[p] + 25]
                b = [c for c in compare if timespike[p] + 25 <= c < timespike[p + 1]]
            elif b2 == len(timespike) - 1:
                a = [c for c in compare if timespike[p] <= c < tmax]
                b = []
            else:
                a = [c for c in compare if timespike[p] <= c < timespike[p + 1]]
                b = [c for c in compare if timespike[p] + 25 <= c < timespike[p + 1]]
            if len(a) == 0 or len(a) > 1:
                e[i] += 1
            e[i] += len(b)
    return float(np.mean(e / (b2 - b1 + 1)))


def flatten(times_by_cell: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    t = np.concatenate([np.asarray(c, dtype=float) for c in times_by_cell])
    cells = np.concatenate([np.full(len(c), i) for i, c in enumerate(times_by_cell)])
    return t, cells


ONSETS = np.array([50.0, 150.0, 250.0, 330.0, 420.0, 500.0, 600.0, 680.0])
T_END = 700.0  # scored: onsets 250..600 (>= 200 and <= 675): 5 pulses; 680 > 675 is not scored


def perfect(n_cells: int = 10, onsets: np.ndarray = ONSETS, lag: float = 5.0) -> list[list[float]]:
    return [[float(t + lag) for t in onsets] for _ in range(n_cells)]


class TestWholeRunEI:
    def test_perfect_response_is_zero(self) -> None:
        assert error_index(*flatten(perfect()), ONSETS, T_END) == 0.0

    def test_miss_burst_spurious_each_count_one(self) -> None:
        cells = perfect()
        cells[0].remove(330.0 + 5)  # miss at pulse 330
        cells[1].append(420.0 + 12)  # burst at 420 (two spikes within 25 ms)
        cells[2].append(500.0 + 40)  # spurious spike between 525 and the next pulse
        cells[3].append(100.0)  # before the first scored pulse: ignored
        ei = error_index(*flatten(cells), ONSETS, T_END)
        assert ei == pytest.approx(3 / (5 * 10))

    def test_silent_cells_count_as_misses(self) -> None:
        cells = perfect(n_cells=9) + [[]]
        assert error_index(*flatten(cells), ONSETS, T_END, n_cells=10) == pytest.approx(1 / 10)

    def test_edge_quirk_last_pulse_of_run(self) -> None:
        # Scored pulses 250..600 and 600 is the last pulse: A = [600, tmax), B empty.
        onsets = ONSETS[:-1]
        cells = perfect(onsets=onsets)
        cells[0][-1] = 600.0 + 30  # late spike: one spike in [600, 700) -> no error under the quirk
        assert error_index(*flatten(cells), onsets, T_END) == 0.0
        # The same late spike at a non-final pulse is a miss plus a spurious spike.
        cells = perfect(onsets=onsets)
        cells[0][3] = 500.0 + 30
        assert error_index(*flatten(cells), onsets, T_END) == pytest.approx(2 / 50)

    def test_edge_quirk_b2_not_last(self) -> None:
        # 680 exists (> tmax - 25), so b2 = 600 has A = [600, 680) and B = [625, 680): a spike at 630 counts twice.
        cells = perfect()
        cells[0].append(600.0 + 30)
        assert error_index(*flatten(cells), ONSETS, T_END) == pytest.approx(2 / 50)

    def test_matches_matlab_transcription_on_random_trains(self) -> None:
        rng = np.random.default_rng(7)
        for _ in range(20):
            onsets = np.cumsum(rng.uniform(10, 120, size=15))
            tmax = float(onsets[-1] + rng.uniform(-40, 40))
            if not np.any((onsets >= 200) & (onsets <= tmax - 25)):
                continue
            cells = [np.sort(rng.uniform(0, tmax, size=rng.integers(0, 25))) for _ in range(10)]
            ei = error_index(*flatten(cells), onsets, tmax)
            assert ei == pytest.approx(matlab_calculate_ei(cells, onsets, tmax), abs=1e-12)

    def test_no_scored_pulse_is_nan(self) -> None:
        assert np.isnan(error_index(*flatten(perfect()), np.array([10.0, 100.0]), 300.0))

    def test_bad_inputs(self) -> None:
        t, c = flatten(perfect())
        with pytest.raises(ValueError, match="spike_cells"):
            error_index(t, c + 5, ONSETS, T_END)
        with pytest.raises(ValueError, match="same length"):
            error_index(t[:-1], c, ONSETS, T_END)
        with pytest.raises(ValueError, match="smc_onsets_ms"):
            error_index(t, c, ONSETS[::-1], T_END)


def brute_running_ei(times_by_cell, onsets, sample_t, trailing=1000.0, resp=25.0, initial=0.0):
    out, prev = [], initial
    for t in sample_t:
        scored = [k for k, o in enumerate(onsets) if t - trailing <= o <= t - resp]
        if not scored:
            out.append(prev)
            continue
        err = 0
        for k in scored:
            nxt = onsets[k + 1] if k + 1 < len(onsets) else np.inf
            for cell in times_by_cell:
                na = sum(onsets[k] <= s < onsets[k] + resp for s in cell)
                nb = sum(onsets[k] + resp <= s < min(nxt, t) for s in cell)
                err += (na != 1) + nb
        prev = err / (len(scored) * len(times_by_cell))
        out.append(prev)
    return np.array(out)


class TestRunningEI:
    def test_window_edges(self) -> None:
        onsets = np.array([1000.0, 1100.0])
        cells = [[1005.0, 1105.0] for _ in range(10)]
        cells[0] = [1105.0]  # miss at 1000
        t, c = flatten(cells)
        # onset 1100 is scored from t = 1125 on; onset 1000 leaves the window after t = 2000.
        sample_t = np.array([1024.99, 1025.0, 1124.99, 1125.0, 2000.0, 2000.01, 2100.0, 2100.01])
        e = running_error_index(t, c, onsets, sample_t, initial=0.5)
        expected = [0.5, 0.1, 0.1, 0.05, 0.05, 0.0, 0.0, 0.0]
        np.testing.assert_allclose(e, expected)

    def test_spurious_counted_only_before_t(self) -> None:
        onsets = np.array([100.0])
        cells = [[105.0] for _ in range(10)]
        cells[4].append(300.0)
        t, c = flatten(cells)
        e = running_error_index(t, c, onsets, np.array([200.0, 300.0, 300.01, 400.0]))
        np.testing.assert_allclose(e, [0.0, 0.0, 0.1, 0.1])

    def test_spurious_stops_at_next_pulse(self) -> None:
        onsets = np.array([100.0, 200.0])
        cells = [[105.0, 205.0] for _ in range(10)]
        cells[2].append(210.0)  # burst at 200, not a spurious spike of 100
        t, c = flatten(cells)
        e = running_error_index(t, c, onsets, np.array([220.0, 230.0]))
        np.testing.assert_allclose(e, [0.0, 1 / 20])

    def test_matches_brute_force_on_random_trains(self) -> None:
        rng = np.random.default_rng(3)
        for _ in range(10):
            onsets = np.cumsum(rng.uniform(20, 120, size=40))
            cells = [np.sort(rng.uniform(0, onsets[-1] + 100, size=rng.integers(0, 60))) for _ in range(10)]
            sample_t = np.arange(100.0, onsets[-1] + 100, 100.0)
            e = running_error_index(*flatten(cells), onsets, sample_t)
            np.testing.assert_allclose(e, brute_running_ei(cells, onsets, sample_t), atol=1e-12)


FS = 1000.0


def sine(freq_hz: float, amp: float, n: int = 1000, phase: float = 0.0) -> np.ndarray:
    return amp * np.sin(2 * np.pi * freq_hz * np.arange(n) / FS + phase)


class TestBeta:
    def test_in_band_sinusoid_power_is_half_amplitude_squared(self) -> None:
        for f in (17.0, 20.0, 23.5, 30.0):
            got = band_power(sine(f, 3.0) + 7.0, FS)  # an offset is removed with the mean
            assert got == pytest.approx(4.5, rel=0.02), f

    def test_out_of_band_sinusoid_is_negligible(self) -> None:
        for f in (5.0, 60.0, 130.0):
            assert band_power(sine(f, 3.0), FS) < 1e-3 * 4.5, f

    def test_white_noise_density(self) -> None:
        """White noise σ² = 4: one-sided PSD 2σ²/fs, band power 2σ²·22/1000 = 0.176 mV². Mean of 10 cells × 40
        segments of 1000 samples, seed 11, tolerance 8% (≈ 4 standard errors)."""
        rng = np.random.default_rng(11)
        v = rng.normal(0.0, 2.0, size=(40, 1000, 10))
        got = beta_power(v).mean()
        assert got == pytest.approx(2 * 4.0 * 22 / 1000, rel=0.08)

    def test_matches_scipy_periodogram(self) -> None:
        rng = np.random.default_rng(5)
        x = rng.normal(size=(3, 800)) + sine(21.0, 2.0, 800)
        f, p = scipy.signal.periodogram(x, fs=FS, window="hann", detrend="constant", scaling="density")
        band = (f >= 13) & (f <= 35)
        np.testing.assert_allclose(band_power(x, FS), np.trapezoid(p[:, band], f[band], axis=-1), rtol=1e-10)

    def test_per_cell_then_mean(self) -> None:
        v = np.stack([sine(20.0, 2.0), sine(20.0, 2.0, phase=np.pi)], axis=-1)  # opposite phase: mean V is flat
        assert beta_power(v) == pytest.approx(2.0, rel=0.02)
        assert band_power(v.mean(axis=-1), FS) < 1e-12

    def test_shapes_and_errors(self) -> None:
        assert beta_power(np.zeros((4, 3, 500, 10))).shape == (4, 3)
        assert isinstance(beta_power(np.zeros((500, 10))), float)
        with pytest.raises(ValueError, match="gpi_v_mv"):
            beta_power(np.zeros(500))
        with pytest.raises(ValueError, match="band_hz"):
            band_power(np.zeros(500), FS, (35.0, 13.0))
        with pytest.raises(ValueError, match="fewer than 2 bins"):
            band_power(np.zeros(20), FS)

    def test_running_beta_trailing_window(self) -> None:
        """A 20-Hz burst in 1000..2000 ms of brain 1 only: β is A²/2 exactly at the sample whose trailing
        second is the burst, ≈ 0 for brain 0, and the partial samples at the start use the data available."""
        n = 3000
        v = np.zeros((2, n, 10))
        v[1, 1000:2000, :] = sine(20.0, 2.0)[:, None]
        ends = np.arange(100, n + 1, 100)
        b = running_beta_power(v, ends)
        assert b.shape == (2, ends.size)
        assert np.all(b[0] == 0.0)
        assert b[1, list(ends).index(2000)] == pytest.approx(2.0, rel=0.02)
        assert b[1, list(ends).index(1000)] == 0.0
        assert b[1, list(ends).index(3000)] == 0.0
        with pytest.raises(ValueError, match="sample_ends"):
            running_beta_power(v, np.array([50]))


def test_running_beta_matches_direct_band_power() -> None:
    """The sliding (block running-sum) form equals band_power of each trailing segment, on noise + sinusoids
    with a -60 mV offset; segment ends on and off the 100-sample grid."""
    rng = np.random.default_rng(2)
    n = 3000
    t = np.arange(n) / FS
    v = -60.0 + rng.normal(0, 2.0, (3, n, 10)) + 4.0 * np.sin(2 * np.pi * 21.3 * t)[None, :, None]
    for ends in (np.arange(1000, n + 1, 100), np.array([1000, 1370, 2999]), np.arange(1500, 2001, 50)):
        got = running_beta_power(v, ends)
        direct = np.stack([beta_power(v[:, e - 1000 : e, :]) for e in ends], axis=1)
        np.testing.assert_allclose(got, direct, rtol=1e-9)
    wide = running_beta_power(v, np.array([1000, 2000]), band_hz=(0.0, 35.0))  # band from DC: direct path
    np.testing.assert_allclose(wide[:, 1], band_power(v[:, 1000:2000], FS, (0.0, 35.0), axis=-2).mean(-1), rtol=1e-9)
