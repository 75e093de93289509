"""Metrics over the K target policies (ope.md §6; paper §5.1): RMSE, MAE, Spearman ρ, regret@1, bootstrap CIs.

All take ``estimates`` V̂_k and ``truths`` V_k as 1-D arrays of equal length K (raw discounted returns).

- ``rmse`` = sqrt(mean_k (V̂_k − V_k)²), ``mae`` = mean_k |V̂_k − V_k|.
- ``spearman`` = Pearson correlation of the ranks, ties given their average rank (scipy), with its two-sided
  p-value; nan when either side is constant.
- ``regret_at_1`` = (V_max − V_{argmax V̂}) / (V_max − V_min); ties in V̂'s maximum are averaged (the expected
  regret of picking uniformly among them); 0 when every V_k is equal.
- ``bootstrap_ci`` — percentile interval of a metric over targets resampled with replacement;
  ``bootstrap_ci_episodes`` — percentile interval of an estimator over episodes resampled with replacement
  (within each behaviour policy, keeping the data design).
- ``mean_std`` across repetitions (sample std, ddof = 1).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import stats

from dbsope.data import Trajectories

__all__ = [
    "rmse",
    "mae",
    "spearman",
    "regret_at_1",
    "metric_table",
    "bootstrap_ci",
    "bootstrap_ci_episodes",
    "mean_std",
]


def _pair(estimates: np.ndarray, truths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e, t = np.asarray(estimates, dtype=np.float64), np.asarray(truths, dtype=np.float64)
    if e.ndim != 1 or e.shape != t.shape or len(e) == 0:
        raise ValueError(f"estimates and truths must be 1-D of equal, non-zero length, got {e.shape} and {t.shape}")
    if not (np.isfinite(e).all() and np.isfinite(t).all()):
        raise ValueError("estimates and truths must be finite")
    return e, t


def rmse(estimates: np.ndarray, truths: np.ndarray) -> float:
    e, t = _pair(estimates, truths)
    return float(np.sqrt(np.mean((e - t) ** 2)))


def mae(estimates: np.ndarray, truths: np.ndarray) -> float:
    e, t = _pair(estimates, truths)
    return float(np.mean(np.abs(e - t)))


def spearman(estimates: np.ndarray, truths: np.ndarray) -> tuple[float, float]:
    """(ρ, two-sided p-value); ties get average ranks; (nan, nan) if either side is constant or K < 2."""
    e, t = _pair(estimates, truths)
    if len(e) < 2 or np.ptp(e) == 0 or np.ptp(t) == 0:
        return float("nan"), float("nan")
    res = stats.spearmanr(e, t)
    return float(res.statistic), float(res.pvalue)


def regret_at_1(estimates: np.ndarray, truths: np.ndarray) -> float:
    e, t = _pair(estimates, truths)
    span = t.max() - t.min()
    if span == 0:
        return 0.0
    picked = np.flatnonzero(e == e.max())
    return float(np.mean(t.max() - t[picked]) / span)


def metric_table(estimates: np.ndarray, truths: np.ndarray) -> dict[str, float]:
    """Every metric of this module in one dict (keys rmse, mae, spearman, spearman_p, regret_at_1)."""
    rho, p = spearman(estimates, truths)
    return {
        "rmse": rmse(estimates, truths),
        "mae": mae(estimates, truths),
        "spearman": rho,
        "spearman_p": p,
        "regret_at_1": regret_at_1(estimates, truths),
    }


def _check_ci(n_boot: int, level: float) -> None:
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")


def bootstrap_ci(
    metric: Callable[[np.ndarray, np.ndarray], float],
    estimates: np.ndarray,
    truths: np.ndarray,
    *,
    rng: np.random.Generator,
    n_boot: int = 2000,
    level: float = 0.95,
) -> tuple[float, float]:
    """Percentile CI of ``metric(estimates, truths)`` with the K targets resampled jointly, with replacement.
    Resamples where the metric is nan (e.g. Spearman on a constant resample) are dropped."""
    _check_ci(n_boot, level)
    e, t = _pair(estimates, truths)
    idx = rng.integers(0, len(e), size=(n_boot, len(e)))
    vals = np.array([metric(e[i], t[i]) for i in idx])
    vals = vals[np.isfinite(vals)]
    if len(vals) == 0:
        return float("nan"), float("nan")
    a = (1 - level) / 2
    return float(np.quantile(vals, a)), float(np.quantile(vals, 1 - a))


def bootstrap_ci_episodes(
    estimator: Callable[[Trajectories], float],
    traj: Trajectories,
    *,
    rng: np.random.Generator,
    n_boot: int = 200,
    level: float = 0.95,
) -> tuple[float, float]:
    """Percentile CI of ``estimator(traj)`` over episodes resampled with replacement within each behaviour policy."""
    _check_ci(n_boot, level)
    groups = [np.flatnonzero(traj.policy_ids == pid) for pid in np.unique(traj.policy_ids)]
    vals = np.empty(n_boot)
    for b in range(n_boot):
        idx = np.concatenate([g[rng.integers(0, len(g), size=len(g))] for g in groups])
        vals[b] = estimator(traj.select(idx))
    a = (1 - level) / 2
    return float(np.quantile(vals, a)), float(np.quantile(vals, 1 - a))


def mean_std(values: np.ndarray) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1; 0 for a single value) across repetitions."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if len(v) == 0:
        raise ValueError("values must be non-empty")
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0
