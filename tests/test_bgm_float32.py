"""The opt-in float32 kernel (``BrainBatch(precision="float32")``, issue 21 item 1): fidelity, determinism, tolerance.

float32 changes every number, so it is never the default: stored artifacts and their keys are the float64 kernel's,
and float32 artifacts carry ``kernel.FLOAT32_VERSION``. It is held to

- the original code's statistics at its standard error, by ``tests/test_bgm_standard_error.py``'s method: 64 brains
  (seed 2323) × 1000 ms per condition, EI and the rate of each nucleus within ``K_SE`` = 3 combined standard errors
  of the Octave runs in ``fixtures/bgm_original_more.json``;
- determinism: a brain's outputs are bit-identical whatever the batch size (groups of 8, 4, 2, 1 brains) and threads,
  and one 200-ms call equals four 50-ms calls bit for bit;
- the float64 kernel within a stated tolerance: voltages within ``V_TOL_MV`` = 0.5 mV over the first 20 ms (32
  brains, seed 1, healthy / PD / PD + 130 Hz; measured worst 0.15 mV, at spike upstrokes where a tiny time shift is a
  large voltage difference), and mean rates of 32 brains × 1 s within 3 standard errors of the float64 kernel's.
"""

from __future__ import annotations

import hashlib
import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from dbsope.bgm import BrainBatch
from dbsope.bgm.biomarkers import error_index
from dbsope.bgm.params import VAR_INDEX

REFERENCE = json.loads((Path(__file__).parent / "fixtures" / "bgm_original_more.json").read_text())["conditions"]
N_BRAINS, SEED, DURATION_MS, FROM_MS, K_SE = 64, 2323, 1000.0, 200.0, 3.0
NUCLEI = ("th", "stn", "gpe", "gpi")
V_TOL_MV = 0.5
VOLTAGE_ROWS = [VAR_INDEX[v] for v in ("th_v", "stn_v", "gpe_v", "gpi_v")]
CASES = [("healthy", None), ("pd", None), ("pd", 130.0)]


@cache
def per_brain(condition: str) -> dict[str, np.ndarray]:
    sim = BrainBatch.from_seed(condition, seed=SEED, n_brains=N_BRAINS, precision="float32")
    rec = sim.run(DURATION_MS)
    ei = [error_index(*rec.spike_times("th", b), rec.smc_onsets_ms[b], DURATION_MS) for b in range(N_BRAINS)]
    out = {"ei": np.array(ei)}
    span_s = (DURATION_MS - FROM_MS) / 1000.0
    for nuc in NUCLEI:
        out[f"rate_{nuc}_hz"] = np.array(
            [(rec.spike_times(nuc, b)[0] >= FROM_MS).sum() / 10 / span_s for b in range(N_BRAINS)]
        )
    return out


@pytest.mark.parametrize("condition", ["pd", "healthy"])
@pytest.mark.parametrize("stat", ["ei", *(f"rate_{n}_hz" for n in NUCLEI)])
def test_float32_within_three_standard_errors_of_the_original(condition: str, stat: str) -> None:
    ref = REFERENCE[condition]["stats"][stat]
    got = per_brain(condition)[stat]
    se = np.hypot(ref["se"], got.std(ddof=1) / np.sqrt(got.size))
    diff = got.mean() - ref["mean"]
    assert abs(diff) <= K_SE * se, (
        f"float32 {condition} {stat}: {got.mean():.4f} over {got.size} brains vs original {ref['mean']:.4f}: "
        f"{diff / se:+.2f} combined SE (allowed ±{K_SE})"
    )


def test_float32_brain_is_bit_identical_whatever_the_batch_and_threads() -> None:
    """Brain i of a batch of 17 (groups 8 + 8 + 1) = of 12 (8 + 4), 7 (4 + 2 + 1), 3 and 1, with 1 or 2 threads.
    The DBS frequency differs per brain, so brain i's frequency is fixed by computing it for the batch of 17."""
    freqs = np.linspace(0.0, 180.0, 17)
    whole = []
    for n_brains, n_threads in ((17, 1), (17, 2), (12, 2), (7, 1), (3, 2), (1, 1)):
        sim = BrainBatch.from_seed("pd", seed=4, n_brains=n_brains, n_threads=n_threads, precision="float32")
        recs = [sim.run(60.0, dbs_hz=freqs[:n_brains]), sim.run(40.0, dbs_hz=130.0)]
        got = []
        for b in range(n_brains):
            h = hashlib.sha256(np.ascontiguousarray(sim.state[b]).tobytes())
            for rec in recs:
                h.update(rec.spike_steps[b].tobytes() + rec.spike_cells[b].tobytes() + rec.gpi_v_1khz[b].tobytes())
            got.append(h.hexdigest())
        if not whole:
            whole = got
        bad = [b for b in range(n_brains) if got[b] != whole[b]]
        assert not bad, f"float32 brains {bad} differ in a batch of {n_brains} with {n_threads} threads"


def test_float32_window_splitting_is_invisible() -> None:
    whole = BrainBatch.from_seed("pd", seed=11, n_brains=3, precision="float32")
    parts = BrainBatch.from_seed("pd", seed=11, n_brains=3, precision="float32")
    rw = whole.run(200.0, dbs_hz=130.0)
    rp = [parts.run(50.0, dbs_hz=130.0) for _ in range(4)]
    np.testing.assert_array_equal(whole.state, parts.state)
    for b in range(3):
        np.testing.assert_array_equal(rw.spike_steps[b], np.concatenate([r.spike_steps[b] for r in rp]))
    np.testing.assert_array_equal(rw.gpi_v_1khz, np.concatenate([r.gpi_v_1khz for r in rp], axis=1))


@pytest.mark.parametrize("condition,dbs_hz", CASES)
def test_float32_tracks_float64_within_tolerance(condition: str, dbs_hz: float | None) -> None:
    f64 = BrainBatch.from_seed(condition, seed=1, n_brains=32)
    f32 = BrainBatch.from_seed(condition, seed=1, n_brains=32, precision="float32")
    worst_mv = 0.0
    for _ in range(20):
        f64.run(1.0, dbs_hz=dbs_hz), f32.run(1.0, dbs_hz=dbs_hz)
        worst_mv = max(worst_mv, float(np.abs(f64.state[:, VOLTAGE_ROWS] - f32.state[:, VOLTAGE_ROWS]).max()))
    assert worst_mv <= V_TOL_MV, f"float32 voltages differ from float64 by {worst_mv:.3g} mV within 20 ms"
    r64, r32 = f64.run(1000.0, dbs_hz=dbs_hz).rates_hz(), f32.run(1000.0, dbs_hz=dbs_hz).rates_hz()
    se = np.hypot(r64.std(axis=0, ddof=1), r32.std(axis=0, ddof=1)) / np.sqrt(32)
    diff = r32.mean(axis=0) - r64.mean(axis=0)
    assert (np.abs(diff) <= K_SE * np.maximum(se, 0.05)).all(), f"rate differences {diff} Hz vs SE {se}"


def test_precision_is_validated() -> None:
    with pytest.raises(ValueError, match="precision must be one of"):
        BrainBatch.from_seed("pd", seed=0, n_brains=1, precision="float16")
    with pytest.raises(ValueError, match="needs impl='kernel'"):
        BrainBatch.from_seed("pd", seed=0, n_brains=1, impl="reference", precision="float32")
