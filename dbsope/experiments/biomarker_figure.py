"""Figs. 5-6 (paper §2.1.2, §3): EI (Fig. 5) or GPi beta power (Fig. 6) over time under open-loop stimulation and the
RL controllers, their biomarker table, sidecar and verdict. Shared by ``fig05_error_index`` and ``fig06_beta_power``,
which differ only in the biomarker drawn.

Every run uses the same PD brains (``OpenLoopFigConfig.seed``) and starts with the same 2-s warm-up window without
DBS, so in the warm-up only the healthy and the PD-without-DBS curves are drawn (the stimulated runs would repeat the
PD curve there); each stimulated curve starts where its stimulation does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.axes import Axes

from dbsope.config import to_dict
from dbsope.envs.calibration import CalibrationConfig, load_or_calibrate
from dbsope.envs.open_loop import WindowSeries
from dbsope.envs.rewards import RewardConfig
from dbsope.experiments.controller_runs import RL_ROWS, controller_rows, rl_biomarker_table
from dbsope.experiments.open_loop_runs import (
    PLOTTED,
    RUNS,
    OpenLoopFigConfig,
    biomarker_table,
    format_table,
    open_loop_figure_runs,
    with_warmup_series,
)
from dbsope.verdicts import DOES_NOT_HOLD, HOLDS, Verdict, level_status

BIOMARKERS: dict[str, dict[str, str]] = {
    "ei": {
        "figure": "Fig. 5",
        "name": "EI",
        "ylabel": "EI e(t)",
        "bar": "ē",
        "row": "e_bar",
        "title": "Error index",
        "threshold": "xi_e",
        "threshold_label": "ξ_e (MDP threshold)",
    },
    "beta": {
        "figure": "Fig. 6",
        "name": "β",
        "ylabel": "β(t) (mV²)",
        "bar": "β̄",
        "row": "beta_bar",
        "title": "GPi beta power (13–35 Hz)",
        "threshold": "xi_beta_mv2",
        "threshold_label": "ξ_β (calibrated MDP threshold)",
    },
}
LABELS = {
    "healthy": "healthy",
    "pd": "PD, no DBS",
    "pd_45hz": "PD + 45 Hz",
    "pd_90hz": "PD + 90 Hz",
    "pd_130hz": "PD + 130 Hz",
    "pd_180hz": "PD + 180 Hz",
    **{f"rl_{p}": label for p, label in RL_ROWS},
}
COLORS = {
    "healthy": "C2",
    "pd": "C3",
    "pd_45hz": "C1",
    "pd_180hz": "C0",
    "pd_90hz": "C4",
    "pd_130hz": "C5",
    "rl_pattern": "C1",
    "rl_frequency": "C0",
}
TRAILING_S = 1.0
"""The biomarkers' trailing window: a stimulated run's std band starts once that window is wholly stimulated (before,
the runs of the same brains overlap the PD band and one another)."""
HEALTHY_SD = 2.0
"""A run is "at healthy levels" when its mean window value is at most healthy mean + 2 sd (over brain-windows)."""


@dataclass(frozen=True)
class BiomarkerRuns:
    """What Figs. 5-6 draw: the open-loop runs, the RL rows that are stored, the thresholds and the table."""

    cfg: OpenLoopFigConfig
    reward: RewardConfig
    thresholds: dict[str, Any]
    runs: dict[str, WindowSeries]
    rl: dict[str, tuple[WindowSeries, dict[str, Any]]]
    rl_missing: dict[str, str]
    table: dict[str, dict[str, Any]]
    """Biomarker table rows by run key (``RUNS`` keys, then ``rl_<problem>``)."""


def load_runs(cfg: OpenLoopFigConfig, profile: str, data_dir: str, rl_rows: bool = True) -> BiomarkerRuns:
    """The ξ_β calibration, the open-loop runs and (if ``rl_rows``) the RL rows, from ``data_dir`` or computed
    there (at smoke the RL controllers are trained tiny when missing). Everything is at ``cfg.precision``: the
    calibration, the runs and the controllers (those trained at that precision)."""
    calibration = load_or_calibrate(
        CalibrationConfig(
            window_ms=cfg.window_ms, state_period_ms=cfg.state_period_ms, impl=cfg.impl, precision=cfg.precision
        ),
        data_dir=data_dir,
    )
    reward = RewardConfig(xi_beta_mv2=calibration.xi_beta_mv2)
    thresholds = {
        "xi_e": reward.xi_e,
        "xi_beta_mv2": reward.xi_beta_mv2,
        "r_a": reward.r_a,
        "r_b": reward.r_b,
        "r_c": reward.r_c,
        "calibration": calibration.summary(),
    }
    runs = open_loop_figure_runs(cfg, data_dir=data_dir)
    table = dict(zip([key for key, _, _ in RUNS], biomarker_table([runs[key] for key, _, _ in RUNS], reward)))
    rl, rl_missing = (
        controller_rows(cfg, profile, data_dir=data_dir, train_if_missing=profile == "smoke") if rl_rows else ({}, {})
    )
    table.update(zip([f"rl_{p}" for p in rl], rl_biomarker_table(rl, reward)))
    return BiomarkerRuns(cfg, reward, thresholds, runs, rl, rl_missing, table)


def summary_markdown(data: BiomarkerRuns) -> str:
    """The thresholds, the biomarker table of every run and the RL rows left out, as Markdown."""
    cal = data.thresholds["calibration"]
    lines = [
        f"Thresholds: ξ_e = {data.reward.xi_e:g}; ξ_β = {data.reward.xi_beta_mv2:.2f} mV², calibrated as the "
        f"midpoint of healthy ({_get(cal, 'healthy_beta_bar_mean_mv2'):.2f}) and PD "
        f"({_get(cal, 'pd_beta_bar_mean_mv2'):.2f}) brains without DBS.",
        "",
        format_table(list(data.table.values())),
    ]
    lines += [f"\nRL {problem} controller left out: {why}" for problem, why in data.rl_missing.items()]
    if "rl_frequency" in data.table:
        lines.append(
            f"\nThe RL frequency controller adapts its rate to each brain's state: "
            f"{data.rl['frequency'][0].dbs_hz:.1f} Hz here is the mean over these {data.cfg.n_brains} PD "
            f"brains (seed {data.cfg.seed}) × {data.cfg.n_windows} windows; Fig. 7 shows one other brain for "
            "2 windows and the held-out evaluation (`fig07_learning_curves`) 10 other brains × 15 windows, "
            "so their mean rates differ."
        )
    return "\n".join(lines)


def draw(ax: Axes, data: BiomarkerRuns, which: str) -> tuple[np.ndarray, dict[str, dict[str, Any]]]:
    """The ``which`` ("ei" or "beta") panel: mean ± std over brains per run; returns (t_s, the curves drawn)."""
    spec = BIOMARKERS[which]
    window_s = data.cfg.window_ms / 1000.0
    drawn = [(key, data.runs[key], LABELS[key], "-", 0.2, {}) for key in PLOTTED]
    drawn += [
        (f"rl_{p}", series, f"{LABELS['rl_' + p]} ({series.dbs_hz:.1f} Hz mean)", "--", 0.12, info)
        for p, (series, info) in data.rl.items()
    ]
    curves: dict[str, dict[str, Any]] = {}
    t_s = np.zeros(0)
    for key, series, label, ls, alpha, info in drawn:
        t_s, e, b = with_warmup_series(series)
        y = e if which == "ei" else b
        mean, std = y.mean(axis=0), y.std(axis=0)
        curves[key] = {"label": label, "mean": mean, "std": std, "n_brains": int(y.shape[0]), **info}
        own = key in ("healthy", "pd")
        shown = np.ones_like(t_s, dtype=bool) if own else t_s >= window_s - 1e-9
        band = np.ones_like(t_s, dtype=bool) if own else t_s >= window_s + TRAILING_S - 1e-9
        ax.plot(t_s[shown], mean[shown], color=COLORS[key], lw=1.2, ls=ls, label=label, zorder=3 if own else 2)
        ax.fill_between(t_s[band], (mean - std)[band], (mean + std)[band], color=COLORS[key], alpha=alpha, lw=0)
    ax.axhline(data.thresholds[spec["threshold"]], color="0.3", ls=":", lw=1.0, label=spec["threshold_label"])
    ax.axvspan(0, window_s, color="0.93", lw=0, zorder=0)
    ax.text(
        0.02,
        0.98,
        "warm-up, no DBS\n(the same PD brains\nin every PD run)",
        transform=ax.transAxes,
        fontsize=7,
        va="top",
    )
    ax.set_xlabel("time (s); stimulation starts at the end of the 2-s warm-up")
    ax.set_ylabel(spec["ylabel"])
    ax.set_xlim(0, t_s[-1])
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=4, frameon=False)
    ax.set_title(
        f"{spec['title']}: mean ± std over {data.cfg.n_brains} brains, trailing 1 s, sampled every 100 ms", fontsize=9
    )
    return t_s, curves


def sidecar(
    data: BiomarkerRuns, which: str, profile: str, t_s: np.ndarray, curves: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """The figure's sidecar: config, thresholds, the curves drawn and the biomarker table by run key."""
    return {
        "citation": f"Gao et al., ICCPS 2022, {BIOMARKERS[which]['figure']}",
        "profile": profile,
        "precision": data.cfg.precision,
        "biomarker": which,
        "config": to_dict(data.cfg),
        "thresholds": data.thresholds,
        "units": {"t_s": "s", "ei": "errors per SMC pulse per TH cell", "beta": "mV^2 (13-35 Hz, per GPi cell, mean)"},
        "t_s": t_s,
        "curves": curves,
        "biomarker_table": data.table,
        "rl_rows_missing": data.rl_missing,
        "note": "DBS (where any) starts after the 2-s warm-up window; window statistics exclude the warm-up window; "
        "stimulated runs are drawn from the end of the warm-up (before it they are the PD run), their std bands from "
        "1 s later (when the trailing 1-s window is wholly stimulated)",
    }


def verdicts(sidecar: dict[str, Any], which: str) -> list[Verdict]:
    """Figs. 5-6 (paper captions): periodic 180 Hz, the RL pattern controller (45 Hz average) and the RL frequency
    controller all reduce the biomarker of PD brains to healthy levels; PD without DBS is far above healthy.
    Healthy level: at most healthy mean + ``HEALTHY_SD`` sd; partly: under the MDP threshold."""
    spec = BIOMARKERS[which]
    table, threshold = sidecar["biomarker_table"], sidecar["thresholds"][spec["threshold"]]
    unit_key = "_mv2" if which == "beta" else ""
    mean, sd = f"{spec['row']}_mean{unit_key}", f"{spec['row']}_std{unit_key}"
    healthy = table["healthy"]
    limit = healthy[mean] + HEALTHY_SD * healthy[sd]
    unit = " mV²" if which == "beta" else ""
    fmt = ".2f" if which == "beta" else ".3f"

    def numbers(key: str) -> str:
        return (
            f"{spec['bar']} {table[key][mean]:{fmt}}{unit} vs healthy {healthy[mean]:{fmt}} "
            f"(healthy level ≤ {limit:{fmt}}, threshold {threshold:{fmt}})"
        )

    out = [
        Verdict(
            f"PD without DBS: {spec['name']} far above healthy",
            numbers("pd"),
            HOLDS if table["pd"][mean] > threshold else DOES_NOT_HOLD,
            "holds above the MDP threshold",
        )
    ]
    for key, claim in (
        ("pd_180hz", "periodic 180 Hz"),
        ("rl_pattern", "the RL pattern controller (45 Hz average)"),
        ("rl_frequency", "the RL frequency controller"),
    ):
        if key in table:
            out.append(
                Verdict(
                    f"{claim} reduces {spec['name']} to healthy levels",
                    numbers(key),
                    level_status(table[key][mean], limit, threshold),
                    f"holds at ≤ healthy mean + {HEALTHY_SD:g} sd, partly under the threshold",
                )
            )
    return out


def _get(summary: Any, key: str) -> float:
    value = summary.get(key) if isinstance(summary, dict) else None
    return float("nan") if value is None else float(value)
