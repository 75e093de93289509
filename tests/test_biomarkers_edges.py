"""Edges of dbsope.bgm.biomarkers that its mutation run (docs/mutation.md) showed untested."""

from __future__ import annotations

import numpy as np
import pytest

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
