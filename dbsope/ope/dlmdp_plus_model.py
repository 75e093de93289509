"""DL-MDP+'s model: its config, the batched ensemble networks, the model and the k-step error used to select
its checkpoint (docs/dlmdp_plus.md §2; eqs. 16–25). Training and evaluation are in ``dbsope.ope.dlmdp_plus``, which
re-exports every name here."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from dbsope.ope.learned_model import (
    ActionEncoding,
    KStepData,
    LearnedMDP,
    gaussian_nll,
)

__all__ = ["DLMDPPlusConfig", "DLMDPPlus", "EnsembleGaussianMLP", "EnsembleLinear", "kstep_error"]


# ============================================================================================ 1. config
@dataclass(frozen=True)
class DLMDPPlusConfig:
    """Hyperparameters of DL-MDP+ (docs/dlmdp_plus.md lists the candidates tried and the selection rule).

    ``latent_dim``, ``kappa``, ``learning_rate``, ``batch_size`` and ``heldout_fraction`` as the paper's variant
    (``DLMDPConfig``); ``hidden_units`` per member (paper: 384, 128 for the single model). ``min_std``/``max_std``
    softly bound the decoder σ to (min_std, min_std + max_std) (standardised units; the encoder keeps the paper's
    1e-3 floor). ``weight_decay``: AdamW's decoupled decay. ``free_bits``: nats per latent
    dimension exempt from the KL penalty (0: eq. 21 as written). ``patience``: stop after that many evaluations
    without a better held-out k-step error (the best checkpoint is kept either way).
    """

    action: ActionEncoding
    latent_dim: int = 16
    hidden_units: tuple[int, ...] = (64, 64)
    ensemble_size: int = 5
    kappa: float = 1.0
    free_bits: float = 0.0
    min_std: float = 0.05
    max_std: float = 2.0
    weight_decay: float = 1e-4
    learning_rate: float = 1e-3
    n_steps: int = 3000
    batch_size: int = 256
    heldout_fraction: float = 0.2
    eval_every: int = 100
    patience: int | None = 5
    selection_horizon: int = 15
    window_stride: int = 5
    state_noise: float = 0.0
    """Scale of ε_ψ on s_{j+1} in rollouts and the k-step error (1: eq. 25 as written; 0: the decoder mean)."""
    gamma: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.action, ActionEncoding):
            raise TypeError(f"action must be an ActionEncoding, got {type(self.action).__name__}")
        positive = (
            "latent_dim",
            "ensemble_size",
            "n_steps",
            "batch_size",
            "eval_every",
            "selection_horizon",
            "window_stride",
        )
        bad = [f for f in positive if not isinstance(getattr(self, f), int) or getattr(self, f) < 1]
        if bad or not self.hidden_units or any(h < 1 for h in self.hidden_units):
            raise ValueError(f"DLMDPPlusConfig fields {bad or ['hidden_units']} must be positive ints")
        if not 0 < self.min_std < self.max_std:
            raise ValueError(f"need 0 < min_std < max_std, got {self.min_std}, {self.max_std}")
        if self.kappa < 0 or self.free_bits < 0 or self.weight_decay < 0 or self.learning_rate <= 0:
            raise ValueError(
                "kappa, free_bits, weight_decay must be >= 0 and learning_rate > 0, got "
                f"{self.kappa}, {self.free_bits}, {self.weight_decay}, {self.learning_rate}"
            )
        if not 0.0 < self.heldout_fraction < 1.0 or not 0.0 <= self.gamma < 1.0:
            raise ValueError(
                f"heldout_fraction must be in (0, 1) and gamma in [0, 1), got {self.heldout_fraction}, {self.gamma}"
            )
        if self.patience is not None and self.patience < 1:
            raise ValueError(f"patience must be None or >= 1 evaluations, got {self.patience}")
        if not 0.0 <= self.state_noise <= 1.0:
            raise ValueError(f"state_noise must be in [0, 1], got {self.state_noise}")


# ============================================================================================ 2. ensemble networks
class EnsembleLinear(nn.Module):
    """K independent affine maps applied to (K, B, n_in) at once (PyTorch's default initialisation per member)."""

    def __init__(self, k: int, n_in: int, n_out: int, generator: torch.Generator):
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)
        self.weight = nn.Parameter(torch.empty(k, n_in, n_out).uniform_(-bound, bound, generator=generator))
        self.bias = nn.Parameter(torch.empty(k, 1, n_out).uniform_(-bound, bound, generator=generator))

    def forward(self, x: torch.Tensor, member: int | None = None) -> torch.Tensor:
        """(K, B, n_in) → (K, B, n_out); with ``member`` m: (B, n_in) → (B, n_out) through member m only."""
        if member is not None:
            return torch.addmm(self.bias[member], x, self.weight[member])
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleGaussianMLP(nn.Module):
    """x ↦ N(μ(x), diag σ²(x)) per member with PETS' soft log-σ bounds: log σ is softly capped at log max_std, then
    softly floored at log min_std, so min_std < σ < min_std + max_std."""

    def __init__(
        self,
        k: int,
        n_in: int,
        hidden_units: Sequence[int],
        n_out: int,
        min_std: float,
        max_std: float,
        generator: torch.Generator,
    ):
        super().__init__()
        self.n_in, self.hidden_units, self.n_out = n_in, tuple(hidden_units), n_out
        layers: list[nn.Module] = []
        width = n_in
        for h in hidden_units:
            layers += [EnsembleLinear(k, width, h, generator), nn.ReLU()]
            width = h
        layers.append(EnsembleLinear(k, width, 2 * n_out, generator))
        self.net = nn.Sequential(*layers)
        self.log_min, self.log_max = math.log(min_std), math.log(max_std)

    def forward(self, x: torch.Tensor, member: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        for layer in self.net:
            x = layer(x, member) if isinstance(layer, EnsembleLinear) else layer(x)
        mean, raw = x.chunk(2, dim=-1)
        log_sd = self.log_max - nn.functional.softplus(self.log_max - raw)
        log_sd = self.log_min + nn.functional.softplus(log_sd - self.log_min)
        return mean, log_sd.exp()


# ============================================================================================ 3. the model
class DLMDPPlus(LearnedMDP):
    """K DL-MDPs (eqs. 22–23) in one module; inputs and outputs carry a leading member axis (K, B, ·)."""

    model_name = "dlmdp_plus"
    config_class = DLMDPPlusConfig

    def __init__(self, config: DLMDPPlusConfig, state_shape: tuple[int, ...], generator: torch.Generator):
        super().__init__(config, state_shape)
        K, d = config.ensemble_size, config.latent_dim
        self.n_members, self.latent_dim = K, d
        self.noise_dim = d + self.state_dim + 1
        self.encoder = EnsembleGaussianMLP(K, self.state_dim, config.hidden_units, d, 1e-3, 1e3, generator)
        self.decoder = EnsembleGaussianMLP(
            K, d + self.action.dim, config.hidden_units, self.state_dim + 1, config.min_std, config.max_std, generator
        )
        self.row_members: torch.Tensor | None = None
        """The member simulating each row of a rollout batch (``transition``); None outside rollouts."""

    def members_forward(
        self, s: torch.Tensor, u: torch.Tensor, noise: torch.Tensor, member: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(μ_z, σ_z, μ_y, σ_y) for (K, B, ·) inputs, or (B, ·) inputs of one ``member``; z = μ_φ + σ_φ·ε
        (eq. 24)."""
        mu_z, sd_z = self.encoder(s, member)
        z = mu_z + sd_z * noise[..., : self.latent_dim]
        mu_y, sd_y = self.decoder(torch.cat([z, u], dim=-1), member)
        return mu_z, sd_z, mu_y, sd_y

    def loss_terms(
        self, s: torch.Tensor, u: torch.Tensor, y: torch.Tensor, noise: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Per member and transition (K, B): ``kl`` = KL(q_φ(z|s) ‖ p(z)) (eq. 21), its per-dimension terms
        ``kl_dims`` (K, B, d), and ``nll`` = one-sample −log p_ψ(y | z, u) with z reparameterised (eq. 24)."""
        mu_z, sd_z, mu_y, sd_y = self.members_forward(s, u, noise)
        kl_dims = 0.5 * (mu_z**2 + sd_z**2 - 1.0 - 2.0 * torch.log(sd_z))
        return {"kl": kl_dims.sum(-1), "kl_dims": kl_dims, "nll": gaussian_nll(y, mu_y, sd_y)}

    def transition(self, s: torch.Tensor, u: torch.Tensor, noise: torch.Tensor, sample_reward: bool) -> torch.Tensor:
        """z ~ q_φ(z|s) (eqs. 16, 24), then [s', r] ~ p_ψ(·|z, u) (eqs. 17, 25), row i through member
        ``self.row_members[i]`` (set by ``evaluate_policies_plus``)."""
        if self.row_members is None or len(self.row_members) != len(s):
            raise RuntimeError(
                "DLMDPPlus.transition needs row_members (one member per row; evaluate_policies_plus sets them)"
            )
        K = self.n_members
        x = lambda t: t.unsqueeze(0).expand(K, *t.shape)  # noqa: E731
        _, _, mu_y, sd_y = self.members_forward(x(s), x(u), x(noise))
        rows = torch.arange(len(s))
        mu_y, sd_y = mu_y[self.row_members, rows], sd_y[self.row_members, rows]
        eps = noise[:, self.latent_dim :]
        eps = torch.cat(
            [self.config.state_noise * eps[:, :-1], eps[:, -1:] if sample_reward else 0 * eps[:, -1:]], dim=-1
        )
        return mu_y + sd_y * eps

    def architecture(self) -> dict[str, Any]:
        d, S, A, K = self.latent_dim, self.state_dim, self.action.dim, self.n_members
        widths = lambda net: [net.n_in, *net.hidden_units, 2 * net.n_out]  # noqa: E731
        cfg = self.config
        return {
            "model": self.model_name,
            "ensemble_size": K,
            "blocks": [
                {
                    "name": "prior",
                    "symbol": "p(z_j)",
                    "distribution": f"N(0, I_{d})",
                    "inputs": [],
                    "output": "z_j",
                    "layers": [],
                },
                {
                    "name": "encoder",
                    "symbol": "q_φ(z_j | s_j)",
                    "distribution": f"N(μ_φ, diag σ_φ²), dim {d}",
                    "inputs": [f"s_j ({S})"],
                    "output": "z_j",
                    "layers": widths(self.encoder),
                },
                {
                    "name": "decoder",
                    "symbol": "p_ψ(s_{j+1}, r_j | z_j, u_j)",
                    "distribution": f"N(μ_ψ, diag σ_ψ²), σ_ψ in [{cfg.min_std}, {cfg.max_std}], dim {S + 1}",
                    "inputs": [f"z_j ({d})", f"u_j ({A})"],
                    "output": "s_{j+1}, r_j",
                    "layers": widths(self.decoder),
                },
            ],
            "action_encoding": dataclasses.asdict(self.action),
            "state_shape": list(self.state_shape),
            "n_parameters": int(sum(p.numel() for p in self.parameters())),
        }


# ============================================================================================ 4. k-step error
@torch.no_grad()
def kstep_error(model: DLMDPPlus, data: KStepData, gamma: float, noise: torch.Tensor) -> dict[str, float]:
    """Open-loop k-step prediction of every member through the logged actions (eqs. 16–17, s' sampled with the
    fixed ``noise`` (k, W, noise_dim) scaled by ``state_noise``, the mean reward): the mean squared error of the
    ensemble-mean discounted reward sum Σ_j γ^j r̂_j (``return_mse``, the selection criterion; per member:
    ``return_mse_members``) and, averaged over members, of the per-step reward
    (``reward_mse``) and of the next-state EI / beta window means (``ei_mse``, ``beta_mse``; standardised by
    the logged data's std)."""
    K, (W, k) = model.n_members, data.rewards.shape
    s = model.state_norm(torch.as_tensor(data.states)).unsqueeze(0).expand(K, W, -1)
    rhat = np.zeros((K, W, k))
    bhat = np.zeros((K, W, k, 2))
    rows = model.state_shape[0] if len(model.state_shape) == 2 else 1
    for j in range(k):
        u = model.action_norm(torch.as_tensor(data.actions[:, j])).unsqueeze(0).expand(K, W, -1)
        eps = noise[j].unsqueeze(0).expand(K, W, -1)
        _, _, mu_y, sd_y = model.members_forward(s, u, eps)
        e = eps[..., model.latent_dim :] * model.config.state_noise
        e[..., -1] = 0.0
        y = model.target_norm.inverse(mu_y + sd_y * e)
        rhat[:, :, j] = y[..., -1].numpy()
        nxt = y[..., :-1]
        bhat[:, :, j] = nxt.reshape(K, W, rows, -1).mean(-1)[..., :2].numpy() if rows >= 2 else nxt[..., :2].numpy()
        s = model.state_norm(nxt)
    disc = gamma ** np.arange(k)
    scale = data.biomarkers.reshape(-1, 2).std(0) + 1e-12
    return {
        "return_mse": float(((rhat.mean(0) @ disc - data.rewards @ disc) ** 2).mean()),
        "return_mse_members": float(((rhat @ disc - data.rewards @ disc) ** 2).mean()),
        "reward_mse": float(((rhat - data.rewards) ** 2).mean()),
        "reward_mse_first": float(((rhat[:, :, 0] - data.rewards[:, 0]) ** 2).mean()),
        "ei_mse": float((((bhat[..., 0] - data.biomarkers[..., 0]) / scale[0]) ** 2).mean()),
        "beta_mse": float((((bhat[..., 1] - data.biomarkers[..., 1]) / scale[1]) ** 2).mean()),
    }
