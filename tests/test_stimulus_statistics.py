"""Direct tests of the simulator's inputs against bgm.md §5, with the constants written out here (issue 23, item 2).

- SMC: before each pulse a rate X ~ Gamma(shape 25, scale 0.56 Hz) (mean 14 Hz, CV 0.2), next interval
  round(1000/X/dt) steps, the first pulse one interval after t = 0; 3.5 µA/cm² for 5 ms into every TH cell.
- DBS: 300 µA/cm² for 0.3 ms (30 steps) into every STN cell, first pulse at the start, period round(1000/f/dt)
  steps, the phase carried across windows (next = last + the new period).

The statistical test draws ``N_INTERVALS`` = 4000 intervals (seed 23) from the train a ``BrainBatch`` builds with its
default stimulus; tolerances are 4 standard errors (mean), 0.02 (CV: its SE is ≈ 0.0025) and a KS p-value > 1e-3.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from dbsope.bgm import BrainBatch
from dbsope.bgm.params import StimulusParams
from dbsope.bgm.stimulus import PeriodicDBS, SMCTrain

DT_MS = 0.01
SMC_SHAPE, SMC_SCALE_HZ = 25.0, 0.56
N_INTERVALS = 4000


def _smc_stream(seed: int, brain: int) -> np.random.Generator:
    """The SMC generator of brain ``brain`` of ``BrainBatch.from_seed(seed)`` (its third spawned child)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(brain,)).spawn(3)[2])


def _expected_onsets(rng: np.random.Generator, until_step: int) -> np.ndarray:
    """The original createSMC rule transcribed: interval = round(1000/X/dt), X ~ Gamma(25, 0.56); first at one
    interval."""
    out, k = [], 0
    while True:
        k += int(round(1000.0 / rng.gamma(SMC_SHAPE, SMC_SCALE_HZ) / DT_MS))
        if k >= until_step:
            return np.array(out, dtype=np.int64)
        out.append(k)


def test_smc_onsets_follow_the_rule_exactly() -> None:
    """Every SMC onset a BrainBatch delivers (3 brains × 2 s, split into windows) is the transcribed rule's."""
    sim = BrainBatch.from_seed("healthy", seed=23, n_brains=3)
    recs = [sim.run(d) for d in (300.0, 700.0, 1000.0)]
    for b in range(3):
        got = np.concatenate([r.smc_onsets_ms[b] for r in recs])
        want = _expected_onsets(_smc_stream(23, b), 200_000) * DT_MS
        assert got.size >= 20
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        assert got[0] > 0, "the first pulse comes one interval after t = 0, never at 0"


def test_smc_rate_statistics() -> None:
    """Rates 1000/interval of the default train: mean 14 Hz, CV 0.2, distributed as Gamma(25, scale 0.56 Hz)."""
    p = StimulusParams()
    train = SMCTrain(np.random.default_rng(23), p.smc_rate_shape, p.smc_rate_scale_hz)
    on = train.onsets(0, int(N_INTERVALS * 74.4 / DT_MS * 1.05))
    assert on.size >= N_INTERVALS
    intervals_ms = np.diff(np.concatenate([[0], on[:N_INTERVALS]])) * DT_MS
    rate_hz = 1000.0 / intervals_ms
    se = 14.0 * 0.2 / np.sqrt(N_INTERVALS)
    assert abs(rate_hz.mean() - 14.0) < 4 * se, f"mean SMC rate {rate_hz.mean():.3f} Hz, expected 14 ± {4 * se:.3f}"
    cv = rate_hz.std(ddof=1) / rate_hz.mean()
    assert abs(cv - 0.2) < 0.02, f"SMC rate CV {cv:.4f}, expected 0.2"
    mean_interval_ms = 1000.0 / (SMC_SCALE_HZ * (SMC_SHAPE - 1))  # 1000·E[1/X] = 74.40 ms
    se_iv = intervals_ms.std(ddof=1) / np.sqrt(N_INTERVALS)
    assert abs(intervals_ms.mean() - mean_interval_ms) < 4 * se_iv
    ks = stats.kstest(rate_hz, "gamma", args=(SMC_SHAPE, 0.0, SMC_SCALE_HZ))
    assert ks.pvalue > 1e-3, f"SMC rates are not Gamma(25, 0.56 Hz): KS p = {ks.pvalue:.2g}"


def test_smc_pulse_amplitude_and_width_reach_th() -> None:
    """Each SMC onset adds 3.5 µA/cm² × dt / (1 µF/cm²) = 0.035 mV per step to the TH cells, for 500 steps."""
    sim = BrainBatch.from_seed("healthy", seed=4, n_brains=1)
    sim.run(10.0)
    k0 = sim.step
    rec = sim.run(400.0, record_voltages=[f"th{i}" for i in range(10)])
    v = rec.voltages[0].astype(np.float64)
    inc = np.diff(v, axis=0)  # inc[j]: V(k0 + 2 + j) − V(k0 + 1 + j), the increment into step k0 + 2 + j
    onsets = np.rint(rec.smc_onsets_ms[0] / DT_MS).astype(np.int64) - k0
    onsets = onsets[(onsets >= 3) & (onsets + 500 < v.shape[0])]
    assert onsets.size >= 3
    d2 = np.diff(inc, axis=0)  # d2[s - k0 - 3]: the change of the increment into step s
    n_quiet = 0
    for o in onsets:
        np.testing.assert_allclose(d2[o - 3], 0.035, atol=0.003)
        np.testing.assert_allclose(d2[o - 4], 0.0, atol=0.003)
        quiet = (np.abs(d2[o + 500 - 4]) < 0.003) & (np.abs(d2[o + 500 - 2]) < 0.003)  # not mid-spike at the end
        np.testing.assert_allclose(d2[o + 500 - 3][quiet], -0.035, atol=0.007)
        n_quiet += int(quiet.sum())
    assert n_quiet >= 10


def test_dbs_timing_phase_and_pulse() -> None:
    """Periodic DBS: first pulse at the window start, period round(1000/f/dt), phase kept across windows and a
    frequency change, none at 0 Hz; each pulse adds 300 µA/cm² × dt = 3 mV per step to every STN cell, 30 steps."""
    sim = BrainBatch.from_seed("pd", seed=5, n_brains=1)
    sim.run(10.0)  # no DBS
    k0 = sim.step
    rec = sim.run(100.0, dbs_hz=130.0, record_voltages=[f"stn{i}" for i in range(10)])
    period = 769  # round(1000 / 130 / 0.01)
    want = k0 + period * np.arange(0, 10_000 // period + 1)
    np.testing.assert_array_equal(np.rint(rec.dbs_onsets_ms[0] / DT_MS).astype(np.int64), want)
    inc = np.diff(rec.voltages[0].astype(np.float64), axis=0)
    for o in want[1:] - k0:
        if o + 30 < inc.shape[0] + 2:
            np.testing.assert_allclose(inc[o - 2] - inc[o - 3], 3.0, atol=0.2)
            np.testing.assert_allclose(inc[o + 30 - 2] - inc[o + 30 - 3], -3.0, atol=0.3)
    last = want[-1]
    rec = sim.run(20.0, dbs_hz=180.0)
    got = np.rint(rec.dbs_onsets_ms[0] / DT_MS).astype(np.int64)
    np.testing.assert_array_equal(got, np.arange(last + 556, sim.step, 556))  # round(1000 / 180 / 0.01) = 556
    assert sim.run(30.0, dbs_hz=0.0).dbs_onsets_ms[0].size == 0
    k = sim.step
    np.testing.assert_array_equal(sim.run(10.0, dbs_hz=130.0).dbs_onsets_ms[0] * 100, [k, k + period])


def test_periodic_dbs_phase_continues_when_the_gap_is_short() -> None:
    """A pulse 300 steps before a window that switches to 130 Hz: the next one comes a full period after it."""
    dbs = PeriodicDBS()
    first = dbs.onsets(1000.0 / 3.0, 0, 700)  # period 300 steps: 0, 300, 600
    np.testing.assert_array_equal(first, [0, 300, 600])
    dbs.own(first, 700)
    np.testing.assert_array_equal(dbs.onsets(130.0, 700, 3000), [1369, 2138, 2907])


@pytest.mark.parametrize("freq_hz", [50.0, 130.0, 180.0])
def test_dbs_windows_own_their_last_onset_once(freq_hz: float) -> None:
    """An onset exactly at a window boundary is delivered once: 10 × 10-ms windows ≡ one 100-ms window."""
    whole = BrainBatch.from_seed("pd", seed=9, n_brains=1)
    parts = BrainBatch.from_seed("pd", seed=9, n_brains=1)
    a = whole.run(100.0, dbs_hz=freq_hz).dbs_onsets_ms[0]
    b = np.concatenate([parts.run(10.0, dbs_hz=freq_hz).dbs_onsets_ms[0] for _ in range(10)])
    np.testing.assert_allclose(b, a, atol=1e-9)
    period = int(round(1000.0 / freq_hz / DT_MS))
    np.testing.assert_allclose(a, np.arange(0, 10_000, period) * DT_MS, atol=1e-9)


def test_as_csr_hands_the_kernel_int64() -> None:
    """The kernel's onset buffer is int64 whatever the per-brain arrays were; an all-empty batch is one dummy slot."""
    from dbsope.bgm.stimulus import as_csr

    flat, ptr = as_csr([np.array([3, 9], dtype=np.int32), np.zeros(0, dtype=np.int32), np.array([5], dtype=np.int32)])
    assert flat.dtype == np.int64 and ptr.dtype == np.int64 and flat.flags.c_contiguous
    np.testing.assert_array_equal(flat, [3, 9, 5])
    np.testing.assert_array_equal(ptr, [0, 2, 2, 3])
    flat, ptr = as_csr([np.zeros(0, dtype=np.int64)] * 2)
    assert flat.shape == (1,) and flat.dtype == np.int64
    np.testing.assert_array_equal(ptr, [0, 0, 0])


def test_a_pulse_exactly_at_the_window_end_is_handed_to_that_window() -> None:
    """The kernel reads inputs at (k0, k1], so an onset at k1 must reach the window ending there (and the next)."""
    want = _expected_onsets(np.random.default_rng(7), 200_000)
    train = SMCTrain(np.random.default_rng(7), SMC_SHAPE, SMC_SCALE_HZ)
    k1 = int(want[2])
    np.testing.assert_array_equal(train.onsets(0, k1), want[:3])
    np.testing.assert_array_equal(train.onsets(k1, int(want[5])), want[2:6])
    dbs = PeriodicDBS()
    np.testing.assert_array_equal(dbs.onsets(1000.0 / 3.0, 0, 600), [0, 300, 600])
    dbs.own(np.array([0, 300, 600]), 600)
    assert dbs.last_onset == 300  # the onset at k1 belongs to the next window
    np.testing.assert_array_equal(dbs.onsets(1000.0 / 3.0, 600, 1200), [600, 900, 1200])
