"""The compiled kernel against the numpy reference (bgm.md §6), and window-splitting invariance.

Issue 2, must-show 1: same inputs and initial state ⇒ identical spike times over the first 200 ms and voltages within
1e-6 mV over the first 20 ms (float64 state), for healthy, PD and PD + 130 Hz.
"""

from __future__ import annotations

import numpy as np
import pytest

from dbsope.bgm import BrainBatch
from dbsope.bgm.params import VAR_INDEX

CASES = [("healthy", None), ("pd", None), ("pd", 130.0)]
VOLTAGE_ROWS = [VAR_INDEX[v] for v in ("th_v", "stn_v", "gpe_v", "gpi_v")]


def _pair(condition: str, seed: int = 7, n_brains: int = 1) -> tuple[BrainBatch, BrainBatch]:
    return (
        BrainBatch.from_seed(condition, seed=seed, n_brains=n_brains, impl="kernel"),
        BrainBatch.from_seed(condition, seed=seed, n_brains=n_brains, impl="reference"),
    )


@pytest.mark.parametrize("condition,dbs_hz", CASES)
def test_kernel_matches_reference(condition: str, dbs_hz: float | None) -> None:
    kern, ref = _pair(condition)
    np.testing.assert_array_equal(kern.state, ref.state)
    worst_mv = 0.0
    for _ in range(20):  # the first 20 ms, compared after every 1 ms in float64
        rk, rr = kern.run(1.0, dbs_hz=dbs_hz), ref.run(1.0, dbs_hz=dbs_hz)
        worst_mv = max(worst_mv, float(np.abs(kern.state[:, VOLTAGE_ROWS] - ref.state[:, VOLTAGE_ROWS]).max()))
        np.testing.assert_array_equal(rk.spike_steps[0], rr.spike_steps[0])
    assert worst_mv <= 1e-6, f"kernel and reference voltages differ by {worst_mv:.3g} mV within 20 ms"
    rk, rr = kern.run(180.0, dbs_hz=dbs_hz), ref.run(180.0, dbs_hz=dbs_hz)
    assert rk.spike_steps[0].size > 20, "too few spikes in 180 ms for the comparison to mean anything"
    np.testing.assert_array_equal(rk.spike_steps[0], rr.spike_steps[0])
    np.testing.assert_array_equal(rk.spike_cells[0], rr.spike_cells[0])
    np.testing.assert_allclose(rk.gpi_v_1khz, rr.gpi_v_1khz, atol=1e-3)


def test_pattern_pulses_match_reference() -> None:
    """Arbitrary pulse onsets (the pattern controller's slots), including one at the window start."""
    kern, ref = _pair("pd", seed=3)
    onsets = [np.array([0.0, 3.3, 7.0, 12.5, 19.99])]
    for _ in range(2):
        rk, rr = kern.run(20.0, pulse_onsets_ms=onsets), ref.run(20.0, pulse_onsets_ms=onsets)
        np.testing.assert_array_equal(rk.spike_steps[0], rr.spike_steps[0])
        np.testing.assert_array_equal(rk.dbs_onsets_ms[0], rr.dbs_onsets_ms[0])
    assert np.abs(kern.state - ref.state).max() < 1e-6


@pytest.mark.parametrize("stim", ["none", "periodic", "pattern"])
def test_window_splitting_is_invisible(stim: str) -> None:
    """One 200-ms call ≡ four 50-ms calls, bit for bit: DBS phase, straddling pulses and SMC all carry over."""
    whole = BrainBatch.from_seed("pd", seed=11, n_brains=2)
    parts = BrainBatch.from_seed("pd", seed=11, n_brains=2)
    if stim == "pattern":
        onsets_ms = np.arange(0.0, 200.0, 7.3)
        rw = whole.run(200.0, pulse_onsets_ms=[onsets_ms, onsets_ms + 1.0])
        rp = [
            parts.run(
                50.0,
                pulse_onsets_ms=[o[(o >= 50 * i) & (o < 50 * (i + 1))] - 50 * i for o in (onsets_ms, onsets_ms + 1.0)],
            )
            for i in range(4)
        ]
    else:
        hz = np.array([130.0, 45.0]) if stim == "periodic" else None
        rw = whole.run(200.0, dbs_hz=hz)
        rp = [parts.run(50.0, dbs_hz=hz) for _ in range(4)]
    np.testing.assert_array_equal(whole.state, parts.state)
    for b in range(2):
        np.testing.assert_array_equal(rw.spike_steps[b], np.concatenate([r.spike_steps[b] for r in rp]))
        np.testing.assert_array_equal(rw.smc_onsets_ms[b], np.concatenate([r.smc_onsets_ms[b] for r in rp]))
        np.testing.assert_array_equal(rw.dbs_onsets_ms[b], np.concatenate([r.dbs_onsets_ms[b] for r in rp]))
    np.testing.assert_array_equal(rw.gpi_v_1khz, np.concatenate([r.gpi_v_1khz for r in rp], axis=1))


def test_periodic_phase_continues_across_frequency_changes() -> None:
    """mdp.md §3: next pulse = last pulse + the new period; 0 Hz delivers nothing; first pulse at t = 0."""
    sim = BrainBatch.from_seed("pd", seed=0, n_brains=1)
    r1 = sim.run(100.0, dbs_hz=100.0)
    np.testing.assert_allclose(r1.dbs_onsets_ms[0], np.arange(0.0, 100.0, 10.0))
    r2 = sim.run(100.0, dbs_hz=40.0)  # last pulse at 90 ms, new period 25 ms
    np.testing.assert_allclose(r2.dbs_onsets_ms[0], np.arange(115.0, 200.0, 25.0))
    assert sim.run(50.0, dbs_hz=0.0).dbs_onsets_ms[0].size == 0
    r4 = sim.run(50.0, dbs_hz=50.0)  # no pulse for a while: the next one starts the window
    assert r4.dbs_onsets_ms[0][0] == pytest.approx(250.0)
