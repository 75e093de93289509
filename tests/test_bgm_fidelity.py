"""Fidelity against statistics of the original model code (reference/bgm_original.json; issue 2, must-show 2).

For every condition in the reference file: 8 independent brains (seed 2026, brains 0..7) × 1000 ms on the kernel;
the mean whole-run EI and the mean rate of each nucleus must fall inside the file's bands, which are
mean ± max(1.5 sd, 0.03) for EI and mean ± max(1.5 sd, 10 %, 1 Hz) for rates over >= 8 brains of the original.
Beta power, which the original code does not compute, is checked for its ordering (bgm.md §9).
"""

from __future__ import annotations

from functools import cache

import pytest

from dbsope.bgm import NUCLEI
from dbsope.bgm.fidelity import reference, simulate_condition

CONDITIONS = reference()


@cache
def simulate(name: str) -> dict[str, float]:
    return simulate_condition(name, seed=2026, n_brains=8, duration_ms=1000.0)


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
