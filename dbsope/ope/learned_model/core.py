"""The parts every learned simulator for OPE shares (Gao et al., ICCPS 2022, §4.1; ope.md §2): the action encoding,
the shared training fields and profiles, the Gaussian MLP blocks of eqs. 22–23, the standardisers and the
``LearnedMDP`` base class with its registry of model kinds (for checkpoints).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from torch import nn

from dbsope.policy import ActionKind, project_scores

_LOG_2PI = math.log(2.0 * math.pi)


# ============================================================================================ 1. action encoding
@dataclass(frozen=True)
class ActionEncoding:
    """How an executed action u_j becomes the decoder input (one rule for logged data and for policy rollouts).

    - ``kind="one_hot"``: discrete actions (frequency control: ``dim = 13``); index a ↦ e_a ∈ {0,1}^dim.
    - ``kind="top_k"``: pattern control (``dim = 200``, ``k = 90``); a score vector ↦ ``project_scores(scores, k)``,
      the binary slot vector the environment executes (mdp.md §3). A logged binary vector with k ones is mapped to
      itself, so ``Trajectories.executed_actions`` and raw policy scores are encoded identically.
    """

    kind: Literal["one_hot", "top_k"]
    dim: int
    k: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("one_hot", "top_k"):
            raise ValueError(f"ActionEncoding.kind must be 'one_hot' or 'top_k', got {self.kind!r}")
        if not isinstance(self.dim, int) or self.dim < 1:
            raise ValueError(f"ActionEncoding.dim must be a positive int, got {self.dim!r}")
        if self.kind == "top_k" and not 0 < self.k <= self.dim:
            raise ValueError(f"ActionEncoding.k must be in [1, dim={self.dim}] for top_k, got {self.k!r}")
        if self.kind == "one_hot" and self.k != 0:
            raise ValueError(f"ActionEncoding.k must be 0 for one_hot, got {self.k!r}")

    @staticmethod
    def one_hot(n_actions: int) -> ActionEncoding:
        return ActionEncoding("one_hot", n_actions)

    @staticmethod
    def top_k(k: int, dim: int) -> ActionEncoding:
        return ActionEncoding("top_k", dim, k)

    @property
    def policy_kind(self) -> ActionKind:
        """The ``dbsope.policy`` kind whose actions this encoding accepts."""
        return "discrete" if self.kind == "one_hot" else "scores"

    def encode(self, actions: np.ndarray) -> np.ndarray:
        """float32 encoding of shape (..., dim): indices of shape (...) for one_hot, vectors (..., dim) for top_k."""
        actions = np.asarray(actions)
        if self.kind == "one_hot":
            if not np.issubdtype(actions.dtype, np.integer):
                raise ValueError(f"one_hot actions must be integer indices, got dtype {actions.dtype}")
            if actions.size and (actions.min() < 0 or actions.max() >= self.dim):
                raise ValueError(f"one_hot actions must lie in [0, {self.dim}), got [{actions.min()}, {actions.max()}]")
            return np.eye(self.dim, dtype=np.float32)[actions]
        if actions.shape[-1:] != (self.dim,):
            raise ValueError(f"top_k actions must have last dimension {self.dim}, got shape {actions.shape}")
        return project_scores(actions, self.k).astype(np.float32)


# ============================================================================================ 2. shared configs
TRAINING_PROFILES: dict[str, dict[str, Any]] = {
    "smoke": {"n_steps": 300, "batch_size": 128, "eval_every": 50},
    "paper": {"n_steps": 80_000, "batch_size": 256, "eval_every": 500},
}
"""Training sizes per run profile, for ``dbsope.config.resolve(DLMDPConfig, TRAINING_PROFILES, profile,
overrides={"action": {"kind": "top_k", "dim": 200, "k": 90}})`` (also valid for ``FeedForwardConfig``)."""


def check_training_fields(cfg: Any) -> None:
    """Validate the training fields shared by ``DLMDPConfig`` and ``FeedForwardConfig`` (names the bad field)."""
    if not isinstance(cfg.action, ActionEncoding):
        raise TypeError(f"action must be an ActionEncoding, got {type(cfg.action).__name__}")
    if not cfg.hidden_units or any(h < 1 for h in cfg.hidden_units):
        raise ValueError(f"hidden_units must be a non-empty tuple of positive ints, got {cfg.hidden_units}")
    for name in ("n_steps", "batch_size", "eval_every"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if not 0.0 < cfg.heldout_fraction < 1.0:
        raise ValueError(f"heldout_fraction must be in (0, 1), got {cfg.heldout_fraction}")
    if cfg.learning_rate <= 0 or cfg.min_std <= 0:
        raise ValueError(f"learning_rate and min_std must be > 0, got {cfg.learning_rate}, {cfg.min_std}")
    if cfg.patience is not None and cfg.patience < 1:
        raise ValueError(f"patience must be None (no early stopping) or >= 1 evaluations, got {cfg.patience}")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain-type dict of a config (for checkpoints and sidecars); inverse: ``config_from_dict``."""
    return dataclasses.asdict(cfg)


def config_from_dict(cls: type, values: dict[str, Any]) -> Any:
    """The config of class ``cls`` from ``config_to_dict``'s output (nested action encoding, tuple hidden units)."""
    values = dict(values)
    values["action"] = ActionEncoding(**values["action"])
    values["hidden_units"] = tuple(values["hidden_units"])
    return cls(**values)


# ============================================================================================ 3. networks
def seeded_linear(n_in: int, n_out: int, generator: torch.Generator) -> nn.Linear:
    """nn.Linear with PyTorch's default initialisation drawn from ``generator`` (global RNG untouched)."""
    layer = torch.nn.utils.skip_init(nn.Linear, n_in, n_out)
    nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=generator)
    bound = 1.0 / math.sqrt(n_in)
    with torch.no_grad():
        layer.bias.uniform_(-bound, bound, generator=generator)
    return layer


class GaussianMLP(nn.Module):
    """x ↦ N(μ(x), diag σ²(x)): an MLP with ReLU hidden layers and a (μ, σ) head, σ = min_std + softplus(·)."""

    def __init__(self, n_in: int, hidden_units: Sequence[int], n_out: int, min_std: float, generator: torch.Generator):
        super().__init__()
        self.n_in, self.hidden_units, self.n_out, self.min_std = n_in, tuple(hidden_units), n_out, min_std
        layers: list[nn.Module] = []
        width = n_in
        for h in hidden_units:
            layers += [seeded_linear(width, h, generator), nn.ReLU()]
            width = h
        layers.append(seeded_linear(width, 2 * n_out, generator))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, raw = self.net(x).chunk(2, dim=-1)
        return mean, self.min_std + nn.functional.softplus(raw)


class Standardizer(nn.Module):
    """x ↦ (x − mean)/std with training-split statistics (a std below 1e-6, e.g. a constant column, becomes 1)."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, x: np.ndarray) -> None:
        std = x.std(axis=0)
        self.mean.copy_(torch.as_tensor(x.mean(axis=0), dtype=torch.float32))
        self.std.copy_(torch.as_tensor(np.where(std < 1e-6, 1.0, std), dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


def gaussian_nll(y: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """−log N(y; mean, diag std²), summed over the last dimension."""
    return (0.5 * ((y - mean) / std) ** 2 + torch.log(std) + 0.5 * _LOG_2PI).sum(-1)


def kl_to_standard_normal(mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, diag std²) ‖ N(0, I)), summed over the last dimension (closed form)."""
    return 0.5 * (mean**2 + std**2 - 1.0 - 2.0 * torch.log(std)).sum(-1)


# ============================================================================================ 4. the model
MODEL_KINDS: dict[str, type[LearnedMDP]] = {}
"""``model_name`` → subclass of every ``LearnedMDP`` defined so far (filled by ``LearnedMDP.__init_subclass__``)."""


class LearnedMDP(nn.Module):
    """A learned simulator p̂(s', r | s, u) over flattened, standardised states: the part every model shares.

    Subclasses define ``model_name`` and ``config_class`` (they are registered in ``MODEL_KINDS`` under that name),
    ``noise_dim`` (standard-normal draws per transition), ``loss_terms`` (training objective) and ``transition``
    (one reparameterised step, given its noise), and take ``(config, state_shape, generator)``. Targets
    y = [s_{j+1}, r_j] are standardised.
    """

    model_name: ClassVar[str]
    config_class: ClassVar[type]
    noise_dim: int

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "model_name" in cls.__dict__:
            MODEL_KINDS[cls.model_name] = cls

    def __init__(self, config: Any, state_shape: tuple[int, ...]):
        super().__init__()
        self.config = config
        self.action: ActionEncoding = config.action
        self.state_shape = tuple(int(n) for n in state_shape)
        self.state_dim = int(np.prod(self.state_shape))
        self.state_norm = Standardizer(self.state_dim)
        self.action_norm = Standardizer(self.action.dim)
        self.target_norm = Standardizer(self.state_dim + 1)
        self.register_buffer("reward_bound", torch.ones(()))

    def fit_normalisers(self, states: np.ndarray, actions: np.ndarray, targets: np.ndarray) -> None:
        self.state_norm.fit(states)
        self.action_norm.fit(actions)
        self.target_norm.fit(targets)
        self.reward_bound.fill_(float(np.abs(targets[:, -1]).max()))

    def loss_terms(
        self, s: torch.Tensor, u: torch.Tensor, y: torch.Tensor, noise: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Per-transition ``kl`` and ``nll`` (standardised inputs s, u and target y; ``noise`` of width noise_dim)."""
        raise NotImplementedError

    def transition(self, s: torch.Tensor, u: torch.Tensor, noise: torch.Tensor, sample_reward: bool) -> torch.Tensor:
        """A sample of the standardised y = [s_{j+1}, r_j] given standardised s, u and standard-normal ``noise``."""
        raise NotImplementedError

    @torch.no_grad()
    def step(
        self, states: np.ndarray, u_enc: np.ndarray, noise: torch.Tensor, sample_reward: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """One simulated step on raw arrays: states (B, *state_shape), encoded actions (B, dim) → (s', r)."""
        s = self.state_norm(torch.as_tensor(states.reshape(len(states), -1), dtype=torch.float32))
        u = self.action_norm(torch.as_tensor(u_enc, dtype=torch.float32))
        y = self.target_norm.inverse(self.transition(s, u, noise, sample_reward)).numpy()
        return y[:, :-1].reshape(len(states), *self.state_shape), y[:, -1].astype(np.float64)

    def architecture(self) -> dict[str, Any]:
        """A JSON-able description of the blocks, their sizes and distributions (drawn by the Fig. 8 notebook)."""
        raise NotImplementedError


def layer_sizes(net: GaussianMLP) -> list[int]:
    """[input, hidden..., 2·output] widths of a GaussianMLP (the last layer emits μ and σ)."""
    return [net.n_in, *net.hidden_units, 2 * net.n_out]
