"""The simulator held to the original code's standard error (issue 23, item 2).

``fixtures/bgm_original_more.json`` (a copy of shared/reference/bgm_original_more.json) holds per-seed statistics
of the original So-Kent-Grill code under Octave: 32 PD and 16 healthy seeds, 1000 ms each, no DBS. Here
``N_BRAINS`` = 64 independent brains per condition (seed 2323, brains 0..63, kernel) × 1000 ms; for the whole-run
EI and the rate of each nucleus (upward crossings with t in [200, 1000] ms, per cell per second) the two means must
agree within ``K_SE`` = 3 combined standard errors, sqrt(se_original² + se_dbsope²), se = sd (ddof 1) / sqrt(n).

Kernel and reference share params.py and stimulus.py, so only a comparison with the original's numbers catches a
shared mistake: e.g. an SMC rate of 15.5 Hz instead of 14 moves the healthy TH rate by ≈ 1.3 Hz against a band
of ≈ 0.7 Hz (checked by planting it). Cost: 128 brain-seconds on the kernel, ≈ 7 CPU-s.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from dbsope.bgm import BrainBatch
from dbsope.bgm.biomarkers import error_index

REFERENCE = json.loads((Path(__file__).parent / "fixtures" / "bgm_original_more.json").read_text())["conditions"]
N_BRAINS = 64
SEED = 2323
DURATION_MS = 1000.0
FROM_MS = 200.0
K_SE = 3.0
NUCLEI = ("th", "stn", "gpe", "gpi")
N_CELLS = 10


@cache
def per_brain(condition: str) -> dict[str, np.ndarray]:
    """EI and per-nucleus rates (Hz) of each of N_BRAINS brains, computed here from the raw recording."""
    sim = BrainBatch.from_seed(condition, seed=SEED, n_brains=N_BRAINS, impl="kernel")
    rec = sim.run(DURATION_MS)
    out = {
        "ei": np.array(
            [error_index(*rec.spike_times("th", b), rec.smc_onsets_ms[b], DURATION_MS) for b in range(N_BRAINS)]
        )
    }
    span_s = (DURATION_MS - FROM_MS) / 1000.0
    for nuc in NUCLEI:
        out[f"rate_{nuc}_hz"] = np.array(
            [(rec.spike_times(nuc, b)[0] >= FROM_MS).sum() / N_CELLS / span_s for b in range(N_BRAINS)]
        )
    return out


def test_reference_fixture_is_the_shared_file() -> None:
    """The fixture carries the sample sizes the tolerances assume (32 PD, 16 healthy seeds)."""
    assert REFERENCE["pd"]["stats"]["ei"]["n"] == 32 and REFERENCE["healthy"]["stats"]["ei"]["n"] == 16
    for c in REFERENCE.values():
        ei = np.array([r["ei"] for r in c["runs"]])
        assert ei.size == c["stats"]["ei"]["n"]
        assert np.isclose(ei.mean(), c["stats"]["ei"]["mean"]) and np.isclose(ei.std(ddof=1), c["stats"]["ei"]["sd"])


@pytest.mark.parametrize("condition", ["pd", "healthy"])
@pytest.mark.parametrize("stat", ["ei", *(f"rate_{n}_hz" for n in NUCLEI)])
def test_mean_within_three_combined_standard_errors(condition: str, stat: str) -> None:
    ref = REFERENCE[condition]["stats"][stat]
    got = per_brain(condition)[stat]
    se = np.hypot(ref["se"], got.std(ddof=1) / np.sqrt(got.size))
    diff = got.mean() - ref["mean"]
    assert abs(diff) <= K_SE * se, (
        f"{condition} {stat}: dbsope mean {got.mean():.4f} over {got.size} brains vs original {ref['mean']:.4f} "
        f"over {ref['n']} seeds: difference {diff:+.4f} = {diff / se:+.2f} combined SE (allowed ±{K_SE})"
    )
