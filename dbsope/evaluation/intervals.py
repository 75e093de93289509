"""Bootstrap confidence intervals over logged episodes, and the weight diagnostics of importance sampling.

Two kinds of interval (percentile bootstrap, Efron & Tibshirani 1993, ch. 13; the resampling unit is the episode,
ope.md §6):

- ``weight_bootstrap``: for the families whose estimate is a function of the rewards and the two log-propensities
  only (``WEIGHT_FAMILIES``: PDIS, PDWIS, TIS, WIS, TPDIS). The target is evaluated on the logged actions once;
  each resample runs the family's own estimator on the resampled episodes' rewards, log μ and log π. Cheap.
- ``refit_bootstrap``: any other family (FQE, DEIS, the learned models, a newly registered one): each resample fits
  the estimator again on the resampled episodes (seed ``seed + 1 + b``), so B resamples cost B fits.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from dbsope.data import Trajectories
from dbsope.policy import ActionKind

WEIGHT_FAMILIES: tuple[str, ...] = ("is", "tpdis")
"""Registry families whose estimates depend on (rewards, log μ, log π) only; every other family refits."""


class LoggedLogProb:
    """A stand-in target that returns precomputed log π(u_t|s_t) of the logged actions, row-major over (n, T):
    lets a weight family's estimator run on resampled episodes without calling the real policy again."""

    def __init__(self, kind: ActionKind, logp: np.ndarray) -> None:
        self.kind = kind
        self.logp = np.asarray(logp, dtype=np.float64).ravel()

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        raise RuntimeError("LoggedLogProb only answers log_prob on the logged actions")

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        if len(states) != self.logp.size:
            raise ValueError(f"LoggedLogProb holds {self.logp.size} log-probabilities, asked for {len(states)}")
        return self.logp


def weights_only(traj: Trajectories, episodes: np.ndarray) -> Trajectories:
    """The resampled episodes' rewards, actions and log μ, with zero-size-cost placeholder states (a weight
    family never reads states)."""
    n, T = len(episodes), traj.horizon
    blank = np.broadcast_to(np.zeros((1, 1, 1), dtype=np.float32), (n, T, 1))
    actions = (
        np.broadcast_to(np.zeros((1, 1), dtype=np.int64), (n, T))
        if traj.kind == "discrete"
        else np.broadcast_to(np.zeros((1, 1, 1), dtype=np.float32), (n, T, 1))
    )
    return Trajectories(
        states=blank,
        actions=actions,
        rewards=traj.rewards[episodes],
        next_states=blank,
        behavior_logp=traj.behavior_logp[episodes],
        policy_ids=traj.policy_ids[episodes],
        seeds=traj.seeds[episodes],
        gamma=traj.gamma,
        kind=traj.kind,
    )


def resample_indices(n_episodes: int, n_bootstrap: int, rng: np.random.Generator) -> np.ndarray:
    """(B, n) episode indices drawn with replacement."""
    return rng.integers(0, n_episodes, size=(n_bootstrap, n_episodes))


def weight_bootstrap(
    run: Callable[[Trajectories, Any], dict[str, float]],
    traj: Trajectories,
    target_logp: np.ndarray,
    indices: np.ndarray,
) -> dict[str, np.ndarray]:
    """method → (B,) estimates: ``run(data, target)`` (fit + estimate of one family) on every resample."""
    out: dict[str, list[float]] = {}
    for idx in indices:
        vals = run(weights_only(traj, idx), LoggedLogProb(traj.kind, target_logp[idx]))
        for m, v in vals.items():
            out.setdefault(m, []).append(v)
    return {m: np.asarray(v) for m, v in out.items()}


def refit_bootstrap(
    run: Callable[[Trajectories, int], dict[str, float]], traj: Trajectories, seed: int, indices: np.ndarray
) -> dict[str, np.ndarray]:
    """method → (B,) estimates: ``run(data, seed)`` refits the family on resample b with seed ``seed + 1 + b``."""
    out: dict[str, list[float]] = {}
    for b, idx in enumerate(indices):
        for m, v in run(traj.select(idx), seed + 1 + b).items():
            out.setdefault(m, []).append(v)
    return {m: np.asarray(v) for m, v in out.items()}


def percentile_interval(values: np.ndarray, level: float) -> tuple[float, float]:
    """The (1 − level)/2 and (1 + level)/2 quantiles of the bootstrap estimates (nan if any is non-finite)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0 or not np.all(np.isfinite(v)):
        return math.nan, math.nan
    lo, hi = np.quantile(v, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(lo), float(hi)


def weight_diagnostics(behavior_logp: np.ndarray, target_logp: np.ndarray) -> dict[str, float]:
    """Of the trajectory weights ρ_{0:T−1}^{(i)} = ∏_t π/μ (paper eq. 43): the effective sample size
    (Σρ)²/Σρ² (Kong 1992), the share of the total weight on the top 1 % of episodes (at least one), and the
    smallest per-step ESS over t (the per-decision estimators' weakest step)."""
    from dbsope.ope.importance import effective_sample_size, log_cumulative_ratios

    log_w = log_cumulative_ratios(behavior_logp, target_logp)
    ess = effective_sample_size(log_w)
    last = log_w[:, -1]
    n = len(last)
    top = max(1, math.ceil(0.01 * n))
    if np.isneginf(last).all():
        share = math.nan
    else:
        w = np.exp(last - last.max())
        share = float(np.sort(w)[::-1][:top].sum() / w.sum())
    return {"ess": float(ess[-1]), "ess_min_step": float(ess.min()), "top1pct_weight_share": share, "n_top1pct": top}
