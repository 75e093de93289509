"""The tables and summary of ``float32_estimators.py`` (its rows: one per problem × family × method × k)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

EXCHANGEABLE_FALSE_ALARM = 1.0 / 3.0
"""If the float32 data were a re-draw exchangeable with float64 repetitions 1 and 2, its distance to repetition 0
would be the largest of the three with probability 1/3: the rate at which "≤ the larger rep-to-rep spread" (each of
its mean and max parts, and each metric's rule) fails for a data set no more different than another repetition."""
BETTER = {"rmse": -1.0, "spearman": 1.0, "regret_at_1": -1.0}
"""The direction in which each metric improves."""


def line(rows: Sequence[dict[str, Any]]) -> str:
    """One progress line of a cell: per method, mean |Δ| float32 against the larger rep-to-rep mean, and the verdict."""
    parts = []
    for r in rows:
        e = r["estimates"]
        spread = max(s["mean"] for s in e["rep_spread"])
        parts.append(f"{r['method']} {e['d32']['mean']:.3g} vs {spread:.3g} {'ok' if e['pass'] else 'FAIL'}")
    return "; ".join(parts) + f"; float32 producer {rows[0]['float32_producer']}"


def _f(x: float, digits: int = 2) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.{digits}f}"


def _ratio(r: dict[str, Any]) -> float:
    e = r["estimates"]
    spread = max(s["mean"] for s in e["rep_spread"])
    return e["d32"]["mean"] / spread if spread > 0 else (0.0 if e["d32"]["mean"] == 0 else math.inf)


def flagged_metrics(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every metric outside the rep-to-rep spread, with whether float32 is better than float64 rep 0 there."""
    out = []
    for r in rows:
        for name, m in r["metrics"].items():
            if not m["pass"]:
                better = BETTER[name] * (m["float32"] - m["float64"][0]) > 0
                out.append(
                    {
                        "problem": r["problem"],
                        "method": r["method"],
                        "k": r["k"],
                        "metric": name,
                        **m,
                        "float32_better": bool(better),
                    }
                )
    return out


def seed_ratios(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per problem/method with a nonzero seed refit on every k: median and max over k of mean |Δ32| / mean |Δ seed|."""
    by: dict[str, list[float]] = {}
    for r in rows:
        noise = r.get("seed_noise")
        if noise is not None:
            by.setdefault(f"{r['problem']}/{r['method']}", []).append(
                r["estimates"]["d32"]["mean"] / noise["mean"] if noise["mean"] > 0 else math.nan
            )
    return {
        m: {"median": float(np.median(v)), "max": float(np.max(v)), "cells": len(v)}
        for m, v in by.items()
        if v and all(math.isfinite(x) for x in v)
    }


def summary(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pass counts, the ratio mean |Δ32| / larger rep-to-rep mean |Δ| per problem (median, max), the failures."""
    ratios: dict[str, list[float]] = {}
    for r in rows:
        ratios.setdefault(r["problem"], []).append(_ratio(r))
    flagged = flagged_metrics(rows)
    names = list(rows[0]["metrics"]) if rows else []
    return {
        "rows": len(rows),
        "estimates_pass": sum(r["estimates"]["pass"] for r in rows),
        "estimates_mean_ok": sum(r["estimates"]["mean_ok"] for r in rows),
        "estimates_max_ok": sum(r["estimates"]["max_ok"] for r in rows),
        "exchangeable_false_alarm_rate": EXCHANGEABLE_FALSE_ALARM,
        "ratio_mean_d32_to_rep_spread": {
            p: {"median": float(np.median(v)), "max": float(np.max(v))} for p, v in ratios.items()
        },
        "metrics_pass": {n: sum(r["metrics"][n]["pass"] for r in rows) for n in names},
        "metrics_flagged_float32_better": {
            n: sum(f["float32_better"] for f in flagged if f["metric"] == n) for n in names
        },
        "ratio_mean_d32_to_seed_noise": seed_ratios(rows),
        "estimate_failures": [
            {k: r[k] for k in ("problem", "family", "method", "k", "n_tuples", "estimates")}
            | ({"seed_noise": r["seed_noise"]} if "seed_noise" in r else {})
            for r in rows
            if not r["estimates"]["pass"]
        ],
    }


def truth_section(
    rows: Sequence[dict[str, Any]], truths: Mapping[str, tuple[Sequence[float], Sequence[float]]]
) -> list[str]:
    """The float32 − float64 ground-truth shift per problem, and per method the metrics averaged over k: float32
    estimates against the float32 truth (a float32 replicate's numbers) and the float64 truth, float64 reps 0-2."""
    lines = ["", "Ground truth J(π) of the 20 targets, float32 − float64 (same brains): "]
    for p, (t64, t32) in truths.items():
        d = np.asarray(t32) - np.asarray(t64)
        lines[-1] += f"{p} mean {d.mean():+.3f}, min {d.min():+.3f}, max {d.max():+.3f}; "
    lines += [
        "",
        "Means over k: float32 estimates vs float32 truth ; vs float64 truth ; float64 reps 0 / 1 / 2 vs "
        "float64 truth; rules passed against the float32 truth (of k cells)",
        "",
        "| problem | method | RMSE | Spearman ρ | regret@1 | within spread (RMSE, ρ, regret) |",
        "|---|---|---|---|---|---|",
    ]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        if "metrics_float32_truth" in r:
            groups.setdefault((r["problem"], r["method"]), []).append(r)
    for (p, m), rs in sorted(groups.items()):
        cells, passes = [], []
        for name in BETTER:
            own = np.mean([r["metrics_float32_truth"][name]["float32"] for r in rs])
            f64t = np.mean([r["metrics"][name]["float32"] for r in rs])
            reps = np.mean([r["metrics"][name]["float64"] for r in rs], axis=0)
            cells.append(f"{_f(own)} ; {_f(f64t)} ; {' / '.join(_f(v) for v in reps)}")
            passes.append(str(sum(r["metrics_float32_truth"][name]["pass"] for r in rs)))
        lines.append(f"| {p} | {m} | {' | '.join(cells)} | {', '.join(passes)} of {len(rs)} |")
    n = sum(len(rs) for rs in groups.values())
    counts = ", ".join(
        f"{name} {sum(r['metrics_float32_truth'][name]['pass'] for rs in groups.values() for r in rs)}"
        for name in BETTER
    )
    lines += ["", f"Against the float32 truth, within the float64 rep-to-rep spread, of {n}: {counts}."]
    return lines


def report(
    rows: Sequence[dict[str, Any]],
    overlap: Mapping[str, Mapping[str, float]],
    truths: Mapping[str, tuple[Sequence[float], Sequence[float]]] | None = None,
) -> str:
    """The markdown tables: data overlap, estimates, failures, metrics, (float32 truth), cost; ``truths[p]``:
    (float64, float32) ground truth of the targets."""
    s = summary(rows)
    order = sorted(rows, key=lambda r: (r["problem"], r["family"], r["method"], r["k"]))
    lines = [
        "| behaviour data, rep 0 | same action: float32 (float64 rep 1) vs rep 0 | mean abs Δ reward per window |",
        "|---|---|---|",
    ]
    for p, o in overlap.items():
        lines.append(
            f"| {p} | {o['float32_same_action']:.3f} ({o['rep1_same_action']:.3f}) | "
            f"{o['float32_abs_reward_diff']:.3f} ({o['rep1_abs_reward_diff']:.3f}) |"
        )
    lines += [
        "",
        "Estimates: mean / max over the 20 targets of |V̂_32(rep 0) − V̂_64(rep 0)| against |V̂_64(rep r) − "
        "V̂_64(rep 0)|, r = 1, 2 (pass: both mean and max within the larger rep-to-rep spread)",
        "",
        "| problem | family | method | k | tuples | float32 vs rep 0 | rep 1 vs rep 0 | rep 2 vs rep 0 | pass |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in order:
        e = r["estimates"]
        cols = [f"{d['mean']:.3g} / {d['max']:.3g}" for d in (e["d32"], *e["rep_spread"])]
        why = " ".join(w for w, ok in (("mean", e["mean_ok"]), ("max", e["max_ok"])) if not ok)
        lines.append(
            f"| {r['problem']} | {r['family']} | {r['method']} | {r['k']} | {r['n_tuples']:,} | {' | '.join(cols)} "
            f"| {'yes' if e['pass'] else f'**no** ({why})'} |"
        )
    ratio = "; ".join(
        f"{p} median {v['median']:.2f}, max {v['max']:.2f}" for p, v in s["ratio_mean_d32_to_rep_spread"].items()
    )
    lines += [
        "",
        f"{s['estimates_pass']} of {s['rows']} (problem, method, k) estimate sets pass (mean within: "
        f"{s['estimates_mean_ok']}, max within: {s['estimates_max_ok']}); a data set exchangeable with another "
        f"repetition would fail each part with probability {EXCHANGEABLE_FALSE_ALARM:.2f}. Mean |Δ32| / the larger "
        f"rep-to-rep mean |Δ|: {ratio}.",
    ]
    for f in s["estimate_failures"]:
        e, noise = f["estimates"], f.get("seed_noise")
        seed = f"; float64 rep 0 refitted with another seed: {noise['mean']:.3g} / {noise['max']:.3g}" if noise else ""
        spreads = ", ".join(f"{d['mean']:.3g} / {d['max']:.3g}" for d in e["rep_spread"])
        lines.append(
            f"- failure: {f['problem']} {f['method']} k = {f['k']} ({f['n_tuples']:,} tuples): float32 "
            f"{e['d32']['mean']:.3g} / {e['d32']['max']:.3g} (mean / max) against reps 1, 2: {spreads}{seed}"
        )
    if s["ratio_mean_d32_to_seed_noise"]:
        lines += [
            "",
            "Learned estimators: mean |Δ32| / mean |Δ| of a float64 rep-0 refit with seed + offset (the "
            "estimator's own seed noise on the same data), over k",
            "",
            "| problem/method | k cells | median | max |",
            "|---|---|---|---|",
        ]
        for m, v in sorted(s["ratio_mean_d32_to_seed_noise"].items()):
            lines.append(f"| {m} | {v['cells']} | {v['median']:.2f} | {v['max']:.2f} |")
    lines += [
        "",
        "Metrics against the stored float64 ground truth: float32 rep 0 (float64 reps 0 / 1 / 2); a value marked * is "
        "further from float64 rep 0 than both float64 reps 1 and 2",
        "",
        "| problem | method | k | RMSE | Spearman ρ | regret@1 |",
        "|---|---|---|---|---|---|",
    ]
    for r in order:
        cells = []
        for m in r["metrics"].values():
            cells.append(f"{_f(m['float32'])}{'' if m['pass'] else '*'} ({' / '.join(_f(v) for v in m['float64'])})")
        lines.append(f"| {r['problem']} | {r['method']} | {r['k']} | {' | '.join(cells)} |")
    counts = ", ".join(
        f"{n} {ok} ({s['rows'] - ok} outside, of them float32 better than rep 0: "
        f"{s['metrics_flagged_float32_better'][n]})"
        for n, ok in s["metrics_pass"].items()
    )
    lines += ["", f"Metrics within the float64 rep-to-rep spread, of {s['rows']}: {counts}."]
    if truths:
        lines += truth_section(rows, truths)
    lines += [
        "",
        "| problem | family | cells | float32 CPU-s (sum) | float64 wall s of the stored rep-0 producers (sum) |",
    ]
    lines.append("|---|---|---|---|---|")
    seen: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        cell = seen.setdefault((r["problem"], r["family"]), [])
        if all(c["k"] != r["k"] for c in cell):
            cell.append(r)
    for (p, f), cell in sorted(seen.items()):
        c32 = sum(c["float32_producer"].get("cpu_s", math.nan) for c in cell)
        w64 = sum(c["float64_producer"].get("wall_s", math.nan) for c in cell)
        lines.append(f"| {p} | {f} | {len(cell)} | {c32:.1f} | {w64:.1f} |")
    return "\n".join(lines)
