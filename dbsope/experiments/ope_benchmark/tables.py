"""Stage 5 of Experiment 5.1: the metric tables over the 20 targets (RMSE, MAE, Spearman ρ, regret@1; ope.md §6),
the paper's §5.1 claims checked on them, and the ground-truth summaries beside the paper's."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from dbsope.ope import metrics

METRIC_NAMES: tuple[str, ...] = ("rmse", "mae", "spearman", "regret_at_1")
BOOTSTRAPPED: tuple[str, ...] = ("rmse", "spearman")
"""The metrics of the figures, which get bootstrap CIs over targets."""

PAPER_GROUND_TRUTH: dict[str, dict[str, dict[str, float]]] = {
    "pattern": {
        "targets": {"mean": -0.51, "max": 1.56, "min": -1.59, "std": 0.93},
        "behaviours": {"mean": -0.91, "max": 0.83, "min": -1.52, "std": 1.0},
    },
    "frequency": {
        "targets": {"mean": 2.14, "max": 3.65, "min": -0.78, "std": 1.42},
        "behaviours": {"mean": -0.37, "max": 2.08, "min": -1.7, "std": 1.25},
    },
}
"""The paper's ground-truth summaries (§5.1.1-5.1.2, γ = 0.5)."""


def metric_tables(
    truths: np.ndarray,
    estimates: dict[str, np.ndarray],
    n_tuples: Sequence[int],
    n_bootstrap: int,
    rng: np.random.Generator,
) -> dict[str, Any]:
    """Per method and metric: per-repetition values (R, S), mean and std (ddof 1) over repetitions per data size,
    and, for ``BOOTSTRAPPED`` metrics, the 95 % bootstrap CI over targets of each repetition (ope.md §6)."""
    out: dict[str, Any] = {"n_tuples": list(n_tuples), "methods": {}}
    funcs = {
        "rmse": metrics.rmse,
        "mae": metrics.mae,
        "spearman": lambda e, t: metrics.spearman(e, t)[0],
        "regret_at_1": metrics.regret_at_1,
    }
    truths = np.asarray(truths)
    if truths.ndim != 1 or not np.issubdtype(truths.dtype, np.number) or not np.isfinite(truths).all():
        raise ValueError(f"truths must be a finite 1-D array (one true value per target), got shape {truths.shape}")
    for m, E in estimates.items():
        E = np.asarray(E)
        if E.ndim != 3 or E.shape[1:] != (len(n_tuples), len(truths)):
            raise ValueError(
                f"estimates[{m!r}] must have shape (repetitions, {len(n_tuples)} data sizes, "
                f"{len(truths)} targets), got {E.shape}"
            )
        R, S, _ = E.shape
        row: dict[str, Any] = {}
        for name, fn in funcs.items():
            per = np.full((R, S), np.nan)
            ci = np.full((R, S, 2), np.nan)
            for r in range(R):
                for s in range(S):
                    if not np.all(np.isfinite(E[r, s])):
                        continue
                    try:
                        per[r, s] = fn(E[r, s], truths)
                        if name in BOOTSTRAPPED:
                            ci[r, s] = metrics.bootstrap_ci(fn, E[r, s], truths, rng=rng, n_boot=n_bootstrap)
                    except (ValueError, TypeError, FloatingPointError) as e:
                        raise ValueError(
                            f"metric {name} of method {m!r}, repetition {r}, data size {n_tuples[s]} tuples: {e}"
                        ) from e
            ms = [_mean_std(per[:, s]) for s in range(S)]
            row[name] = {
                "mean": [a for a, _ in ms],
                "std": [b for _, b in ms],
                "per_repetition": finite_lists(per),
                "ci95_per_repetition": finite_lists(ci),
            }
        row["spearman_p"] = {
            "per_repetition": finite_lists(
                np.array([[metrics.spearman(E[r, s], truths)[1] for s in range(S)] for r in range(R)])
            )
        }
        out["methods"][m] = row
    return out


def _mean_std(v: np.ndarray) -> tuple[float | None, float | None]:
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return None, None
    return metrics.mean_std(v)


def paper_claims(tables: dict[str, Any], data_sizes: Sequence[int], n_tuples: Sequence[int]) -> list[dict[str, Any]]:
    """The paper's claims of §5.1 checked on the mean over repetitions: DL-MDP RMSE below PDWIS at every size and
    below DEIS at the two largest sizes; DL-MDP Spearman above both (at every size). The same four for DL-MDP+
    (``dlmdp_plus``) when it is in the tables, and issue 16's targets for it: RMSE ≤ FQE's at ≥ 4 of the sizes (all
    but one) and Spearman ≥ 0.9 at every size. ``holds`` is None (undetermined) where a compared number is
    undefined, e.g. Spearman ρ when every true value is equal."""
    meth = tables["methods"]
    out: list[dict[str, Any]] = []

    def check(
        claim: str, metric: str, ours_m: str, other: str | float, sizes: range, op: str, need: int | None = None
    ) -> None:
        if ours_m not in meth or (isinstance(other, str) and other not in meth):
            return
        ours = meth[ours_m][metric]["mean"]
        theirs = meth[other][metric]["mean"] if isinstance(other, str) else [other] * len(ours)
        name = other if isinstance(other, str) else "threshold"
        rows = []
        for s in sizes:
            a, b = ours[s], theirs[s]
            ok = None if a is None or b is None else bool({"<": a < b, ">": a > b, "<=": a <= b, ">=": a >= b}[op])
            rows.append({"n_tuples": n_tuples[s], ours_m: a, name: b, "holds": ok})
        verdicts = [r["holds"] for r in rows]
        holds = None if None in verdicts else (all(verdicts) if need is None else sum(verdicts) >= need)
        out.append({"claim": claim, "holds": holds, "per_size": rows, "ours": ours_m, "other": name, "need": need})

    S = len(data_sizes)
    for m, label in (("dlmdp", "DL-MDP"), ("dlmdp_plus", "DL-MDP+")):
        check(f"{label} RMSE < PDWIS RMSE at every data size", "rmse", m, "pdwis", range(S), "<")
        check(
            f"{label} RMSE < DEIS RMSE at the two largest data sizes", "rmse", m, "deis", range(max(0, S - 2), S), "<"
        )
        check(f"{label} Spearman > PDWIS Spearman at every data size", "spearman", m, "pdwis", range(S), ">")
        check(f"{label} Spearman > DEIS Spearman at every data size", "spearman", m, "deis", range(S), ">")
    check(
        f"DL-MDP+ RMSE <= FQE RMSE at >= {max(S - 1, 1)} of {S} data sizes (issue 16)",
        "rmse",
        "dlmdp_plus",
        "fqe",
        range(S),
        "<=",
        need=max(S - 1, 1),
    )
    check("DL-MDP+ Spearman >= 0.9 at every data size (issue 16)", "spearman", "dlmdp_plus", 0.9, range(S), ">=")
    return out


def verdict(holds: bool | None) -> str:
    return "undetermined" if holds is None else "holds" if holds else "does not hold"


def value_summary(values: np.ndarray) -> dict[str, float]:
    """Mean, max, min, std (sample, ddof 1) and range of a set of returns, and std / range."""
    v = np.asarray(values, dtype=np.float64)
    std = float(v.std(ddof=1)) if len(v) > 1 else 0.0
    span = float(v.max() - v.min())
    return {
        "mean": float(v.mean()),
        "max": float(v.max()),
        "min": float(v.min()),
        "std": std,
        "range": span,
        "std_over_range": std / span if span > 0 else float("nan"),
    }


def ground_truth_summary(problem: str, truths: np.ndarray, behaviour_truths: np.ndarray) -> dict[str, Any]:
    """The ground truth of the 20 targets and 4 behaviours beside the paper's, and the spread check of the task
    (std of the true values at least a third of their range, else the ranking test means little)."""
    t = value_summary(truths)
    return {
        "targets": t,
        "behaviours": value_summary(behaviour_truths),
        "paper": PAPER_GROUND_TRUTH[problem],
        "wide_range": bool(t["range"] > 0 and t["std"] >= t["range"] / 3.0),
        "std_convention": "sample std (ddof 1); the paper does not say which",
    }


def ranking_reliability(returns: np.ndarray) -> dict[str, Any]:
    """How well the ground truth itself ranks the targets, from their per-episode returns (K, n) on common brains:
    the share of target pairs whose paired mean difference exceeds 2 standard errors, and the Spearman ρ between
    the values of the first and the second half of the episodes (split-half: how far a perfect estimator's ρ
    against this ground truth is limited by its own noise)."""
    K, n = returns.shape
    resolved, pairs = 0, 0
    for i in range(K):
        for j in range(i + 1, K):
            d = returns[i] - returns[j]
            se = d.std(ddof=1) / math.sqrt(n)
            resolved += bool(abs(d.mean()) > 2.0 * se)
            pairs += 1
    half = n // 2
    rho = (
        metrics.spearman(returns[:, :half].mean(axis=1), returns[:, half : 2 * half].mean(axis=1))[0]
        if half >= 2
        else float("nan")
    )
    return {
        "pairs_resolved_2se": resolved / pairs if pairs else float("nan"),
        "n_pairs": pairs,
        "split_half_spearman": rho if math.isfinite(rho) else None,
        "n_episodes": n,
    }


def finite_lists(x: Any) -> Any:
    """An array as nested lists with NaN/inf as None (strict JSON)."""
    return _clean(np.asarray(x, dtype=np.float64).tolist())


def _clean(v: Any) -> Any:
    if isinstance(v, list):
        return [_clean(u) for u in v]
    return v if math.isfinite(v) else None
