"""DEIS: the discounted state density-ratio estimator of Liu et al. 2018 (the paper's [32]; ope.md §4; paper
Appendix D, eqs. 46–48).

A softplus MLP w(s) ≈ d_π(s)/d_μ(s) (normalised discounted visitations, eq. 46) is trained to minimise the kernel
discrepancy of the flow equation d_π = (1 − γ) d0 + γ P_πᵀ d_π over the RKHS unit ball,

    D(w) = ‖ γ·E_p[w(s) β k(s', ·)] − E_p[w(s) k(s, ·)] + (1 − γ)·E_{s0}[k(s0, ·)] ‖²_H,   β = π(u|s)/μ(u|s),

with a Gaussian RBF k(x, y) = exp(−‖x − y‖² / (2h²)) on standardised states (h inside the exponential, h = the
median pairwise distance of a state sample). On one minibatch it is the V-statistic vᵀ K v over the stacked points
X = [s'_1..s'_B, s_1..s_B, s0_1..s0_M] with v = [γ p_i w_i β_i, −p_i w_i, (1 − γ)/M]: exactly the six-term
expansion of ope.md §4 (γ² on K(s', s'), products w_i w_j, the constant term included), one batch for every term,
hence never negative. A soft penalty λ(mean_p w − 1)² is added; the initial-state term fixes the scale.

p_i ∝ γ^{t_i}: minibatches are drawn with probability ∝ γ^{t_i} (with replacement) and weighted uniformly, which
is the same objective as uniform draws weighted by p_i, with less variance at small γ. With several behaviour
policies, β uses each episode's own μ and w estimates d_π / d_mix (the mixture the data samples).

The estimate (eq. 48): V̂ = Z_T · Σ_i p_i w_i β_i r_i / Σ_i p_i w_i β_i over all logged transitions,
Z_T = (1 − γ^T)/(1 − γ).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dbsope.data import Trajectories
from dbsope.ope.fqe import Standardizer, _check_positive
from dbsope.ope.importance import flat_states, target_logp
from dbsope.ope.stacked import StackedMLP, seed_streams, target_streams
from dbsope.policy import Policy

__all__ = [
    "DEISConfig",
    "DEISResult",
    "DensityRatio",
    "deis",
    "deis_many",
    "fit_density_ratio",
    "fit_density_ratios",
    "kernel_loss",
    "median_bandwidth",
    "weight_diagnosis",
]


@dataclass(frozen=True)
class DEISConfig:
    """DEIS hyperparameters (sized for 12 000 transitions of 40-number states).

    ``batch_size`` transitions and ``n_initial`` logged initial states per step; Adam's learning rate decays
    linearly from ``lr`` to ``lr · lr_final_fraction`` over the ``n_steps``; ``penalty`` is λ;
    ``bandwidth_sample`` states set the median-distance bandwidth (``bandwidth`` overrides it);
    ``log_ratio_clip`` caps log β from above (off by default)."""

    hidden: tuple[int, ...] = (64, 64)
    n_steps: int = 1500
    batch_size: int = 256
    n_initial: int = 64
    lr: float = 3e-3
    lr_final_fraction: float = 0.1
    penalty: float = 1.0
    bandwidth: float | None = None
    bandwidth_sample: int = 1000
    log_ratio_clip: float | None = None

    def __post_init__(self) -> None:
        _check_positive(self, ("n_steps", "batch_size", "n_initial", "lr", "bandwidth_sample"))
        if not 0 < self.lr_final_fraction <= 1:
            raise ValueError(f"DEISConfig.lr_final_fraction must be in (0, 1], got {self.lr_final_fraction}")
        if self.penalty < 0:
            raise ValueError(f"DEISConfig.penalty must be >= 0, got {self.penalty}")
        if self.bandwidth is not None and not self.bandwidth > 0:
            raise ValueError(f"DEISConfig.bandwidth must be > 0 or None, got {self.bandwidth}")
        if self.log_ratio_clip is not None and not self.log_ratio_clip > 0:
            raise ValueError(f"DEISConfig.log_ratio_clip must be > 0 or None, got {self.log_ratio_clip}")


@dataclass(frozen=True)
class DensityRatio:
    """The fitted w(s) ≥ 0; call it on states of shape (B, *S)."""

    net: nn.Module
    standardizer: Standardizer

    @torch.no_grad()
    def __call__(self, states: np.ndarray) -> np.ndarray:
        x = self.standardizer(np.asarray(states).reshape(len(states), -1))
        return nn.functional.softplus(self.net(x)[:, 0]).numpy().astype(np.float64)


@dataclass(frozen=True)
class DEISResult:
    """V̂ (eq. 48), the ratio model, its values ``w_logged`` (n, T) on the logged states, the bandwidth and the
    loss per step."""

    value: float
    ratio: DensityRatio
    w_logged: np.ndarray
    bandwidth: float
    loss_history: np.ndarray


def median_bandwidth(x: torch.Tensor) -> float:
    """Median pairwise Euclidean distance between distinct rows (mean of positive distances if the median is 0)."""
    d = torch.cdist(x, x)
    iu = torch.triu_indices(len(x), len(x), offset=1)
    d = d[iu[0], iu[1]].double().numpy()
    med = float(np.median(d)) if len(d) else 0.0
    if med > 0:
        return med
    pos = d[d > 0]
    return float(pos.mean()) if len(pos) else 1.0


def kernel_loss(
    w: torch.Tensor,
    w_beta: torch.Tensor,
    x: torch.Tensor,
    x_next: torch.Tensor,
    x0: torch.Tensor,
    gamma: float,
    bandwidth: float,
) -> torch.Tensor:
    """D(w) on one minibatch with uniform p_i = 1/B: vᵀ K v over [x_next, x, x0] (module docstring)."""
    B, M = len(w), len(x0)
    pts = torch.cat([x_next, x, x0])
    with torch.no_grad():
        K = torch.exp(-torch.cdist(pts, pts).square() / (2.0 * bandwidth**2))
    v = torch.cat([gamma * w_beta / B, -w / B, torch.full((M,), (1.0 - gamma) / M, dtype=w.dtype)])
    return v @ K @ v


def _log_betas(
    traj: Trajectories, targets: list[Policy], cfg: DEISConfig, log_betas: list[np.ndarray] | None
) -> list[np.ndarray]:
    """log π_j − log μ per target (given or computed), capped at ``cfg.log_ratio_clip``, checked for float32."""
    n, T = traj.n_episodes, traj.horizon
    if log_betas is None:
        log_betas = [target_logp(traj, pi) - traj.behavior_logp for pi in targets]
    if len(log_betas) != len(targets):
        raise ValueError(f"log_betas must hold one array per target ({len(targets)}), got {len(log_betas)}")
    out = []
    for lb in log_betas:
        if lb.shape != (n, T):
            raise ValueError(f"log_beta must have shape {(n, T)}, got {lb.shape}")
        lb = np.minimum(lb, cfg.log_ratio_clip) if cfg.log_ratio_clip is not None else lb
        if lb.max() > 80.0:
            raise ValueError(
                f"log π/μ reaches {lb.max():.1f} > 80 (β overflows float32); set DEISConfig.log_ratio_clip"
            )
        out.append(lb)
    return out


def fit_density_ratios(
    traj: Trajectories,
    targets: list[Policy],
    cfg: DEISConfig = DEISConfig(),
    *,
    seed: int = 0,
    log_betas: list[np.ndarray] | None = None,
) -> tuple[list[DensityRatio], float, np.ndarray]:
    """Train w_j(s) for every target j at once (module docstring); returns (ratios, bandwidth, loss per step and
    target, shape (n_steps, J)). ``log_betas``: the (n, T) log π_j − log μ, reused if given.

    The targets share the data, so they share one random stream (``seed_streams(seed)``) for the bandwidth sample
    and the minibatches: one kernel matrix per step serves all J (eq. 47). Target j's network is initialised from
    :func:`~dbsope.ope.stacked.target_streams` ``(seed, j)``; its gradient is that of its own loss and Adam is per
    element, so target j's fit does not depend on the other targets (up to float rounding of the batched products).
    """
    if not targets:
        raise ValueError("targets must hold at least one policy")
    gen, _ = seed_streams(seed)
    n, T, g = traj.n_episodes, traj.horizon, float(traj.gamma)
    log_betas = _log_betas(traj, targets, cfg, log_betas)
    J = len(targets)
    s = flat_states(traj.states).reshape(n * T, -1)
    std = Standardizer.fit(s)
    x, x_next = std(s), std(flat_states(traj.next_states).reshape(n * T, -1))
    x0 = std(traj.states[:, 0].reshape(n, -1))
    beta = torch.as_tensor(np.exp(np.stack(log_betas).reshape(J, -1)), dtype=torch.float32)  # (J, N)
    if cfg.bandwidth is not None:
        h = float(cfg.bandwidth)
    else:
        sub = torch.randint(n * T, (min(cfg.bandwidth_sample, n * T),), generator=gen)
        h = median_bandwidth(x[sub])
    p = torch.as_tensor(np.tile(g ** np.arange(T), n), dtype=torch.float64)
    net = StackedMLP(x.shape[1], cfg.hidden, 1, [target_streams(seed, j)[0] for j in range(J)])
    opt = torch.optim.Adam(net.parameters, lr=cfg.lr)
    decay = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k: 1.0 - (1.0 - cfg.lr_final_fraction) * k / max(cfg.n_steps - 1, 1)
    )
    B, M = cfg.batch_size, cfg.n_initial
    v0 = torch.full((J, M), (1.0 - g) / M)
    losses = torch.empty(cfg.n_steps, J)
    for step in range(cfg.n_steps):
        idx = torch.multinomial(p, B, replacement=True, generator=gen)
        idx0 = torch.randint(n, (M,), generator=gen)
        xi = x[idx]
        pts = torch.cat([x_next[idx], xi, x0[idx0]])
        with torch.no_grad():
            K = torch.exp(-torch.cdist(pts, pts).square() / (2.0 * h**2))
        w = nn.functional.softplus(net(xi)[..., 0])  # (J, B)
        v = torch.cat([g * w * beta[:, idx] / B, -w / B, v0], 1)
        loss = ((v @ K) * v).sum(1)  # kernel_loss of every target on the one K
        total = (loss + cfg.penalty * (w.mean(1) - 1.0) ** 2).sum()
        opt.zero_grad()
        total.backward()
        opt.step()
        decay.step()
        losses[step] = loss.detach()
    ratios = [DensityRatio(net.module(j), std) for j in range(J)]
    return ratios, h, losses.double().numpy()


def fit_density_ratio(
    traj: Trajectories,
    target: Policy,
    cfg: DEISConfig = DEISConfig(),
    *,
    seed: int = 0,
    log_beta: np.ndarray | None = None,
) -> tuple[DensityRatio, float, np.ndarray]:
    """:func:`fit_density_ratios` for one target: (ratio, bandwidth, loss per step)."""
    log_betas = None if log_beta is None else [log_beta]
    ratios, h, losses = fit_density_ratios(traj, [target], cfg, seed=seed, log_betas=log_betas)
    return ratios[0], h, losses[:, 0]


def _value(traj: Trajectories, w: np.ndarray, log_beta: np.ndarray) -> float:
    """Eq. 48 with p_i w_i β_i in log space: γ^t · w · exp(log β), normalised over all transitions."""
    T, g = traj.horizon, float(traj.gamma)
    with np.errstate(divide="ignore"):
        log_q = np.log(w) + log_beta + np.arange(T) * np.log(g if g > 0 else 1e-300)
    m = log_q.max()
    q = np.exp(log_q - m) if np.isfinite(m) else np.zeros_like(log_q)
    z_T = (1 - g**T) / (1 - g) if g < 1 else float(T)
    return float(z_T * (q * traj.rewards).sum() / q.sum()) if q.sum() > 0 else 0.0


def deis_many(
    traj: Trajectories, targets: list[Policy], cfg: DEISConfig = DEISConfig(), *, seed: int = 0
) -> list[DEISResult]:
    """DEIS estimates of every target's V_π (eq. 48) from one joint fit (:func:`fit_density_ratios`);
    deterministic under ``seed``."""
    n, T = traj.n_episodes, traj.horizon
    log_betas = _log_betas(traj, targets, cfg, None)
    ratios, h, losses = fit_density_ratios(traj, targets, cfg, seed=seed, log_betas=log_betas)
    states = flat_states(traj.states)
    out = []
    for j, (ratio, lb) in enumerate(zip(ratios, log_betas, strict=True)):
        w = ratio(states).reshape(n, T)
        out.append(DEISResult(_value(traj, w, lb), ratio, w, h, losses[:, j]))
    return out


def deis(traj: Trajectories, target: Policy, cfg: DEISConfig = DEISConfig(), *, seed: int = 0) -> DEISResult:
    """DEIS estimate of V_π (eq. 48) from ``traj``: :func:`deis_many` of the one target; deterministic under
    ``seed``."""
    return deis_many(traj, [target], cfg, seed=seed)[0]


def weight_diagnosis(
    traj: Trajectories,
    target: Policy,
    cfg: DEISConfig = DEISConfig(),
    *,
    seed: int = 0,
    result: DEISResult | None = None,
    top: int = 3,
) -> dict[str, object]:
    """Where the normalised weights q_i ∝ γ^{t_i} w(s_i) β_i of eq. 48 put their mass (docs/dlmdp_plus.md §DEIS).

    Returns the Kish effective sample size Σq²-normalised (``ess`` = (Σq)²/Σq², out of ``n_transitions``), the
    largest share, the ``top`` transitions (episode, step, reward, share), the share on t = 0, the share on each
    distinct reward value, the largest log β, and the same ESS with w ≡ 1 (``ess_without_w``: how much of the
    collapse the per-step ratios β alone explain). ``result``: a stored ``deis`` fit of the same inputs (else
    refitted with ``seed``)."""
    n, T, g = traj.n_episodes, traj.horizon, float(traj.gamma)
    log_beta = target_logp(traj, target) - traj.behavior_logp
    res = result if result is not None else deis(traj, target, cfg, seed=seed)
    if cfg.log_ratio_clip is not None:
        log_beta = np.minimum(log_beta, cfg.log_ratio_clip)
    log_t = np.arange(T) * np.log(g if g > 0 else 1e-300)

    def normalised(log_q: np.ndarray) -> np.ndarray:
        q = np.exp(log_q - log_q.max())
        return q / q.sum()

    with np.errstate(divide="ignore"):
        q = normalised(np.log(res.w_logged) + log_beta + log_t)
    q1 = normalised(log_beta + log_t)
    order = np.argsort(q.ravel())[::-1][:top]
    rewards = traj.rewards
    levels = np.unique(rewards)
    return {
        "value": res.value,
        "n_transitions": int(n * T),
        "ess": float(1.0 / np.square(q).sum()),
        "ess_without_w": float(1.0 / np.square(q1).sum()),
        "max_share": float(q.max()),
        "top": [
            {
                "episode": int(i // T),
                "step": int(i % T),
                "reward": float(rewards.ravel()[i]),
                "share": float(q.ravel()[i]),
            }
            for i in order
        ],
        "share_t0": float(q[:, 0].sum()),
        "share_by_reward": {f"{v:g}": float(q[rewards == v].sum()) for v in levels} if len(levels) <= 10 else {},
        "max_log_beta": float(log_beta.max()),
        "median_log_beta": float(np.median(log_beta)),
        "z_T": (1 - g**T) / (1 - g) if g < 1 else float(T),
    }
