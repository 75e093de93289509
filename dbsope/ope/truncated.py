"""Truncated per-decision importance sampling (TPDIS): PDIS with every per-decision weight capped by Ionides' rule
(E. L. Ionides, "Truncated importance sampling", J. Comput. Graph. Stat. 17(2), 2008, eq. 3).

With ρ_{0:t}^{(i)} = ∏_{k≤t} π(u_k|s_k)/μ(u_k|s_k) over n episodes, the weights of step t are truncated at
τ_t = √n · w̄_t, w̄_t = (1/n) Σ_i ρ_{0:t}^{(i)}, and

    V̂ = Σ_t γ^t (1/n) Σ_i min(ρ_{0:t}^{(i)}, τ_t) r_t^{(i)}.

The rule has no parameter to tune: τ_t grows with √n, so the estimator is consistent where PDIS is (Ionides
2008, Thm. 2), and for n ≥ 1 a policy evaluated on its own data (all weights 1) gives the Monte-Carlo mean. It
trades PDIS's unbiasedness for a variance bounded by the cap; unlike PDWIS (Thomas' consistent weighted PDIS) it
does not self-normalise, so a target far from μ is shrunk toward 0 rather than toward the behaviour's returns.
Weights are formed in log space (``dbsope.ope.importance``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from dbsope.ope.adapters import LoggedData
from dbsope.ope.base import EstimateResult, TargetEstimate
from dbsope.ope.importance import log_cumulative_ratios, step_means, target_logp, validate_is_inputs
from dbsope.policy import Policy


@dataclass(frozen=True)
class TPDISResult:
    """The estimate, the caps log τ_t (shape (T,)) and the share of the n·T weights the cap lowered."""

    value: float
    log_caps: np.ndarray
    truncated_fraction: float


def truncation_caps(log_w: np.ndarray) -> np.ndarray:
    """log τ_t = log(√n · (1/n) Σ_i ρ_{0:t}^{(i)}) of the log weights ``log_w`` (n, T); −inf where every weight
    is 0."""
    n = log_w.shape[0]
    with np.errstate(divide="ignore"):
        return logsumexp(log_w, axis=0) - 0.5 * math.log(n)


def truncated_pdis(
    rewards: np.ndarray, behavior_logp: np.ndarray, target_logp: np.ndarray, gamma: float, *, log_density: bool = False
) -> TPDISResult:
    """TPDIS of the module docstring from (n, T) arrays of rewards, log μ and log π of the logged actions
    (``log_density``: log-densities of score actions, which may be positive; ``importance.validate_is_inputs``)."""
    r, b, p = validate_is_inputs(rewards, behavior_logp, target_logp, gamma, log_density=log_density)
    log_w = log_cumulative_ratios(b, p)
    log_cap = truncation_caps(log_w)
    capped = np.minimum(log_w, log_cap[None, :])
    disc = float(gamma) ** np.arange(r.shape[1])
    value = float(disc @ step_means(capped, r, normalize=False))
    return TPDISResult(value, log_cap, float(np.mean(log_w > log_cap[None, :])))


class TruncatedPDIS(LoggedData):
    """TPDIS behind the estimator protocol (registry family ``"tpdis"``); no settings."""

    methods = ("tpdis",)

    def estimate(self, policies: Sequence[Policy]) -> EstimateResult:
        traj = self.trajectories
        ests = []
        for pi in policies:
            res = truncated_pdis(
                traj.rewards, traj.behavior_logp, target_logp(traj, pi), traj.gamma, log_density=traj.kind == "scores"
            )
            ests.append(TargetEstimate(res.value, diagnostics={"tpdis_truncated_fraction": res.truncated_fraction}))
        return EstimateResult({"tpdis": tuple(ests)})
