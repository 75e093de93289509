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

The module reads top to bottom: action encoding → configs → networks → model → training → evaluation →
checkpoints. ``dbsope.ope.feedforward`` reuses everything here for the feed-forward (no latent) ablation.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from torch import nn

from dbsope.config import quiet
from dbsope.data import Trajectories
from dbsope.io import atomic_write_bytes
from dbsope.policy import ActionKind, Policy, project_scores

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
    def one_hot(n_actions: int) -> "ActionEncoding":
        return ActionEncoding("one_hot", n_actions)

    @staticmethod
    def top_k(k: int, dim: int) -> "ActionEncoding":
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


# ============================================================================================ 2. configs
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
        _check_training_fields(self)
        if self.latent_dim < 1:
            raise ValueError(f"latent_dim must be >= 1, got {self.latent_dim}")
        if self.kappa < 0:
            raise ValueError(f"kappa must be >= 0, got {self.kappa}")


TRAINING_PROFILES: dict[str, dict[str, Any]] = {
    "smoke": {"n_steps": 300, "batch_size": 128, "eval_every": 50},
    "paper": {"n_steps": 80_000, "batch_size": 256, "eval_every": 500},
}
"""Training sizes per run profile, for ``dbsope.config.resolve(DLMDPConfig, TRAINING_PROFILES, profile,
overrides={"action": {"kind": "top_k", "dim": 200, "k": 90}})`` (also valid for ``FeedForwardConfig``)."""


def _check_training_fields(cfg: Any) -> None:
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


@dataclass(frozen=True)
class RolloutConfig:
    """Policy evaluation in a learned model (eqs. 16–17; paper §5.1: 50 episodes per target).

    ``horizon=None`` applies the truncation rule of mdp.md §6 (``truncation_horizon``) with ``reward_bound``
    (``None``: the largest |r| in the model's training data) and ``tolerance``. ``sample_reward=False`` uses the
    decoder's mean reward instead of a sample (lower variance; the paper samples).
    """

    n_episodes: int = 50
    horizon: int | None = None
    tolerance: float = 1e-4
    reward_bound: float | None = None
    sample_reward: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_episodes < 2:
            raise ValueError(f"n_episodes must be >= 2 (for a standard error), got {self.n_episodes}")
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"horizon must be None or >= 1, got {self.horizon}")
        if self.tolerance <= 0:
            raise ValueError(f"tolerance must be > 0, got {self.tolerance}")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain-type dict of a config (for checkpoints and sidecars); inverse: ``config_from_dict``."""
    return dataclasses.asdict(cfg)


def config_from_dict(cls: type, values: dict[str, Any]) -> Any:
    values = dict(values)
    values["action"] = ActionEncoding(**values["action"])
    values["hidden_units"] = tuple(values["hidden_units"])
    return cls(**values)


# ============================================================================================ 3. networks
def _linear(n_in: int, n_out: int, generator: torch.Generator) -> nn.Linear:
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
            layers += [_linear(width, h, generator), nn.ReLU()]
            width = h
        layers.append(_linear(width, 2 * n_out, generator))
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
class LearnedMDP(nn.Module):
    """A learned simulator p̂(s', r | s, u) over flattened, standardised states: the part every model shares.

    Subclasses define ``noise_dim`` (standard-normal draws per transition), ``loss_terms`` (training objective) and
    ``transition`` (one reparameterised step, given its noise). Targets y = [s_{j+1}, r_j] are standardised.
    """

    model_name: ClassVar[str]
    noise_dim: int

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

    def loss_terms(self, s: torch.Tensor, u: torch.Tensor, y: torch.Tensor, noise: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-transition ``kl`` and ``nll`` (standardised inputs s, u and target y; ``noise`` of width noise_dim)."""
        raise NotImplementedError

    def transition(self, s: torch.Tensor, u: torch.Tensor, noise: torch.Tensor, sample_reward: bool) -> torch.Tensor:
        """A sample of the standardised y = [s_{j+1}, r_j] given standardised s, u and standard-normal ``noise``."""
        raise NotImplementedError

    @torch.no_grad()
    def step(self, states: np.ndarray, u_enc: np.ndarray, noise: torch.Tensor, sample_reward: bool = True
             ) -> tuple[np.ndarray, np.ndarray]:
        """One simulated step on raw arrays: states (B, *state_shape), encoded actions (B, dim) → (s', r)."""
        s = self.state_norm(torch.as_tensor(states.reshape(len(states), -1), dtype=torch.float32))
        u = self.action_norm(torch.as_tensor(u_enc, dtype=torch.float32))
        y = self.target_norm.inverse(self.transition(s, u, noise, sample_reward)).numpy()
        return y[:, :-1].reshape(len(states), *self.state_shape), y[:, -1].astype(np.float64)

    def architecture(self) -> dict[str, Any]:
        """A JSON-able description of the blocks, their sizes and distributions (drawn by the Fig. 8 notebook)."""
        raise NotImplementedError


class DLMDP(LearnedMDP):
    """The DL-MDP of §4.1 / Fig. 8: encoder q_φ(z|s) (eq. 22), decoder p_ψ(s', r | z, u) (eq. 23), prior N(0, I)."""

    model_name = "dlmdp"

    def __init__(self, config: DLMDPConfig, state_shape: tuple[int, ...], generator: torch.Generator):
        super().__init__(config, state_shape)
        d = config.latent_dim
        self.latent_dim = d
        self.noise_dim = d + self.state_dim + 1
        self.encoder = GaussianMLP(self.state_dim, config.hidden_units, d, config.min_std, generator)
        self.decoder = GaussianMLP(d + self.action.dim, config.hidden_units, self.state_dim + 1, config.min_std,
                                   generator)

    def loss_terms(self, s: torch.Tensor, u: torch.Tensor, y: torch.Tensor, noise: torch.Tensor) -> dict[str, torch.Tensor]:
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
        eps = noise[:, self.latent_dim:]
        if not sample_reward:
            eps = torch.cat([eps[:, :-1], torch.zeros_like(eps[:, -1:])], dim=-1)
        return mu_y + sd_y * eps

    def architecture(self) -> dict[str, Any]:
        d, S, A = self.latent_dim, self.state_dim, self.action.dim
        return {
            "model": self.model_name,
            "blocks": [
                {"name": "prior", "symbol": "p(z_j)", "distribution": f"N(0, I_{d})", "inputs": [], "output": "z_j",
                 "layers": []},
                {"name": "encoder", "symbol": "q_φ(z_j | s_j)", "distribution": f"N(μ_φ, diag σ_φ²), dim {d}",
                 "inputs": [f"s_j ({S})"], "output": "z_j", "layers": _layer_sizes(self.encoder)},
                {"name": "decoder", "symbol": "p_ψ(s_{j+1}, r_j | z_j, u_j)",
                 "distribution": f"N(μ_ψ, diag σ_ψ²), dim {S + 1}", "inputs": [f"z_j ({d})", f"u_j ({A})"],
                 "output": "s_{j+1}, r_j", "layers": _layer_sizes(self.decoder)},
            ],
            "action_encoding": dataclasses.asdict(self.action),
            "state_shape": list(self.state_shape),
            "n_parameters": int(sum(p.numel() for p in self.parameters())),
        }


def _layer_sizes(net: GaussianMLP) -> list[int]:
    """[input, hidden..., 2·output] widths of a GaussianMLP (the last layer emits μ and σ)."""
    return [net.n_in, *net.hidden_units, 2 * net.n_out]


# ============================================================================================ 5. training
@dataclass(frozen=True)
class TrainingHistory:
    """Loss terms per evaluation point, all per transition in standardised units.

    Row 0 is step 0 (the untrained model; its ``train_*`` are NaN). ``train_*`` are means over the steps since the
    previous point (``train_loss = κ·train_kl + train_nll``). On the held-out episodes, with noise fixed for the
    whole run: ``heldout_elbo = −(heldout_kl + heldout_nll)`` (κ = 1) and ``heldout_objective =
    −(κ·heldout_kl + heldout_nll)`` (eq. 21, the model-selection criterion; equal to the ELBO for κ = 1).
    """

    step: np.ndarray
    train_loss: np.ndarray
    train_kl: np.ndarray
    train_nll: np.ndarray
    heldout_elbo: np.ndarray
    heldout_kl: np.ndarray
    heldout_nll: np.ndarray
    heldout_objective: np.ndarray

    def to_dict(self) -> dict[str, list[float]]:
        return {f.name: getattr(self, f.name).tolist() for f in dataclasses.fields(self)}

    @staticmethod
    def from_dict(values: dict[str, list[float]]) -> "TrainingHistory":
        return TrainingHistory(**{k: np.asarray(v) for k, v in values.items()})


@dataclass(frozen=True)
class FitResult:
    """A trained model (its parameters are those of ``best_step``), its history and the episode split."""

    model: LearnedMDP
    history: TrainingHistory
    best_step: int
    train_episodes: np.ndarray
    heldout_episodes: np.ndarray


def transitions(traj: Trajectories, action: ActionEncoding) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flattened (s_j, enc(u_j), [s_{j+1}, r_j]) arrays of a Trajectories (eq. 18), in episode-major order."""
    if traj.kind != action.policy_kind:
        raise ValueError(f"trajectories of kind {traj.kind!r} need an ActionEncoding for {traj.kind!r} actions; "
                         f"got kind={action.kind!r} (for {action.policy_kind!r})")
    n = traj.n_transitions
    s = traj.states.reshape(n, -1).astype(np.float32)
    u = action.encode(traj.executed_actions).reshape(n, action.dim)
    y = np.concatenate([traj.next_states.reshape(n, -1), traj.rewards.reshape(n, 1)], axis=1).astype(np.float32)
    return s, u, y


def seeded_streams(seed: int, n: int) -> list[np.random.SeedSequence]:
    """``n`` independent child streams of one integer seed (architecture.md §Conventions)."""
    return np.random.SeedSequence(seed).spawn(n)


def torch_generator(stream: np.random.SeedSequence) -> torch.Generator:
    return torch.Generator().manual_seed(int(stream.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)))


def split_episodes(n_episodes: int, heldout_fraction: float, stream: np.random.SeedSequence
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of episode indices into (train, held-out); at least one episode on each side."""
    if n_episodes < 2:
        raise ValueError(f"training needs at least 2 episodes (one held out), got {n_episodes}")
    n_held = min(n_episodes - 1, max(1, round(heldout_fraction * n_episodes)))
    perm = np.random.default_rng(stream).permutation(n_episodes)
    return np.sort(perm[n_held:]), np.sort(perm[:n_held])


def train_model(model: LearnedMDP, traj: Trajectories, streams: list[np.random.SeedSequence],
                progress: bool | None = None, on_eval: Callable[[int, LearnedMDP], None] | None = None) -> FitResult:
    """Adam on the per-transition loss κ·KL + NLL (negative eq. 21) with held-out model selection.

    ``streams``: [split, init (already used to build ``model``), minibatches+noise, held-out noise]. Deterministic
    given the streams (CPU). ``progress=None`` shows a tqdm bar unless ``DBSOPE_QUIET`` is set. ``on_eval(step,
    model)`` is called at every held-out evaluation (diagnostics only; it must not change the model or its RNGs).
    """
    cfg = model.config
    kappa = float(getattr(cfg, "kappa", 0.0))
    train_ep, held_ep = split_episodes(traj.n_episodes, cfg.heldout_fraction, streams[0])
    s_tr, u_tr, y_tr = transitions(traj.select(train_ep), cfg.action)
    s_ho, u_ho, y_ho = transitions(traj.select(held_ep), cfg.action)
    model.fit_normalisers(s_tr, u_tr, y_tr)

    def standardised(s: np.ndarray, u: np.ndarray, y: np.ndarray) -> tuple[torch.Tensor, ...]:
        with torch.no_grad():
            return (model.state_norm(torch.as_tensor(s)), model.action_norm(torch.as_tensor(u)),
                    model.target_norm(torch.as_tensor(y)))

    S_tr, U_tr, Y_tr = standardised(s_tr, u_tr, y_tr)
    S_ho, U_ho, Y_ho = standardised(s_ho, u_ho, y_ho)
    gen = torch_generator(streams[2])
    noise_ho = torch.randn(len(S_ho), model.noise_dim, generator=torch_generator(streams[3]))
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)

    def heldout() -> tuple[float, float]:
        with torch.no_grad():
            held = model.loss_terms(S_ho, U_ho, Y_ho, noise_ho)
        return float(held["kl"].mean()), float(held["nll"].mean())

    h_kl, h_nll = heldout()  # step 0: the untrained model, the reference for "held-out ELBO improves"
    rows: list[tuple[float, ...]] = [(0, math.nan, math.nan, math.nan, -(h_kl + h_nll), h_kl, h_nll,
                                      -(kappa * h_kl + h_nll))]
    best_objective, best_step, best_state = -(kappa * h_kl + h_nll), 0, copy.deepcopy(model.state_dict())
    running = torch.zeros(3)
    n_running = 0
    bar = _progress_bar(cfg.n_steps, progress, desc=f"train {model.model_name}")
    for step in range(1, cfg.n_steps + 1):
        idx = torch.randint(len(S_tr), (cfg.batch_size,), generator=gen)
        noise = torch.randn(cfg.batch_size, model.noise_dim, generator=gen)
        terms = model.loss_terms(S_tr[idx], U_tr[idx], Y_tr[idx], noise)
        kl, nll = terms["kl"].mean(), terms["nll"].mean()
        loss = kappa * kl + nll
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        running += torch.stack([loss.detach(), kl.detach(), nll.detach()])
        n_running += 1
        if step % cfg.eval_every == 0 or step == cfg.n_steps:
            h_kl, h_nll = heldout()
            tr_loss, tr_kl, tr_nll = (running / n_running).tolist()
            objective = -(kappa * h_kl + h_nll)
            rows.append((step, tr_loss, tr_kl, tr_nll, -(h_kl + h_nll), h_kl, h_nll, objective))
            if on_eval is not None:
                on_eval(step, model)
            running.zero_()
            n_running = 0
            if objective > best_objective:
                best_objective, best_step, best_state = objective, step, copy.deepcopy(model.state_dict())
            bar.set_postfix(loss=f"{tr_loss:.3f}", kl=f"{tr_kl:.3f}", heldout_elbo=f"{-(h_kl + h_nll):.3f}")
            if cfg.patience is not None and (step - best_step) >= cfg.patience * cfg.eval_every:
                break
        bar.update(1)
    bar.close()
    model.load_state_dict(best_state)
    model.eval()
    cols = np.asarray(rows, dtype=np.float64).T
    history = TrainingHistory(cols[0].astype(np.int64), *cols[1:])
    return FitResult(model, history, best_step, train_ep, held_ep)


def fit_dlmdp(traj: Trajectories, config: DLMDPConfig, progress: bool | None = None) -> FitResult:
    """Train a DL-MDP on logged trajectories (§4.1): seeded split, init, minibatches and noise from ``config.seed``."""
    streams = seeded_streams(config.seed, 4)
    model = DLMDP(config, traj.state_shape, torch_generator(streams[1]))
    return train_model(model, traj, streams, progress)


def _progress_bar(total: int, progress: bool | None, desc: str) -> Any:
    from tqdm.auto import tqdm

    disable = quiet() if progress is None else not progress
    return tqdm(total=total, desc=desc, disable=disable, mininterval=1.0)


# ============================================================================================ 6. evaluation
def truncation_horizon(gamma: float, reward_bound: float, tolerance: float = 1e-4) -> int:
    """Smallest T ≥ 1 with γ^T · max|r| / (1 − γ) ≤ tolerance: the tail bound of mdp.md §6 (γ = 0.5, |r| ≤ 1 → 15)."""
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1) for a truncation horizon, got {gamma}; pass an explicit horizon")
    if reward_bound < 0 or tolerance <= 0:
        raise ValueError(f"reward_bound must be >= 0 and tolerance > 0, got {reward_bound}, {tolerance}")
    if gamma == 0.0 or reward_bound <= tolerance * (1.0 - gamma):
        return 1
    horizon = max(1, math.ceil(math.log(tolerance * (1.0 - gamma) / reward_bound) / math.log(gamma)))
    while gamma**horizon * reward_bound / (1.0 - gamma) > tolerance:  # guard against rounding in the logs
        horizon += 1
    return horizon


@dataclass(frozen=True)
class ValueEstimate:
    """Model-based value estimate of one target: mean discounted return and its Monte-Carlo standard error."""

    value: float
    stderr: float
    returns: np.ndarray
    horizon: int


@dataclass(frozen=True)
class Rollouts:
    """Simulated episodes in a learned model, per target k: states (K, n, H+1, *S), policy actions (K, n, H) or
    (K, n, H, D), executed actions (the model's encoding, (K, n, H, dim)), the targets' log-probabilities (K, n, H)
    and rewards (K, n, H)."""

    states: np.ndarray
    actions: np.ndarray
    executed: np.ndarray
    log_probs: np.ndarray
    rewards: np.ndarray
    gamma: float
    kind: ActionKind

    @property
    def returns(self) -> np.ndarray:
        """Σ_j γ^j r_j per target and episode, shape (K, n)."""
        return self.rewards @ (self.gamma ** np.arange(self.rewards.shape[-1]))

    def to_trajectories(self, target: int) -> Trajectories:
        """Target ``target``'s simulated episodes as logged data (ope.md §1: DL-MDP rollouts are a data source);
        ``behavior_logp`` is that target's log-probability, ``seeds`` the episode index."""
        n = self.states.shape[1]
        actions = self.actions[target]
        return Trajectories(
            states=self.states[target, :, :-1], actions=actions if self.kind == "scores" else actions.astype(np.int64),
            rewards=self.rewards[target], next_states=self.states[target, :, 1:],
            behavior_logp=self.log_probs[target], policy_ids=np.full(n, target, dtype=np.int64),
            seeds=np.arange(n, dtype=np.int64), gamma=self.gamma, kind=self.kind,
            env_actions=self.executed[target].astype(np.int8) if self.kind == "scores" else None,
            meta={"source": "learned_mdp_rollout"},
        )


def rollout(model: LearnedMDP, policies: Sequence[Policy], initial_states: np.ndarray, gamma: float,
            config: RolloutConfig = RolloutConfig()) -> Rollouts:
    """Interact with the learned model via eqs. 16–17, batched over episodes and targets.

    The same ``n_episodes`` initial states (drawn with replacement from ``initial_states``) and the same noise
    streams are used for every target (common random numbers), so each target's result does not depend on which
    other targets share the batch. Only the policy calls loop over targets; the model step is one batched call.
    """
    if not policies:
        raise ValueError("policies must hold at least one policy")
    for i, pi in enumerate(policies):
        if pi.kind != model.action.policy_kind:
            raise ValueError(f"policies[{i}].kind is {pi.kind!r}; this model takes {model.action.policy_kind!r} actions")
    initial_states = np.asarray(initial_states, dtype=np.float32)
    if initial_states.shape[1:] != model.state_shape:
        raise ValueError(f"initial_states must have shape (n, *{model.state_shape}), got {initial_states.shape}")
    bound = float(model.reward_bound) if config.reward_bound is None else config.reward_bound
    horizon = config.horizon or truncation_horizon(gamma, bound, config.tolerance)
    K, n = len(policies), config.n_episodes
    s0_stream, policy_stream, noise_stream = seeded_streams(config.seed, 3)
    start = np.random.default_rng(s0_stream).integers(0, len(initial_states), size=n)
    policy_rngs = [np.random.default_rng(policy_stream) for _ in range(K)]
    noise_gens = [torch_generator(noise_stream) for _ in range(K)]

    kind = model.action.policy_kind
    action_shape = () if kind == "discrete" else (model.action.dim,)
    states = np.empty((K, n, horizon + 1, *model.state_shape), dtype=np.float32)
    actions = np.empty((K, n, horizon, *action_shape), dtype=np.int64 if kind == "discrete" else np.float32)
    executed = np.empty((K, n, horizon, model.action.dim), dtype=np.float32)
    log_probs = np.empty((K, n, horizon), dtype=np.float64)
    rewards = np.empty((K, n, horizon), dtype=np.float64)
    states[:, :, 0] = initial_states[start]
    for j in range(horizon):
        current = states[:, :, j]
        for k, pi in enumerate(policies):
            actions[k, :, j], log_probs[k, :, j] = pi.act(current[k], policy_rngs[k])
            executed[k, :, j] = model.action.encode(actions[k, :, j])
        noise = torch.cat([torch.randn(n, model.noise_dim, generator=g) for g in noise_gens])
        nxt, r = model.step(current.reshape(K * n, *model.state_shape), executed[:, :, j].reshape(K * n, -1), noise,
                            config.sample_reward)
        states[:, :, j + 1] = nxt.reshape(K, n, *model.state_shape)
        rewards[:, :, j] = r.reshape(K, n)
    return Rollouts(states, actions, executed, log_probs, rewards, float(gamma), kind)


def evaluate_policies(model: LearnedMDP, policies: Sequence[Policy], traj: Trajectories,
                      config: RolloutConfig = RolloutConfig()) -> list[ValueEstimate]:
    """Model-based OPE (§4.1): estimate every target's expected return J(π) (eq. 6) from ``traj``'s initial states."""
    ro = rollout(model, policies, traj.states[:, 0], traj.gamma, config)
    returns = ro.returns
    n = returns.shape[1]
    return [ValueEstimate(float(g.mean()), float(g.std(ddof=1) / math.sqrt(n)), g, ro.rewards.shape[-1])
            for g in returns]


# ============================================================================================ 7. checkpoints
CHECKPOINT_FORMAT = "dbsope.learned_mdp/1"


def save_checkpoint(result: FitResult, path: str | Path) -> Path:
    """Atomically write the model's state_dict, config, state shape, history and split (plain types only)."""
    m = result.model
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": m.model_name,
        "config": config_to_dict(m.config),
        "state_shape": list(m.state_shape),
        "state_dict": m.state_dict(),
        "history": result.history.to_dict(),
        "best_step": int(result.best_step),
        "train_episodes": torch.as_tensor(result.train_episodes),
        "heldout_episodes": torch.as_tensor(result.heldout_episodes),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_checkpoint(path: str | Path) -> FitResult:
    """Load a checkpoint written by ``save_checkpoint`` with ``torch.load(weights_only=True)`` (no pickles)."""
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: format {payload.get('format')!r} is not {CHECKPOINT_FORMAT!r}")
    model = build_model(payload["model"], payload["config"], tuple(payload["state_shape"]))
    model.load_state_dict(payload["state_dict"])
    model.eval()
    return FitResult(model, TrainingHistory.from_dict(payload["history"]), int(payload["best_step"]),
                     payload["train_episodes"].numpy(), payload["heldout_episodes"].numpy())


def build_model(name: str, config: dict[str, Any], state_shape: tuple[int, ...]) -> LearnedMDP:
    """An untrained model of kind ``name`` ('dlmdp' or 'feedforward') from a config dict (weights to be loaded)."""
    generator = torch.Generator().manual_seed(0)
    if name == DLMDP.model_name:
        return DLMDP(config_from_dict(DLMDPConfig, config), state_shape, generator)
    if name == "feedforward":
        from dbsope.ope.feedforward import FeedForwardConfig, FeedForwardMDP

        return FeedForwardMDP(config_from_dict(FeedForwardConfig, config), state_shape, generator)
    raise ValueError(f"model must be 'dlmdp' or 'feedforward', got {name!r}")
