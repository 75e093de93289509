"""Fidelity against statistics of the original model code (reference/bgm_original.json; issue 2, must-show 2).

For every condition in the reference file: 8 independent brains (seed 2026, brains 0..7) × 1000 ms on the kernel;
the mean whole-run EI and the mean rate of each nucleus must fall inside the file's bands, which are
mean ± max(1.5 sd, 0.03) for EI and mean ± max(1.5 sd, 10 %, 1 Hz) for rates over >= 8 brains of the original.
Beta power, which the original code does not compute, is checked for its ordering (bgm.md §9).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from dbsope.bgm import BrainBatch, NUCLEI
from dbsope.bgm.biomarkers import beta_power, error_index

REFERENCE = Path(__file__).resolve().parents[1] / "dbsope" / "bgm" / "bgm_original.json"
N_BRAINS, SEED, DURATION_MS, SKIP_MS = 8, 2026, 1000.0, 200.0
CONDITIONS = json.loads(REFERENCE.read_text())["conditions"]


@lru_cache(maxsize=None)
def simulate(name: str) -> dict[str, float]:
    c = CONDITIONS[name]
    sim = BrainBatch.from_seed(c["condition"], seed=SEED, n_brains=N_BRAINS)
    rec = sim.run(DURATION_MS, dbs_hz=float(c["dbs_hz"]))
    out = {"ei": float(np.mean([error_index(*rec.spike_times("th", b), rec.smc_onsets_ms[b], DURATION_MS) for b in range(N_BRAINS)]))}
    for nuc in NUCLEI:
        counts = [(rec.spike_times(nuc, b)[0] >= SKIP_MS).sum() for b in range(N_BRAINS)]
        out[nuc] = float(np.mean(counts)) / 10 / ((DURATION_MS - SKIP_MS) / 1000.0)
    out["beta"] = float(np.mean([beta_power(rec.gpi_v_1khz[b, int(SKIP_MS) :]) for b in range(N_BRAINS)]))
    return out


@pytest.mark.parametrize("name", sorted(CONDITIONS))
def test_ei_and_rates_within_original_bands(name: str) -> None:
    got, c = simulate(name), CONDITIONS[name]
    lo, hi = c["ei_band"]
    assert lo <= got["ei"] <= hi, f"{name}: mean EI {got['ei']:.3f} outside the original's band [{lo}, {hi}]"
    for nuc in NUCLEI:
        lo, hi = c["rates_hz_band"][nuc]
        assert lo <= got[nuc] <= hi, f"{name}: {nuc} rate {got[nuc]:.2f} Hz outside the original's band [{lo}, {hi}]"


def test_beta_power_ordering() -> None:
    """bgm.md §9: PD beta several times healthy; 130/180-Hz DBS lowers it to or below healthy."""
    healthy, pd = simulate("healthy")["beta"], simulate("pd")["beta"]
    assert pd > 3 * healthy, f"PD beta {pd:.2f} mV² is not several times healthy {healthy:.2f} mV²"
    for name in ("pd_dbs130", "pd_dbs180"):
        assert simulate(name)["beta"] < healthy, f"{name} beta {simulate(name)['beta']:.3f} is not below healthy"
