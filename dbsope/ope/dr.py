"""Doubly robust and weighted doubly robust estimators (ope.md §5; Jiang & Li 2016, Thomas & Brunskill 2016).

    DR:  V̂ = (1/n) Σ_i Σ_t γ^t [ ρ_{0:t}^{(i)} (r_t − Q̂(s_t, u_t)) + ρ_{0:t−1}^{(i)} V̂(s_t) ],   ρ_{0:−1} = 1
    WDR: the same with ρ_{0:t}/n replaced by the PDWIS weights ρ_{0:t}^{(i)} / Σ_j ρ_{0:t}^{(j)}

with V̂(s) = Σ_u π(u|s) Q̂(s, u). Q̂ comes from :func:`dbsope.ope.fqe.fqe` (fitted here, or passed in as
``fqe_result`` so DR and WDR share one fit). :func:`doubly_robust` is the array form.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dbsope.data import Trajectories
from dbsope.ope.fqe import FQEConfig, FQEResult, fqe
from dbsope.ope.importance import log_cumulative_ratios, step_means, target_logp, validate_is_inputs
from dbsope.policy import Policy

__all__ = ["DRConfig", "DRResult", "doubly_robust", "dr", "wdr"]


@dataclass(frozen=True)
class DRConfig:
    """The FQE model's configuration and the optional per-step log-ratio cap (off by default)."""

    fqe: FQEConfig = field(default_factory=FQEConfig)
    log_ratio_clip: float | None = None


@dataclass(frozen=True)
class DRResult:
    """The DR / WDR estimate, the FQE estimate of the same fit, and the fit itself."""

    value: float
    weighted: bool
    fqe_value: float
    fqe_result: FQEResult


def doubly_robust(
    rewards: np.ndarray,
    behavior_logp: np.ndarray,
    target_logp: np.ndarray,
    q_taken: np.ndarray,
    v_state: np.ndarray,
    gamma: float,
    *,
    weighted: bool = False,
    log_ratio_clip: float | None = None,
    log_density: bool = False,
) -> float:
    """DR (or WDR with ``weighted``) from arrays of shape (n, T): Q̂(s_t, u_t) in ``q_taken``, V̂(s_t) in ``v_state``."""
    r, b, p = validate_is_inputs(rewards, behavior_logp, target_logp, gamma, log_density=log_density)
    q, v = np.asarray(q_taken, dtype=np.float64), np.asarray(v_state, dtype=np.float64)
    for name, a in (("q_taken", q), ("v_state", v)):
        if a.shape != r.shape or not np.isfinite(a).all():
            raise ValueError(f"{name} must be finite with the shape of rewards {r.shape}, got {a.shape}")
    n, T = r.shape
    log_w = log_cumulative_ratios(b, p, log_ratio_clip)
    log_w_prev = np.concatenate([np.zeros((n, 1)), log_w[:, :-1]], axis=1)
    disc = float(gamma) ** np.arange(T)
    per_step = step_means(log_w, r - q, weighted) + step_means(log_w_prev, v, weighted)
    return float(disc @ per_step)


def _estimate(
    traj: Trajectories,
    target: Policy,
    cfg: DRConfig,
    seed: int,
    fqe_result: FQEResult | None,
    log_pi: np.ndarray | None,
    weighted: bool,
) -> DRResult:
    fit = fqe(traj, target, cfg.fqe, seed=seed) if fqe_result is None else fqe_result
    if fit.q_logged.shape != traj.rewards.shape:
        raise ValueError(f"fqe_result was fitted on data of shape {fit.q_logged.shape}, not {traj.rewards.shape}")
    value = doubly_robust(
        traj.rewards,
        traj.behavior_logp,
        target_logp(traj, target) if log_pi is None else log_pi,
        fit.q_logged,
        fit.v_logged,
        traj.gamma,
        weighted=weighted,
        log_ratio_clip=cfg.log_ratio_clip,
        log_density=traj.kind == "scores",
    )
    return DRResult(value=value, weighted=weighted, fqe_value=fit.value, fqe_result=fit)


def dr(
    traj: Trajectories,
    target: Policy,
    cfg: DRConfig = DRConfig(),
    *,
    seed: int = 0,
    fqe_result: FQEResult | None = None,
    log_pi: np.ndarray | None = None,
) -> DRResult:
    """Doubly robust estimate of V_π with an FQE model (fitted with ``seed`` unless ``fqe_result`` is given);
    ``log_pi``: ``target_logp(traj, target)``, reused if given."""
    return _estimate(traj, target, cfg, seed, fqe_result, log_pi, weighted=False)


def wdr(
    traj: Trajectories,
    target: Policy,
    cfg: DRConfig = DRConfig(),
    *,
    seed: int = 0,
    fqe_result: FQEResult | None = None,
    log_pi: np.ndarray | None = None,
) -> DRResult:
    """Weighted doubly robust estimate (PDWIS weights) with an FQE model (``log_pi`` as for :func:`dr`)."""
    return _estimate(traj, target, cfg, seed, fqe_result, log_pi, weighted=True)
