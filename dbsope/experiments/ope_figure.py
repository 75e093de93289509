"""Drawing of Figs. 9-10 (paper §5.1) from a ``ope_benchmark.BenchmarkResult``: RMSE (left) and Spearman rank
correlation (right) against |ρ^μ|, mean ± std over the repetitions; the paper's three estimators in the top row,
the project's extras (with DL-MDP repeated for reference) in the bottom row. Shared by the two notebooks."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from dbsope.experiments.ope_estimates import EXTRA_METHODS, METHOD_LABELS, PAPER_METHODS

PROBLEM_TITLES = {"pattern": "DBS pattern control (§5.1.1)", "frequency": "DBS frequency control (§5.1.2)"}
_STYLE: dict[str, dict[str, Any]] = {
    "dlmdp": {"color": "#d62728", "marker": "o"}, "deis": {"color": "#1f77b4", "marker": "s"},
    "pdwis": {"color": "#2ca02c", "marker": "^"}, "fqe": {"color": "#9467bd", "marker": "D"},
    "dr": {"color": "#8c564b", "marker": "v"}, "wdr": {"color": "#e377c2", "marker": "<"},
    "feedforward": {"color": "#ff7f0e", "marker": ">"}, "pdis": {"color": "#7f7f7f", "marker": "x"},
    "wis": {"color": "#bcbd22", "marker": "+"}, "tis": {"color": "#17becf", "marker": "*"},
    "tpdis": {"color": "#393b79", "marker": "P"},
}  # fmt: skip


def draw_panel(ax: Axes, result: Any, metric: str, methods: Sequence[str], reference: str | None = None) -> None:
    """One panel: ``metric`` mean ± std over repetitions against the data size, one line per method."""
    x = np.asarray(result.n_tuples, dtype=float)
    for m in methods:
        if m not in result.tables["methods"]:
            continue
        row = result.tables["methods"][m][metric]
        mean = np.array([np.nan if v is None else v for v in row["mean"]], dtype=float)
        std = np.array([np.nan if v is None else v for v in row["std"]], dtype=float)
        style = dict(_STYLE.get(m, {}))
        ls = "--" if m == reference else "-"
        ax.errorbar(x, mean, yerr=std, label=METHOD_LABELS.get(m, m), ls=ls, capsize=3, ms=4, lw=1.2, **style)
    ax.set_xticks(x)
    ax.set_xticklabels([f"{int(v):,}" for v in x], fontsize=7)
    ax.set_xlabel(r"$|\rho^\mu|$ (logged transitions)")
    ax.set_ylabel("RMSE (discounted return)" if metric == "rmse" else "Spearman rank correlation")
    if metric == "spearman":
        ax.set_ylim(-1.05, 1.05)
        ax.axhline(0.0, color="0.7", lw=0.6)
    ax.grid(alpha=0.3)


def draw_benchmark(fig: Figure, result: Any) -> np.ndarray:
    """The 2 × 2 figure: row 1 the paper's estimators (DL-MDP, DEIS, PDWIS), row 2 the extras; returns the axes."""
    axes = fig.subplots(2, 2)
    extras = ["dlmdp", *[m for m in EXTRA_METHODS if m in result.tables["methods"]]]
    for row, (methods, ref) in enumerate(((PAPER_METHODS, None), (extras, "dlmdp"))):
        for col, metric in enumerate(("rmse", "spearman")):
            draw_panel(axes[row, col], result, metric, methods, ref)
        axes[row, 1].legend(fontsize=6.5, loc="lower right")
    axes[0, 0].set_title("paper's estimators: RMSE", fontsize=9)
    axes[0, 1].set_title("paper's estimators: rank correlation", fontsize=9)
    axes[1, 0].set_yscale("log", nonpositive="clip")  # the unweighted IS estimators are 10-50x off
    axes[1, 0].set_title("project's extras (DL-MDP dashed): RMSE, log scale", fontsize=9)
    axes[1, 1].set_title("project's extras: rank correlation", fontsize=9)
    gt = result.ground_truth_summary["targets"]
    fig.suptitle(f"{PROBLEM_TITLES[result.config.problem]}: OPE of {len(result.truths)} targets "
                 f"(true J: mean {gt['mean']:.2f}, range [{gt['min']:.2f}, {gt['max']:.2f}]), "
                 f"mean ± std over {result.config.n_repetitions} repetitions", fontsize=9)  # fmt: skip
    return axes
