"""Figs. 9-10 (paper §5.1) from a ``ope_benchmark.BenchmarkResult``: RMSE (left) and Spearman rank correlation
(right) against |ρ^μ|, mean ± std over the repetitions; the paper's three estimators in the top row, every other
estimator the result holds (with DL-MDP dashed for reference) in the bottom row; the tables, the verdict and the
closing note. Shared by ``fig09_ope_pattern`` and ``fig10_ope_frequency``.

Estimators are drawn in the order of the result's tables; one the styles below do not know gets its own colour and
marker from a reserve, so a new estimator appears without edits. Display names are the paper's (``DISPLAY_NAMES``;
PDWIS is the paper's step-wise weighted IS), else ``ope_estimates.METHOD_LABELS``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

from dbsope.experiments.ope_estimates import METHOD_LABELS, PAPER_METHODS
from dbsope.problems import control_problem
from dbsope.verdicts import DOES_NOT_HOLD, HOLDS, PARTLY, UNDETERMINED, Verdict, from_count

DISPLAY_NAMES = {
    "dlmdp": "DL-MDP",
    "deis": "DEIS",
    "pdwis": "PDWIS",
    "pdis": "PDIS",
    "wis": "WIS",
    "tis": "TIS",
    "fqe": "FQE",
    "dr": "DR",
    "wdr": "WDR",
    "feedforward": "feed-forward model",
}
_STYLE: dict[str, dict[str, Any]] = {
    "dlmdp": {"color": "#d62728", "marker": "o"},
    "deis": {"color": "#1f77b4", "marker": "s"},
    "pdwis": {"color": "#2ca02c", "marker": "^"},
    "fqe": {"color": "#9467bd", "marker": "D", "mfc": "none"},
    "dr": {"color": "#8c564b", "marker": "v"},
    "wdr": {"color": "#e377c2", "marker": "<"},
    "feedforward": {"color": "#ff7f0e", "marker": ">"},
    "pdis": {"color": "#7f7f7f", "marker": "x"},
    "wis": {"color": "#bcbd22", "marker": "+"},
    "tis": {"color": "#17becf", "marker": "*"},
    "tpdis": {"color": "#393b79", "marker": "P"},
    "dlmdp_plus": {"color": "#000000", "marker": "o", "lw": 2.0},
}
_RESERVE_COLORS = ("#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#e6550d", "#31a354")
_RESERVE_MARKERS = ("X", "h", "p", "d", "H", "8", "1")
OFFSET_FRACTION = 0.012
"""Each estimator's points are shifted by this fraction of the x span per rank, so equal values stay visible."""


def display_name(method: str) -> str:
    """The one name an estimator has in figures and tables."""
    return DISPLAY_NAMES.get(method) or METHOD_LABELS.get(method, method)


def method_styles(methods: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Colour and marker per method: the fixed ones, then the reserve in order for methods without one."""
    unknown = [m for m in methods if m not in _STYLE]
    styles = {m: dict(_STYLE[m]) for m in methods if m in _STYLE}
    for i, m in enumerate(unknown):
        styles[m] = {
            "color": _RESERVE_COLORS[i % len(_RESERVE_COLORS)],
            "marker": _RESERVE_MARKERS[(i // len(_RESERVE_COLORS) + i) % len(_RESERVE_MARKERS)],
        }
    return styles


def _row(result: Any, method: str, metric: str, stat: str) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in result.tables["methods"][method][metric][stat]], float)


def draw_panel(ax: Axes, result: Any, metric: str, methods: Sequence[str], reference: str | None = None) -> None:
    """One panel: ``metric`` mean ± std over repetitions against the data size, one line per method (Spearman
    error bars clipped to [−1, 1]; points offset per method so equal values do not hide each other)."""
    x = np.asarray(result.n_tuples, dtype=float)
    shown = [m for m in methods if m in result.tables["methods"]]
    styles = method_styles(list(result.tables["methods"]))
    span = (x.max() - x.min()) if len(x) > 1 else 1.0
    lows, highs = [], []
    for k, m in enumerate(shown):
        mean, std = _row(result, m, metric, "mean"), _row(result, m, metric, "std")
        std = np.nan_to_num(std)
        lower, upper = (
            (np.minimum(std, mean + 1.0), np.minimum(std, 1.0 - mean)) if metric == "spearman" else (std, std)
        )
        lows.append(np.nanmin(mean - lower) if np.isfinite(mean).any() else np.nan)
        highs.append(np.nanmax(mean + upper) if np.isfinite(mean).any() else np.nan)
        dx = (k - (len(shown) - 1) / 2) * OFFSET_FRACTION * span
        yerr = np.vstack([np.maximum(lower, 0.0), np.maximum(upper, 0.0)])
        ax.errorbar(
            x + dx,
            mean,
            yerr=yerr,
            ls="--" if m == reference else "-",
            label=display_name(m) + (" (reference)" if m == reference else ""),
            capsize=2.5,
            ms=4.5,
            **{"lw": 1.2, **styles[m]},
        )
    ax.set_xticks(x)
    ax.set_xticklabels([f"{int(v):,}" for v in x], fontsize=8)
    ax.set_xlabel(r"$|\rho^\mu|$ (logged transitions)")
    ax.set_ylabel("RMSE (discounted return)" if metric == "rmse" else "Spearman rank correlation")
    if metric == "spearman":
        low = np.nanmin(lows) if lows and np.isfinite(lows).any() else -1.0
        ax.set_ylim(max(-1.05, low - 0.08), 1.05)
        ax.axhline(0.0, color="0.7", lw=0.6)
        ax.axhline(1.0, color="0.7", lw=0.6, ls=":")
    ax.grid(alpha=0.3)


def _log_axis(ax: Axes) -> None:
    ax.set_yscale("log", nonpositive="clip")
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def extra_methods(result: Any) -> list[str]:
    """Every estimator of the result beyond the paper's three, in the order of its tables."""
    return [m for m in result.tables["methods"] if m not in PAPER_METHODS]


def draw_benchmark(fig: Figure, result: Any) -> np.ndarray:
    """The 2 × 2 figure: row 1 the paper's estimators (DL-MDP, DEIS, PDWIS), row 2 every other estimator with DL-MDP
    as a dashed reference; legends outside the panels, right of each row; returns the axes."""
    axes = fig.subplots(2, 2)
    rows = ((list(PAPER_METHODS), None), (["dlmdp", *extra_methods(result)], "dlmdp"))
    for row, (methods, ref) in enumerate(rows):
        for col, metric in enumerate(("rmse", "spearman")):
            draw_panel(axes[row, col], result, metric, methods, ref)
        axes[row, 1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    axes[0, 0].set_title("the paper's estimators: RMSE", fontsize=9)
    axes[0, 1].set_title("the paper's estimators: rank correlation", fontsize=9)
    _log_axis(axes[1, 0])  # the unweighted IS estimators are 10-50x off
    axes[1, 0].set_title("other estimators (DL-MDP dashed): RMSE, log scale", fontsize=9)
    axes[1, 1].set_title("other estimators: rank correlation", fontsize=9)
    gt = result.ground_truth_summary["targets"]
    fig.suptitle(
        f"{control_problem(result.config.problem).title}: OPE of {len(result.truths)} targets "
        f"(true J: mean {gt['mean']:.2f}, range [{gt['min']:.2f}, {gt['max']:.2f}]), "
        f"mean ± std over {result.config.n_repetitions} repetitions",
        fontsize=9,
    )
    return axes


def ground_truth_markdown(result: Any) -> str:
    gts = result.ground_truth_summary
    return (
        f"Ground truth J(π), raw discounted returns (γ = 0.5), {result.config.n_gt_episodes} BGM episodes per "
        f"policy, T_gt = {gts['T_gt']} (tail bound {gts['tail_bound']:.1e}); std: {gts['std_convention']}."
    )


def ground_truth_frame(result: Any) -> pd.DataFrame:
    gts = result.ground_truth_summary
    rows = {
        "targets (this run)": gts["targets"],
        "targets (paper)": gts["paper"]["targets"],
        "behaviours (this run)": gts["behaviours"],
        "behaviours (paper)": gts["paper"]["behaviours"],
    }
    return pd.DataFrame(rows).T[["mean", "max", "min", "std"]].round(3)


def targets_frame(result: Any) -> pd.DataFrame:
    """Per target: role, ground truth and its standard error, the paper's estimators (repetition 1, largest data)."""
    return pd.DataFrame(
        {
            "role": result.target_roles,
            "J (ground truth)": result.truths,
            "stderr": result.truth_stderr,
            **{
                f"{display_name(m)} (rep 1, largest data)": result.estimates[m][0, -1]
                for m in PAPER_METHODS
                if m in result.estimates
            },
        },
        index=result.target_names,
    ).round(3)


def metric_frame(result: Any, metric: str) -> pd.DataFrame:
    """``metric`` per estimator and data size, "mean ± std" over repetitions."""
    out = {}
    for m, row in result.tables["methods"].items():
        out[display_name(m)] = [
            None if a is None else f"{a:.3f} ± {b:.3f}" for a, b in zip(row[metric]["mean"], row[metric]["std"])
        ]
    return pd.DataFrame(out, index=[f"|ρ^μ| = {n:,}" for n in result.n_tuples]).T


def reliability_markdown(result: Any) -> str:
    gts = result.ground_truth_summary
    rel = gts["ranking_reliability"]
    return (
        f"Targets span a wide range (std ≥ range / 3): **{'yes' if gts['wide_range'] else 'no'}** (std / range = "
        f"{_num(gts['targets']['std_over_range'])}; the paper's own values give 0.30 (pattern) and 0.32 "
        f"(frequency)). Ground-truth ranking: {rel['pairs_resolved_2se']:.0%} of the {rel['n_pairs']} target "
        f"pairs differ by > 2 paired standard errors, split-half Spearman {_num(rel['split_half_spearman'])}."
    )


def costs_frame(result: Any) -> pd.DataFrame:
    return pd.DataFrame(
        {k: v for k, v in result.costs.items() if k in ("training", "behaviour_data", "ground_truth")}
    ).T


def verdicts(sidecar: dict[str, Any]) -> list[Verdict]:
    """The paper's §5.1 claims (``paper_claims`` of the sidecar), per data size: ``holds`` at every size checked
    (or at ``need`` sizes, where the claim says so), ``partly`` at some, ``does not hold`` at none; sizes where a
    number is undefined are left out."""
    out = []
    for c in sidecar["paper_claims"]:
        rows = c["per_size"]
        compared = [k for k in rows[0] if k not in ("n_tuples", "holds")]  # [ours, other] in paper_claims' order
        ours, other = c.get("ours", compared[0]), c.get("other", compared[-1])
        stated = re.search(r"at >= (\d+) of \d+", c["claim"])  # claims stored before "need" was recorded
        need = c.get("need") or (int(stated.group(1)) if stated else None)
        decided = [r for r in rows if r["holds"] is not None]
        n_ok = sum(bool(r["holds"]) for r in decided)
        numbers = "; ".join(f"{r['n_tuples']:,}: {_num(r[ours])} vs {_num(r[other])}" for r in rows)
        if not decided:
            status = UNDETERMINED
        elif need:
            status = HOLDS if n_ok >= need else DOES_NOT_HOLD if n_ok == 0 else PARTLY
        else:
            status = from_count(n_ok, len(decided))
        versus = display_name(other) if other != "threshold" else "the threshold"
        out.append(
            Verdict(
                c["claim"].replace("PDWIS", display_name("pdwis")),
                f"{display_name(ours)} vs {versus} by |ρ^μ| — {numbers}",
                status,
                f"holds at {n_ok} of {len(decided)} sizes" + (f" ({need} needed)" if need else "")
                if decided
                else "a compared number is undefined at every size",
            )
        )
    return out


def closing_markdown(result: Any, profile: str) -> str:
    gts = result.ground_truth_summary
    gt, paper = gts["targets"], gts["paper"]["targets"]
    text = (
        f"**Closing note ({profile} profile, {result.config.problem} control).** Ground truth over the "
        f"{len(result.truths)} targets: mean {gt['mean']:.2f}, max {gt['max']:.2f}, min {gt['min']:.2f}, "
        f"std {gt['std']:.2f} (the paper: {paper['mean']:.2f}, {paper['max']:.2f}, {paper['min']:.2f}, "
        f"{paper['std']:.2f}); behaviours mean {gts['behaviours']['mean']:.2f}. Simulated brain-seconds: "
        f"behaviour data {result.costs['behaviour_data']['brain_seconds']:,.0f}, ground truth "
        f"{result.costs['ground_truth']['brain_seconds']:,.0f}."
    )
    if profile != "paper":
        text += (
            " *Smoke-profile numbers (synthetic stand-in simulator, tiny sizes) exercise the pipeline and say "
            "nothing about the claims.*"
        )
    return text


def _num(v: float | None) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.2f}"
