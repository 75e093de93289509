"""The verdict tables (``dbsope.verdicts``), the verdict rules of Figs. 5-6 and 9-10, and the estimator styles of
Figs. 9-10 for estimators the drawing code has never seen."""

from __future__ import annotations

import types

import matplotlib.pyplot as plt
import numpy as np
import pytest

from dbsope import verdicts
from dbsope.experiments import biomarker_figure, ope_figure
from dbsope.verdicts import DOES_NOT_HOLD, HOLDS, PARTLY, UNDETERMINED, Verdict, VerdictTable


def test_statuses_and_their_rules() -> None:
    assert [verdicts.from_count(k, 4) for k in (4, 3, 0)] == [HOLDS, PARTLY, DOES_NOT_HOLD]
    assert [verdicts.level_status(v, 0.025, 0.1) for v in (0.02, 0.025, 0.05, 0.2)] == [
        HOLDS,
        HOLDS,
        PARTLY,
        DOES_NOT_HOLD,
    ]
    with pytest.raises(ValueError, match="status must be one of"):
        Verdict("c", "n", "mostly")
    with pytest.raises(ValueError, match="n_holding"):
        verdicts.from_count(5, 4)
    with pytest.raises(ValueError, match="at least one row"):
        VerdictTable("Fig. 0", [], "paper")


def test_table_renders_html_markdown_and_text() -> None:
    rows = [Verdict("a < b | always", "0.1 vs 0.2", HOLDS, "at every size"), Verdict("c", "n/a", UNDETERMINED)]
    table = VerdictTable("Fig. 9", rows, "paper")
    html = table._repr_html_()
    assert f"class='{verdicts.TABLE_CLASS}'" in html and "a &lt; b | always" in html and "undetermined" in html
    assert "| a < b \\| always | 0.1 vs 0.2 (at every size) | **holds** |" in table._repr_markdown_()
    assert "HOLDS" in repr(table) and "smoke" not in table.caption()
    assert "say nothing about the paper" in VerdictTable("Fig. 9", rows, "smoke").caption()
    assert table.to_sidecar()[0] == {
        "claim": "a < b | always",
        "this_run": "0.1 vs 0.2",
        "status": HOLDS,
        "criterion": "at every size",
    }


def _row(e: float, e_sd: float, b: float, b_sd: float) -> dict[str, float]:
    return {"e_bar_mean": e, "e_bar_std": e_sd, "beta_bar_mean_mv2": b, "beta_bar_std_mv2": b_sd}


def test_biomarker_verdicts_follow_healthy_range_and_threshold() -> None:
    sidecar = {
        "thresholds": {"xi_e": 0.1, "xi_beta_mv2": 9.9},
        "biomarker_table": {
            "healthy": _row(0.010, 0.007, 2.8, 0.45),
            "pd": _row(0.39, 0.08, 15.9, 2.5),
            "pd_180hz": _row(0.010, 0.03, 0.47, 1.0),
            "rl_pattern": _row(0.22, 0.04, 8.6, 0.8),
            "rl_frequency": _row(0.024, 0.03, 5.8, 1.2),
        },
    }
    ei = [v.status for v in biomarker_figure.verdicts(sidecar, "ei")]
    beta = [v.status for v in biomarker_figure.verdicts(sidecar, "beta")]
    assert ei == [HOLDS, HOLDS, DOES_NOT_HOLD, HOLDS]  # healthy limit 0.010 + 2 * 0.007 = 0.024
    assert beta == [HOLDS, HOLDS, PARTLY, PARTLY]  # healthy limit 2.8 + 2 * 0.45 = 3.7 < 5.8, 8.6 < 9.9
    del sidecar["biomarker_table"]["rl_pattern"]
    assert len(biomarker_figure.verdicts(sidecar, "ei")) == 3, "a missing RL row is left out, not guessed"


def test_ope_verdicts_count_sizes_and_leave_undefined_ones_out() -> None:
    claims = [
        {
            "claim": "DL-MDP RMSE < PDWIS RMSE at every data size",
            "holds": True,
            "per_size": [{"n_tuples": n, "dlmdp": 0.1, "pdwis": 0.2, "holds": True} for n in (10, 20)],
        },
        {
            "claim": "DL-MDP Spearman > DEIS Spearman at every data size",
            "holds": False,
            "per_size": [
                {"n_tuples": 10, "dlmdp": 0.9, "deis": 0.8, "holds": True},
                {"n_tuples": 20, "dlmdp": 0.7, "deis": 0.8, "holds": False},
                {"n_tuples": 30, "dlmdp": None, "deis": 0.8, "holds": None},
            ],
        },
        {"claim": "x", "holds": None, "per_size": [{"n_tuples": 10, "dlmdp": None, "deis": None, "holds": None}]},
    ]
    out = ope_figure.verdicts({"paper_claims": claims})
    assert [v.status for v in out] == [HOLDS, PARTLY, UNDETERMINED]
    assert "holds at 1 of 2 sizes" == out[1].criterion and "30: n/a vs 0.80" in out[1].this_run


def _fake_result(methods: list[str]) -> types.SimpleNamespace:
    n = [100, 200, 300]
    rng = np.random.default_rng(0)
    row = lambda lo, hi: {"mean": list(rng.uniform(lo, hi, 3)), "std": [0.5, None, 0.1]}  # noqa: E731
    tables = {"methods": {m: {"rmse": row(0.1, 2.0), "spearman": row(0.6, 0.99)} for m in methods}}
    return types.SimpleNamespace(
        n_tuples=n,
        tables=tables,
        truths=np.zeros(20),
        config=types.SimpleNamespace(problem="frequency", n_repetitions=3),
        ground_truth_summary={"targets": {"mean": 0.9, "min": 0.5, "max": 1.3}},
    )


def test_unknown_estimators_are_drawn_with_their_own_style_and_spearman_bars_stay_in_range() -> None:
    methods = ["dlmdp", "deis", "pdwis", "fqe", "dr", "dlmdp_plus", "new_estimator"]
    styles = ope_figure.method_styles(methods)
    pairs = [(s["color"], s["marker"]) for s in styles.values()]
    assert len(set(pairs)) == len(pairs), "every estimator needs its own colour and marker"
    assert ope_figure.display_name("pdwis") == "PDWIS" and ope_figure.display_name("dlmdp_plus") == "DL-MDP+"
    fig = plt.figure()
    axes = ope_figure.draw_benchmark(fig, _fake_result(methods))
    labels = [t.get_text() for t in axes[1, 1].get_legend().get_texts()]
    assert labels == ["DL-MDP (reference)", "FQE", "DR", "DL-MDP+", "new_estimator"]
    for container in axes[0, 1].containers:
        for segs in container.lines[2]:
            ys = np.concatenate([s[:, 1] for s in segs.get_segments()])
            assert ys.min() >= -1.0 - 1e-12 and ys.max() <= 1.0 + 1e-12
    assert [t.get_text() for t in axes[1, 0].get_yticklabels() if t.get_text()], "log axis needs tick labels"
    plt.close(fig)
