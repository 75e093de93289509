"""The deep latent MDP (DL-MDP) of Gao et al. (ICCPS 2022) §4.1, eqs. 16–25, Fig. 8: a learned simulator for OPE.

Model (ope.md §2):

- prior            p(z) = N(0, I), z ∈ R^d;
- encoder          q_φ(z_j | s_j) = N(μ_φ(s_j), diag σ_φ²(s_j))                      (eq. 22);
- decoder          p_ψ(s_{j+1}, r_j | z_j, u_j) = N(μ_ψ(z_j, u_j), diag σ_ψ²(z_j, u_j))  (eq. 23);

each a 2-layer MLP with 384 and 128 hidden units (paper §5.1). States, actions and the targets [s_{j+1}, r_j] are
standardised with training-split statistics; the Gaussians live in those standardised units.

Training maximises the κ-weighted ELBO of eq. 21 per transition,

    L = −κ · KL(q_φ(z_j|s_j) ‖ p(z)) + E_{z_j ~ q_φ} log p_ψ(s_{j+1}, r_j | z_j, u_j),

with the reparameterisations z_j = μ_φ + σ_φ·ε_φ (eq. 24) and [s_{j+1}, r_j] = μ_ψ + σ_ψ·ε_ψ (eq. 25), Adam at
lr 1e-3. A held-out split of whole episodes selects the checkpoint by the held-out value of the objective being
maximised (eq. 21 with the model's κ; for κ = 1 the ELBO itself) — never by ground-truth returns.

Evaluation (eqs. 16–17): from logged initial states s_0, repeat z_j ~ q_φ(z|s_j), u_j ~ π(s_j),
(s_{j+1}, r_j) ~ p_ψ(·|z_j, u_j) up to the truncation horizon of mdp.md §6, and average Σ_j γ^j r_j over episodes.

This module holds the DL-MDP's config, model and fit. The parts it shares with the feed-forward ablation
(``dbsope.ope.feedforward``) and DL-MDP+ (action encoding, networks, training loop, rollouts, checkpoints) live in
``dbsope.ope.learned_model`` and are re-exported here, so ``dbsope.ope.dlmdp`` stays the one import for the paper's
model.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from dbsope.data import Trajectories
from dbsope.ope.learned_model import (
    CHECKPOINT_FORMAT,
    TRAINING_PROFILES,
    ActionEncoding,
    FitResult,
    GaussianMLP,
    LearnedMDP,
    RolloutConfig,
    Rollouts,
    Standardizer,
    TrainingHistory,
    ValueEstimate,
    build_model,
    check_training_fields,
    config_from_dict,
    config_to_dict,
    evaluate_policies,
    gaussian_nll,
    kl_to_standard_normal,
    layer_sizes,
    load_checkpoint,
    rollout,
    save_checkpoint,
    seeded_streams,
    split_episodes,
    torch_generator,
    train_model,
    transitions,
    truncation_horizon,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "DLMDP",
    "TRAINING_PROFILES",
    "ActionEncoding",
    "DLMDPConfig",
    "FitResult",
    "GaussianMLP",
    "LearnedMDP",
    "RolloutConfig",
    "Rollouts",
    "Standardizer",
    "TrainingHistory",
    "ValueEstimate",
    "build_model",
    "config_from_dict",
    "config_to_dict",
    "evaluate_policies",
    "fit_dlmdp",
    "gaussian_nll",
    "kl_to_standard_normal",
    "load_checkpoint",
    "rollout",
    "save_checkpoint",
    "seeded_streams",
    "split_episodes",
    "torch_generator",
    "train_model",
    "transitions",
    "truncation_horizon",
]


@dataclass(frozen=True)
class DLMDPConfig:
    """Hyperparameters of the DL-MDP and its training (paper §4.1 and §5.1; ope.md §2).

    ``latent_dim`` (d) is not given in the paper (ope.md §2 fixes 16). ``batch_size`` is not given either; the run
    profile sets it with ``n_steps`` (paper: 80 000 steps). ``heldout_fraction`` of the episodes (at least one) is
    held out; every ``eval_every`` steps the held-out ELBO is computed and the best parameters are kept.
    ``patience`` (None: train all ``n_steps``, as the paper) stops training once that many consecutive held-out
    evaluations have not improved on the best; the kept parameters are the best seen either way, so early stopping
    only saves the steps that the selection would have discarded unless the objective recovers later.
    ``min_std`` floors every Gaussian standard deviation (standardised units).
    """

    action: ActionEncoding
    latent_dim: int = 16
    hidden_units: tuple[int, ...] = (384, 128)
    kappa: float = 1.0
    learning_rate: float = 1e-3
    n_steps: int = 80_000
    batch_size: int = 256
    heldout_fraction: float = 0.2
    eval_every: int = 500
    min_std: float = 1e-3
    seed: int = 0
    patience: int | None = None

    def __post_init__(self) -> None:
        check_training_fields(self)
        if self.latent_dim < 1:
            raise ValueError(f"latent_dim must be >= 1, got {self.latent_dim}")
        if self.kappa < 0:
            raise ValueError(f"kappa must be >= 0, got {self.kappa}")


class DLMDP(LearnedMDP):
    """The DL-MDP of §4.1 / Fig. 8: encoder q_φ(z|s) (eq. 22), decoder p_ψ(s', r | z, u) (eq. 23), prior N(0, I)."""

    model_name = "dlmdp"
    config_class = DLMDPConfig

    def __init__(self, config: DLMDPConfig, state_shape: tuple[int, ...], generator: torch.Generator):
        super().__init__(config, state_shape)
        d = config.latent_dim
        self.latent_dim = d
        self.noise_dim = d + self.state_dim + 1
        self.encoder = GaussianMLP(self.state_dim, config.hidden_units, d, config.min_std, generator)
        self.decoder = GaussianMLP(
            d + self.action.dim, config.hidden_units, self.state_dim + 1, config.min_std, generator
        )

    def loss_terms(
        self, s: torch.Tensor, u: torch.Tensor, y: torch.Tensor, noise: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """KL(q_φ(z|s) ‖ N(0,I)) and a one-sample estimate of −E_q log p_ψ(y | z, u), z reparameterised (eq. 24)."""
        mu_z, sd_z = self.encoder(s)
        z = mu_z + sd_z * noise[:, : self.latent_dim]
        mu_y, sd_y = self.decoder(torch.cat([z, u], dim=-1))
        return {"kl": kl_to_standard_normal(mu_z, sd_z), "nll": gaussian_nll(y, mu_y, sd_y)}

    def transition(self, s: torch.Tensor, u: torch.Tensor, noise: torch.Tensor, sample_reward: bool) -> torch.Tensor:
        """z_j ~ q_φ(z|s_j) (eqs. 16, 24), then [s_{j+1}, r_j] ~ p_ψ(·|z_j, u_j) (eqs. 17, 25)."""
        mu_z, sd_z = self.encoder(s)
        z = mu_z + sd_z * noise[:, : self.latent_dim]
        mu_y, sd_y = self.decoder(torch.cat([z, u], dim=-1))
        eps = noise[:, self.latent_dim :]
        if not sample_reward:
            eps = torch.cat([eps[:, :-1], torch.zeros_like(eps[:, -1:])], dim=-1)
        return mu_y + sd_y * eps

    def architecture(self) -> dict[str, Any]:
        d, S, A = self.latent_dim, self.state_dim, self.action.dim
        return {
            "model": self.model_name,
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
                    "layers": layer_sizes(self.encoder),
                },
                {
                    "name": "decoder",
                    "symbol": "p_ψ(s_{j+1}, r_j | z_j, u_j)",
                    "distribution": f"N(μ_ψ, diag σ_ψ²), dim {S + 1}",
                    "inputs": [f"z_j ({d})", f"u_j ({A})"],
                    "output": "s_{j+1}, r_j",
                    "layers": layer_sizes(self.decoder),
                },
            ],
            "action_encoding": dataclasses.asdict(self.action),
            "state_shape": list(self.state_shape),
            "n_parameters": int(sum(p.numel() for p in self.parameters())),
        }


def fit_dlmdp(traj: Trajectories, config: DLMDPConfig, progress: bool | None = None) -> FitResult:
    """Train a DL-MDP on logged trajectories (§4.1): seeded split, init, minibatches and noise from ``config.seed``."""
    streams = seeded_streams(config.seed, 4)
    model = DLMDP(config, traj.state_shape, torch_generator(streams[1]))
    return train_model(model, traj, streams, progress)
