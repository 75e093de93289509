"""The simulator against statistics of the original model code (reference statistics shipped as bgm_original.json).

``fidelity_table()`` runs every condition of the reference file on independent brains and sets the means of the
whole-run EI (bgm.md §7.1), firing rates from 200 ms on and GPi beta power beside the original's means and bands::

    python -m dbsope.bgm.fidelity            # markdown table, 8 brains × 1000 ms per condition
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from dbsope.bgm.batch import BrainBatch
from dbsope.bgm.biomarkers import beta_power, error_index
from dbsope.bgm.params import N_CELLS, NUCLEI

REFERENCE_PATH = Path(__file__).with_name("bgm_original.json")
SKIP_MS = 200.0
"""Rates and beta from 200 ms to the end, as the reference statistics (and the EI's first scored pulse)."""


@lru_cache(maxsize=1)
def reference() -> dict[str, Any]:
    """The original code's statistics per condition (``conditions`` of bgm_original.json)."""
    return json.loads(REFERENCE_PATH.read_text())["conditions"]


def simulate_condition(name: str, seed: int = 2026, n_brains: int = 8, duration_ms: float = 1000.0) -> dict[str, float]:
    """Mean EI, rates (Hz) per nucleus and beta (mV²) over ``n_brains`` brains of ``seed`` for one condition."""
    c = reference()[name]
    sim = BrainBatch.from_seed(c["condition"], seed=seed, n_brains=n_brains)
    rec = sim.run(duration_ms, dbs_hz=float(c["dbs_hz"]))
    ei = [error_index(*rec.spike_times("th", b), rec.smc_onsets_ms[b], duration_ms) for b in range(n_brains)]
    out = {"ei": float(np.mean(ei))}
    span_s = (duration_ms - SKIP_MS) / 1000.0
    for nuc in NUCLEI:
        counts = [(rec.spike_times(nuc, b)[0] >= SKIP_MS).sum() for b in range(n_brains)]
        out[nuc] = float(np.mean(counts)) / N_CELLS / span_s
    out["beta"] = float(np.mean([beta_power(rec.gpi_v_1khz[b, int(SKIP_MS) :]) for b in range(n_brains)]))
    return out


def fidelity_table(seed: int = 2026, n_brains: int = 8, duration_ms: float = 1000.0) -> str:
    """A markdown table: per condition and statistic, this simulator's mean, the original's mean and its band."""
    rows = ["| condition | statistic | dbsope | original mean | original band | in band |", "|---|---|---|---|---|---|"]
    for name, c in reference().items():
        got = simulate_condition(name, seed, n_brains, duration_ms)
        stats = [("EI", got["ei"], c["ei_mean"], c["ei_band"])]
        stats += [(f"{n} rate (Hz)", got[n], c["rates_hz_mean"][n], c["rates_hz_band"][n]) for n in NUCLEI]
        for label, value, mean, (lo, hi) in stats:
            rows.append(
                f"| {name} | {label} | {value:.3f} | {mean:.3f} | [{lo}, {hi}] | "
                f"{'yes' if lo <= value <= hi else 'NO'} |"
            )
        rows.append(f"| {name} | GPi beta (mV²) | {got['beta']:.3f} | {c['beta_mv2_mean']:.3f} | (not banded) | |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(fidelity_table())
