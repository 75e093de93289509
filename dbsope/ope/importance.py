"""The importance-sampling family (ope.md §3; paper Appendix D, eqs. 43–45): PDIS, PDWIS, trajectory IS and WIS.

All four take arrays of shape (n_episodes, T) — rewards r_t, behaviour log μ(u_t|s_t), target log π(u_t|s_t) —
and the discount γ, and return the estimate of V_π = E_π[Σ_t γ^t r_t] as a float. With ρ_{0:t} = ∏_{k≤t} π/μ:

- ``pdis``:  (1/n) Σ_i Σ_t γ^t ρ_{0:t}^{(i)} r_t^{(i)}                      (per-decision IS, unbiased)
- ``pdwis``: Σ_t γ^t Σ_i ρ_{0:t}^{(i)} r_t^{(i)} / Σ_i ρ_{0:t}^{(i)}        (step-wise weighted IS, the paper's
  baseline [40]; a step whose weights are all zero contributes 0)
- ``tis``:   (1/n) Σ_i ρ_{0:T−1}^{(i)} G^{(i)}                              (trajectory IS, eq. 43)
- ``wis``:   Σ_i ρ_{0:T−1}^{(i)} G^{(i)} / Σ_i ρ_{0:T−1}^{(i)}              (weighted IS, eq. 44)

Weights are formed in log space: log ρ_{0:t} is a cumulative sum, the per-step maximum over episodes is subtracted
before ``exp`` and added back in the exponent only where the absolute scale matters (PDIS, TIS). π(u|s) = 0 is
allowed (log = −inf ⇒ weight 0); behaviour log-probabilities must be finite, and both at most 0 unless
``log_density`` (continuous score actions, eq. 2, have log-densities). ``log_ratio_clip`` (off by default)
caps every per-step log ratio log π − log μ from above, i.e. ρ_t ≤ exp(clip).

:func:`importance_sampling` returns an :class:`ISResult` with the effective sample size
ESS_t = (Σ_i ρ_{0:t})² / Σ_i ρ_{0:t}² of every step as diagnostics. :func:`target_logp` evaluates a policy on
logged data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from dbsope.data import Trajectories
from dbsope.policy import Policy

__all__ = [
    "ISMethod",
    "ISResult",
    "IS_METHODS",
    "pdis",
    "pdwis",
    "tis",
    "wis",
    "importance_sampling",
    "log_cumulative_ratios",
    "normalized_step_weights",
    "step_means",
    "effective_sample_size",
    "validate_is_inputs",
    "target_logp",
    "flat_states",
]

ISMethod = Literal["pdis", "pdwis", "tis", "wis"]
IS_METHODS: tuple[ISMethod, ...] = ("pdis", "pdwis", "tis", "wis")


@dataclass(frozen=True)
class ISResult:
    """An IS estimate with diagnostics: ``ess_per_step[t]`` is the ESS of the weights ρ_{0:t} (shape (T,));
    ``ess`` is the ESS of the weights the method actually uses at the end (ρ_{0:T−1})."""

    value: float
    method: ISMethod
    ess_per_step: np.ndarray
    ess: float
    n_episodes: int


LOGP_TOLERANCE = 1e-6
"""How far above 0 a log-probability may lie (floating-point rounding of probabilities 1) before it is rejected."""


def validate_is_inputs(
    rewards: np.ndarray,
    behavior_logp: np.ndarray,
    target_logp: np.ndarray,
    gamma: float,
    *,
    log_density: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """float64 copies of the three (n, T) arrays after checking shapes, finiteness and γ ∈ [0, 1].

    Log-probabilities of discrete actions must be <= 0 (up to ``LOGP_TOLERANCE``); with ``log_density`` they are
    log-densities of continuous actions (score vectors, eq. 2), which may be positive."""
    r = np.asarray(rewards, dtype=np.float64)
    b = np.asarray(behavior_logp, dtype=np.float64)
    p = np.asarray(target_logp, dtype=np.float64)
    if r.ndim != 2 or r.shape[0] < 1 or r.shape[1] < 1:
        raise ValueError(f"rewards must have shape (n_episodes, T) with n, T >= 1, got {r.shape}")
    for name, a in (("behavior_logp", b), ("target_logp", p)):
        if a.shape != r.shape:
            raise ValueError(f"{name} must have the shape of rewards {r.shape}, got {a.shape}")
    if not np.isfinite(r).all():
        raise ValueError("rewards must be finite")
    if not np.isfinite(b).all():
        raise ValueError("behavior_logp must be finite (μ(u|s) > 0 for every logged action)")
    if np.isnan(p).any() or (p == np.inf).any():
        raise ValueError("target_logp must be a log-probability: finite or -inf, never nan or +inf")
    if not log_density:
        for name, a in (("behavior_logp", b), ("target_logp", p)):
            if (a > LOGP_TOLERANCE).any():
                raise ValueError(
                    f"{name} must be log-probabilities <= 0 (probabilities <= 1), got a maximum of "
                    f"{float(a.max()):.6g}; pass log_density=True for log-densities of continuous "
                    "actions"
                )
    try:
        ok = not isinstance(gamma, bool) and 0.0 <= float(gamma) <= 1.0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"gamma must be a number in [0, 1], got {gamma!r}")
    return r, b, p


def log_cumulative_ratios(
    behavior_logp: np.ndarray, target_logp: np.ndarray, log_ratio_clip: float | None = None
) -> np.ndarray:
    """log ρ_{0:t} = Σ_{k≤t} (log π_k − log μ_k), shape (n, T); per-step log ratios capped at ``log_ratio_clip``."""
    step = np.asarray(target_logp, dtype=np.float64) - np.asarray(behavior_logp, dtype=np.float64)
    if log_ratio_clip is not None:
        if not log_ratio_clip > 0:
            raise ValueError(f"log_ratio_clip must be > 0 or None, got {log_ratio_clip}")
        step = np.minimum(step, log_ratio_clip)
    return np.cumsum(step, axis=1)


def _shifted(log_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """exp(log_w − max over episodes) per column and the column maxima (−inf where a column is all −inf)."""
    m = log_w.max(axis=0)
    safe = np.where(np.isfinite(m), m, 0.0)
    return np.exp(log_w - safe), m


def normalized_step_weights(log_w: np.ndarray) -> np.ndarray:
    """Self-normalised weights ρ_{0:t}^{(i)} / Σ_j ρ_{0:t}^{(j)} of every step (columns summing to 1, or all 0)."""
    w, _ = _shifted(log_w)
    tot = w.sum(axis=0)
    return np.divide(w, tot, out=np.zeros_like(w), where=tot > 0)


def step_means(log_w: np.ndarray, x: np.ndarray, normalize: bool) -> np.ndarray:
    """Per step t: (1/n) Σ_i ρ_{0:t}^{(i)} x_it, or with ``normalize`` Σ_i ρ_{0:t}^{(i)} x_it / Σ_i ρ_{0:t}^{(i)}
    (0 where every weight is 0); ``log_w`` = log ρ_{0:t}, shape (n, T). Shape (T,)."""
    if normalize:
        return (normalized_step_weights(log_w) * x).sum(axis=0)
    w, m = _shifted(log_w)
    per_step = (w * x).mean(axis=0)
    with np.errstate(over="ignore"):
        scale = np.exp(np.where(np.isfinite(m), m, 0.0))
    return np.where(per_step != 0, scale * per_step, 0.0)


def effective_sample_size(log_w: np.ndarray) -> np.ndarray:
    """ESS = (Σ_i ρ_i)² / Σ_i ρ_i² over the first axis, computed in log space (0 where every weight is 0)."""
    w, _ = _shifted(np.asarray(log_w, dtype=np.float64))
    s1, s2 = w.sum(axis=0), (w**2).sum(axis=0)
    return np.divide(s1**2, s2, out=np.zeros_like(s1), where=s2 > 0)


def importance_sampling(
    rewards: np.ndarray,
    behavior_logp: np.ndarray,
    target_logp: np.ndarray,
    gamma: float,
    method: ISMethod = "pdwis",
    *,
    log_ratio_clip: float | None = None,
    log_density: bool = False,
) -> ISResult:
    """Any IS estimator of the module docstring (``method`` ∈ pdis, pdwis, tis, wis) with ESS diagnostics;
    ``log_density``: the log-probabilities are log-densities of continuous actions (may be > 0)."""
    if method not in IS_METHODS:
        raise ValueError(f"method must be one of {IS_METHODS}, got {method!r}")
    r, b, p = validate_is_inputs(rewards, behavior_logp, target_logp, gamma, log_density=log_density)
    n, T = r.shape
    log_w = log_cumulative_ratios(b, p, log_ratio_clip)
    disc = float(gamma) ** np.arange(T)
    ess_steps = effective_sample_size(log_w)
    if method in ("pdis", "pdwis"):
        value = float(disc @ step_means(log_w, r, normalize=method == "pdwis"))
    else:
        G = r @ disc
        last = log_w[:, -1]
        if np.isneginf(last).all():
            value = 0.0
        else:
            m = last.max()
            w = np.exp(last - m)
            value = float(np.exp(m) * (w @ G) / n) if method == "tis" else float((w @ G) / w.sum())
    return ISResult(value=value, method=method, ess_per_step=ess_steps, ess=float(ess_steps[-1]), n_episodes=n)


def pdis(
    rewards: np.ndarray,
    behavior_logp: np.ndarray,
    target_logp: np.ndarray,
    gamma: float,
    *,
    log_ratio_clip: float | None = None,
    log_density: bool = False,
) -> float:
    """Per-decision IS (ope.md §3): (1/n) Σ_i Σ_t γ^t ρ_{0:t} r_t."""
    return importance_sampling(
        rewards, behavior_logp, target_logp, gamma, "pdis", log_ratio_clip=log_ratio_clip, log_density=log_density
    ).value


def pdwis(
    rewards: np.ndarray,
    behavior_logp: np.ndarray,
    target_logp: np.ndarray,
    gamma: float,
    *,
    log_ratio_clip: float | None = None,
    log_density: bool = False,
) -> float:
    """Per-decision (step-wise) weighted IS, the paper's baseline (ope.md §3, [40]; eq. 45 in the paper's form)."""
    return importance_sampling(
        rewards, behavior_logp, target_logp, gamma, "pdwis", log_ratio_clip=log_ratio_clip, log_density=log_density
    ).value


def tis(
    rewards: np.ndarray,
    behavior_logp: np.ndarray,
    target_logp: np.ndarray,
    gamma: float,
    *,
    log_ratio_clip: float | None = None,
    log_density: bool = False,
) -> float:
    """Trajectory IS (paper eq. 43): (1/n) Σ_i ρ_{0:T−1} G_i."""
    return importance_sampling(
        rewards, behavior_logp, target_logp, gamma, "tis", log_ratio_clip=log_ratio_clip, log_density=log_density
    ).value


def wis(
    rewards: np.ndarray,
    behavior_logp: np.ndarray,
    target_logp: np.ndarray,
    gamma: float,
    *,
    log_ratio_clip: float | None = None,
    log_density: bool = False,
) -> float:
    """Weighted trajectory IS (paper eq. 44): Σ_i ρ_{0:T−1} G_i / Σ_i ρ_{0:T−1}."""
    return importance_sampling(
        rewards, behavior_logp, target_logp, gamma, "wis", log_ratio_clip=log_ratio_clip, log_density=log_density
    ).value


# ------------------------------------------------------------------ policies on logged data


def flat_states(states: np.ndarray) -> np.ndarray:
    """(n, T, *S) → (n·T, *S): the batch a policy sees."""
    states = np.asarray(states)
    return states.reshape((-1,) + states.shape[2:])


def target_logp(traj: Trajectories, policy: Policy) -> np.ndarray:
    """log π(u_t | s_t) of the logged policy actions (score vectors for ``kind == "scores"``), shape (n, T)."""
    if policy.kind != traj.kind:
        raise ValueError(f"policy kind {policy.kind!r} does not match the data's kind {traj.kind!r}")
    n, T = traj.n_episodes, traj.horizon
    actions = traj.actions.reshape((n * T,) + traj.actions.shape[2:])
    lp = np.asarray(policy.log_prob(flat_states(traj.states), actions), dtype=np.float64)
    if lp.shape != (n * T,):
        raise ValueError(f"policy.log_prob must return shape ({n * T},), got {lp.shape}")
    return lp.reshape(n, T)
