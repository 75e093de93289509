"""The comparison rules of ``benchmarks/float32_algorithm1.py`` on small synthetic runs (no simulation)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "float32_algorithm1.py"
_spec = importlib.util.spec_from_file_location("float32_algorithm1", _PATH)
assert _spec and _spec.loader
f32a1 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(f32a1)


def test_run_statistics_uses_late_visits_and_finite_selections() -> None:
    """The return is the mean over visits from ``claim_from_episode`` on; regret and rank correlation skip NaN; a
    run without selections has neither; no late visit is an error."""
    arrays = {
        "visit_episode": np.array([0, 10, 25, 30]),
        "return_undiscounted": np.array([100.0, 120.0, 150.0, 160.0]),
        "regret": np.array([0.2, np.nan, 0.4]),
        "rank_corr": np.array([0.5, 0.7, np.nan]),
    }
    stats = f32a1.run_statistics(arrays, 25)
    assert stats == {"return": 155.0, "regret": pytest.approx(0.3), "rank_corr": pytest.approx(0.6)}
    no_selection = {k: arrays[k] for k in ("visit_episode", "return_undiscounted")}
    assert set(f32a1.run_statistics(no_selection, 25)) == {"return"}
    with pytest.raises(ValueError, match="claim_from_episode=31"):
        f32a1.run_statistics(arrays, 31)


def test_agrees_is_a_prediction_interval() -> None:
    """Reference 1, 2, 3, 4 (mean 2.5, std 1.291, n 4): the half-width is std·√(1 + 1/4) = 1.443, so 2.5 + 3·1.443
    is on the edge and a hair beyond it fails; the reference's own mean has z = 0; fewer than 2 runs is an error."""
    ref = np.array([1.0, 2.0, 3.0, 4.0])
    half = ref.std(ddof=1) * math.sqrt(1.25)
    assert f32a1.agrees(2.5, ref)["z"] == 0.0
    assert f32a1.agrees(2.5 + 3 * half - 1e-9, ref)["ok"]
    assert not f32a1.agrees(2.5 + 3 * half + 1e-6, ref)["ok"]
    assert not f32a1.agrees(2.5 - 3 * half - 1e-6, ref)["ok"]
    with pytest.raises(ValueError, match="at least 2"):
        f32a1.agrees(1.0, np.array([1.0]))


def test_parse_runs_checks_method_and_seed() -> None:
    assert f32a1.parse_runs(["ope:0", "random:3"], ("ope", "random"), (0, 1, 2, 3)) == [("ope", 0), ("random", 3)]
    for bad in ("greedy:0", "ope:4", "ope", "ope:x"):
        with pytest.raises(ValueError, match="METHOD:SEED"):
            f32a1.parse_runs([bad], ("ope", "random"), (0, 1, 2, 3))
