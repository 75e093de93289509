"""``benchmarks/float32_estimators.py``: the pass rules that compare float32-data estimates with the stored float64
repetitions, on synthetic estimates with known answers, and its argument checks (no simulation, no fit)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import float32_estimators as fe  # noqa: E402

RNG = np.random.default_rng(0)
TRUTHS = np.linspace(-1.5, 1.5, 20)
REP0 = TRUTHS + RNG.normal(0.0, 0.1, 20)
REP1 = TRUTHS + RNG.normal(0.0, 0.1, 20)
REP2 = TRUTHS + RNG.normal(0.0, 0.1, 20)


def test_abs_diff_counts_only_finite_pairs_and_flags_a_lost_value() -> None:
    d = fe.abs_diff([1.0, 2.0, np.nan, 4.0], [1.5, 2.0, np.nan, 3.0])
    assert (d["mean"], d["max"], d["n"], d["nonfinite_mismatch"]) == (0.5, 1.0, 3, 0)
    assert fe.abs_diff([1.0, np.inf], [1.0, 2.0])["nonfinite_mismatch"] == 1
    with pytest.raises(ValueError, match="equal length"):
        fe.abs_diff([1.0, 2.0], [1.0])


def test_identical_estimates_pass() -> None:
    row = fe.compare_estimates(REP0, [REP0, REP1, REP2])
    assert row["d32"]["mean"] == 0.0 and row["d32"]["max"] == 0.0 and row["pass"]
    assert all(m["pass"] and m["diff"] == 0.0 for m in fe.compare_metrics(REP0, [REP0, REP1, REP2], TRUTHS).values())


def test_an_estimate_set_as_far_as_another_repetition_passes_and_a_shifted_one_fails() -> None:
    assert fe.compare_estimates(REP2, [REP0, REP1, REP2])["pass"]  # rep 2 against itself as the yardstick
    spread = max(np.abs(REP1 - REP0).max(), np.abs(REP2 - REP0).max())
    shifted = fe.compare_estimates(REP0 + 1.01 * spread, [REP0, REP1, REP2])
    assert not shifted["pass"] and not shifted["mean_ok"] and not shifted["max_ok"]
    one_outlier = REP0.copy()
    one_outlier[3] += 1.01 * spread  # the mean stays within, the max does not
    row = fe.compare_estimates(one_outlier, [REP0, REP1, REP2])
    assert row["mean_ok"] and not row["max_ok"] and not row["pass"]


def test_a_lost_value_fails_even_within_the_spread() -> None:
    lost = REP0.copy()
    lost[0] = np.nan
    row = fe.compare_estimates(lost, [REP0, REP1, REP2])
    assert row["mean_ok"] and row["max_ok"] and not row["pass"]
    with pytest.raises(ValueError, match="yardstick"):
        fe.compare_estimates(REP0, [REP0])


def test_metrics_are_the_projects_and_a_reversed_ranking_fails() -> None:
    from dbsope.ope import metrics

    m = fe.cell_metrics(REP0, TRUTHS)
    assert m["rmse"] == pytest.approx(metrics.rmse(REP0, TRUTHS))
    assert m["spearman"] == pytest.approx(metrics.spearman(REP0, TRUTHS)[0])
    assert m["regret_at_1"] == metrics.regret_at_1(REP0, TRUTHS)
    assert all(math.isnan(v) for v in fe.cell_metrics([np.nan, *REP0[1:]], TRUTHS).values())
    rows = fe.compare_metrics(-REP0, [REP0, REP1, REP2], TRUTHS)
    assert not rows["spearman"]["pass"] and rows["spearman"]["float32"] < -0.9
    assert not rows["regret_at_1"]["pass"] and rows["regret_at_1"]["float32"] == 1.0


def test_arguments_name_the_parameter_and_the_allowed_values() -> None:
    fe.check_args(["pattern", "frequency"], [3, 15], ["is", "fqe"])
    with pytest.raises(ValueError, match=r"--problems: unknown \['both'\]; allowed: \['frequency', 'pattern'\]"):
        fe.check_args(["both"], [3], ["is"])
    with pytest.raises(ValueError, match=r"--ks: \[4\] not a pattern data size; allowed: \[3, 6, 9, 12, 15\]"):
        fe.check_args(["pattern"], [3, 4], ["is"])
    with pytest.raises(ValueError, match=r"--families: unknown \['dr'\]; allowed: \['dlmdp', 'is'"):
        fe.check_args(["frequency"], [15], ["dr"])
    with pytest.raises(ValueError, match="--problems"):
        fe.check_args([], [3], ["is"])
    with pytest.raises(SystemExit):
        fe.main(["--ks", "16"])
    with pytest.raises(ValueError, match=r"--seed-noise must be one of \['failures', 'all'\]"):
        fe.run_cells(["pattern"], [3], ["is"], "/tmp/unused", seed_noise="some")


def test_summary_counts_failures_and_the_direction_of_flagged_metrics() -> None:
    import float32_estimators_report as rp

    def row(est32: np.ndarray, k: int) -> dict:
        return {
            "problem": "pattern",
            "family": "is",
            "method": "pdis",
            "k": k,
            "n_tuples": 800 * k,
            "estimates": fe.compare_estimates(est32, [REP0, REP1, REP2]),
            "metrics": fe.compare_metrics(est32, [REP0, REP1, REP2], TRUTHS),
            "float32_producer": {"cpu_s": 1.0},
            "float64_producer": {"wall_s": 2.0},
        }

    rows = [row(REP0, 3), row(-REP0, 6), row(TRUTHS.copy(), 9)]  # identical, reversed, perfect
    s = rp.summary(rows)
    assert (s["rows"], s["estimates_pass"]) == (3, 2)
    assert [f["k"] for f in s["estimate_failures"]] == [6]
    flagged = {(f["k"], f["metric"]): f["float32_better"] for f in rp.flagged_metrics(rows)}
    assert flagged[(6, "spearman")] is False and flagged[(6, "rmse")] is False
    assert all(better for (k, _), better in flagged.items() if k == 9)  # the perfect estimate is only ever better
    text = rp.report(rows, {})
    assert "2 of 3 (problem, method, k) estimate sets pass" in text and "failure: pattern pdis k = 6" in text


def test_float32_estimates_can_be_scored_against_their_own_truth() -> None:
    truths32 = TRUTHS + 0.3  # a level shift of every target's value (e.g. another ξ_β)
    shifted = REP0 + 0.3
    against64 = fe.compare_metrics(shifted, [REP0, REP1, REP2], TRUTHS)
    against32 = fe.compare_metrics(shifted, [REP0, REP1, REP2], TRUTHS, truths32)
    assert not against64["rmse"]["pass"] and against64["spearman"]["pass"]
    assert against32["rmse"]["float32"] == pytest.approx(against32["rmse"]["float64"][0]) and against32["rmse"]["pass"]
