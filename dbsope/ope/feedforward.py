"""Feed-forward dynamics model: the no-latent ablation of the DL-MDP (ope.md §2, §5).

p_ψ(s_{j+1}, r_j | s_j, u_j) = N(μ_ψ(s_j, u_j), diag σ_ψ²(s_j, u_j)), one Gaussian MLP of the DL-MDP's sizes
(384, 128) on the concatenated standardised state and encoded action, trained by maximum likelihood (the DL-MDP loss
without the KL term). Training, held-out model selection (held-out log-likelihood, the ELBO with KL ≡ 0), rollouts,
evaluation and checkpoints are the shared ones of ``dbsope.ope.learned_model`` (use its ``evaluate_policies`` on
the result).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from dbsope.data import Trajectories
from dbsope.ope.learned_model import (
    ActionEncoding,
    FitResult,
    GaussianMLP,
    LearnedMDP,
    check_training_fields,
    gaussian_nll,
    layer_sizes,
    seeded_streams,
    torch_generator,
    train_model,
)


@dataclass(frozen=True)
class FeedForwardConfig:
    """Hyperparameters of the feed-forward ablation: the DL-MDP's training fields without ``latent_dim``/``kappa``."""

    action: ActionEncoding
    hidden_units: tuple[int, ...] = (384, 128)
    learning_rate: float = 1e-3
    n_steps: int = 80_000
    batch_size: int = 256
    heldout_fraction: float = 0.2
    eval_every: int = 500
    min_std: float = 1e-3
    seed: int = 0
    patience: int | None = None
    """Early stopping after this many held-out evaluations without improvement (``DLMDPConfig.patience``)."""

    def __post_init__(self) -> None:
        check_training_fields(self)


class FeedForwardMDP(LearnedMDP):
    """(s_j, u_j) ↦ N(μ_ψ, diag σ_ψ²) over [s_{j+1}, r_j]: no latent variable, no encoder."""

    model_name = "feedforward"
    config_class = FeedForwardConfig

    def __init__(self, config: FeedForwardConfig, state_shape: tuple[int, ...], generator: torch.Generator):
        super().__init__(config, state_shape)
        self.noise_dim = self.state_dim + 1
        self.dynamics = GaussianMLP(
            self.state_dim + self.action.dim, config.hidden_units, self.state_dim + 1, config.min_std, generator
        )

    def loss_terms(
        self, s: torch.Tensor, u: torch.Tensor, y: torch.Tensor, noise: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        mean, std = self.dynamics(torch.cat([s, u], dim=-1))
        nll = gaussian_nll(y, mean, std)
        return {"kl": torch.zeros_like(nll), "nll": nll}

    def transition(self, s: torch.Tensor, u: torch.Tensor, noise: torch.Tensor, sample_reward: bool) -> torch.Tensor:
        mean, std = self.dynamics(torch.cat([s, u], dim=-1))
        if not sample_reward:
            noise = torch.cat([noise[:, :-1], torch.zeros_like(noise[:, -1:])], dim=-1)
        return mean + std * noise

    def architecture(self) -> dict[str, Any]:
        S, A = self.state_dim, self.action.dim
        return {
            "model": self.model_name,
            "blocks": [
                {
                    "name": "dynamics",
                    "symbol": "p_ψ(s_{j+1}, r_j | s_j, u_j)",
                    "distribution": f"N(μ_ψ, diag σ_ψ²), dim {S + 1}",
                    "inputs": [f"s_j ({S})", f"u_j ({A})"],
                    "output": "s_{j+1}, r_j",
                    "layers": layer_sizes(self.dynamics),
                },
            ],
            "action_encoding": {"kind": self.action.kind, "dim": self.action.dim, "k": self.action.k},
            "state_shape": list(self.state_shape),
            "n_parameters": int(sum(p.numel() for p in self.parameters())),
        }


def fit_feedforward(traj: Trajectories, config: FeedForwardConfig, progress: bool | None = None) -> FitResult:
    """Train the feed-forward ablation on logged trajectories with the DL-MDP's seeded training loop."""
    streams = seeded_streams(config.seed, 4)
    model = FeedForwardMDP(config, traj.state_shape, torch_generator(streams[1]))
    return train_model(model, traj, streams, progress)
