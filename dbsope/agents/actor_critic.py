"""Actor-critic pattern controller (paper §3.1, eqs. 9-11; mdp.md §3, §5), CleanRL style: read top to bottom.

The actor π_θu maps a state s ∈ R^{2×20} (paper eq. 1) to slot scores a ∈ [0,1]^200; the environment executes the
top-90 slots (``dbsope.policy.project_scores``). The critic Q_θc(s, a) scores a state and a score vector.

- Exploration (the behaviour β of eq. 9, mdp.md §5): a = π_θu(s) + N(0, σ²I), σ = 0.1, before the top-k; the
  noisy score vector is the logged action and its Gaussian log-density the propensity. Targets are the same
  Gaussian-smoothed actor (``ScoresPolicy``), so ground truth and every estimator evaluate one policy.
- Critic, eq. (11): minimise (r + γ Q'(s', π'(s')) − Q(s, a))² over replayed transitions, Q' and π' the
  Polyak-averaged target networks (DDPG, Lillicrap et al. 2016, ref. [29] of the paper).
- Actor, eqs. (9)-(10): ascend J = E_s[Q(s, π_θu(s))], the gradient flowing from the critic through the scores.
  The critic sees the continuous score vector (the policy action of ``dbsope.policy``), not its top-k projection,
  so the actor gradient exists; the projection is part of the environment.
- Learning rates: the four (α_u, α_c) pairs of §5.1.1 are ``CONFIGS``; Adam optimisers.

States are scaled by the reward thresholds (e / ξ_e, β / ξ_β; ``state_scale``) so both rows are O(1).
Randomness: a ``torch.Generator`` seeded from the run's SeedSequence (initial weights, minibatch draws) and the
numpy ``Generator`` passed to ``act``; no global RNG state is touched.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from dbsope.agents.optim_steps import clip_grad_norm, foreach_step, polyak_params
from dbsope.policy import ActionKind, RowDraw

# ---------------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class ActorCriticConfig:
    """Every hyperparameter of the pattern controller (paper §3.1, §5.1.1; unstated ones chosen here)."""

    alpha_u: float = 1e-5
    """Actor learning rate α_u of eq. (10)."""
    alpha_c: float = 1e-4
    """Critic learning rate α_c of eq. (11)."""
    sigma: float = 0.1
    """Std of the Gaussian exploration added to the scores (mdp.md §5)."""
    gamma: float = 0.5
    """Discount γ (paper §5.1)."""
    n_slots: int = 200
    """Length of the score vector: one slot per 10 ms of a 2-s window (mdp.md §3)."""
    n_pulses: int = 90
    """Pulses per window (top-k of the scores): the 45 Hz equivalent."""
    state_dim: int = 40
    """Flattened state size 2 × l (l = 20)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor and of the critic's joint trunk."""
    buffer_size: int = 10_000
    """Replay capacity in transitions (50 × 200 holds a whole paper training run)."""
    batch_size: int = 64
    learning_starts: int = 64
    """No update before the buffer holds this many transitions."""
    updates_per_step: int = 1
    """Gradient steps (critic and actor) per environment step of one controller."""
    tau: float = 0.01
    """Polyak rate of the target networks."""
    grad_clip: float = 10.0
    """Max gradient norm per update (0: no clipping)."""

    def __post_init__(self) -> None:
        for name in ("alpha_u", "alpha_c", "tau"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive finite number, got {v}")
        if not 0 <= self.gamma < 1:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if self.sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {self.sigma}")
        if not 0 < self.n_pulses <= self.n_slots:
            raise ValueError(f"n_pulses must be in [1, n_slots={self.n_slots}], got {self.n_pulses}")
        if self.batch_size < 1 or self.buffer_size < self.batch_size or self.learning_starts < self.batch_size:
            raise ValueError(
                "need 1 <= batch_size <= learning_starts and batch_size <= buffer_size, got "
                f"{self.batch_size}, {self.learning_starts}, {self.buffer_size}"
            )
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden must be a non-empty tuple of positive widths, got {self.hidden}")


CONFIGS: dict[str, ActorCriticConfig] = {
    "ac_au5e-5_ac5e-4": ActorCriticConfig(alpha_u=5e-5, alpha_c=5e-4),
    "ac_au1e-5_ac1e-4": ActorCriticConfig(alpha_u=1e-5, alpha_c=1e-4),
    "ac_au5e-6_ac5e-5": ActorCriticConfig(alpha_u=5e-6, alpha_c=5e-5),
    "ac_au1e-6_ac1e-5": ActorCriticConfig(alpha_u=1e-6, alpha_c=1e-5),
}
"""The four (α_u, α_c) pairs of paper §5.1.1, π_1 … π_4 in this order."""


def get_config(name: str) -> ActorCriticConfig:
    """The named config of ``CONFIGS`` (a ValueError listing the names otherwise)."""
    if name not in CONFIGS:
        raise ValueError(f"config_name must be one of {sorted(CONFIGS)}, got {name!r}")
    return CONFIGS[name]


# ---------------------------------------------------------------------------------------------------- networks


def mlp(sizes: list[int], out_act: nn.Module | None = None) -> nn.Sequential:
    """Linear layers with ReLU between them, an optional output activation."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """π_θu: flattened scaled state (state_dim) → scores in [0, 1]^n_slots (sigmoid output)."""

    def __init__(self, cfg: ActorCriticConfig) -> None:
        super().__init__()
        self.net = mlp([cfg.state_dim, *cfg.hidden, cfg.n_slots], nn.Sigmoid())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Critic(nn.Module):
    """Q_θc(s, a): the state and the score vector are embedded separately, then a joint trunk → one value."""

    def __init__(self, cfg: ActorCriticConfig) -> None:
        super().__init__()
        h = cfg.hidden[0]
        self.state_in = nn.Linear(cfg.state_dim, h)
        self.action_in = nn.Linear(cfg.n_slots, h)
        self.trunk = mlp([2 * h, *cfg.hidden[1:], 1])

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        z = torch.cat([torch.relu(self.state_in(x)), torch.relu(self.action_in(a))], dim=-1)
        return self.trunk(z).squeeze(-1)


def init_weights(module: nn.Module, generator: torch.Generator) -> None:
    """PyTorch's default Linear init (Kaiming-uniform weights, fan-in uniform biases), drawn from ``generator``."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            bound = 1.0 / math.sqrt(m.in_features)
            with torch.no_grad():
                m.weight.uniform_(-bound, bound, generator=generator)
                m.bias.uniform_(-bound, bound, generator=generator)


# ---------------------------------------------------------------------------------------------------- replay


class ReplayBuffer:
    """A ring buffer of (s, a, r, s') transitions, arrays in numpy; sampled with a torch Generator."""

    def __init__(self, capacity: int, state_dim: int, action_shape: tuple[int, ...], action_dtype: Any) -> None:
        self.capacity = int(capacity)
        self.states = np.zeros((capacity, state_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, *action_shape), dtype=action_dtype)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.next_states = np.zeros((capacity, state_dim), dtype=np.float32)
        self.size = 0
        self.pos = 0

    def add(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_states: np.ndarray) -> None:
        """Append a batch of transitions in order (oldest overwritten first when full)."""
        n = len(rewards)
        idx = (self.pos + np.arange(n)) % self.capacity
        keep = slice(max(0, n - self.capacity), n)
        idx = idx[keep]
        self.states[idx], self.actions[idx] = states[keep], actions[keep]
        self.rewards[idx], self.next_states[idx] = rewards[keep], next_states[keep]
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
        idx = torch.randint(0, self.size, (batch_size,), generator=generator).numpy()
        return (
            torch.from_numpy(self.states[idx]),
            torch.from_numpy(self.actions[idx]),
            torch.from_numpy(self.rewards[idx]),
            torch.from_numpy(self.next_states[idx]),
        )


def scale_states(states: np.ndarray, state_scale: tuple[float, float]) -> np.ndarray:
    """(B, 2, l) states → (B, 2·l) float32 network inputs: EI row / scale[0], beta row / scale[1]."""
    s = np.asarray(states, dtype=np.float32)
    if s.ndim != 3 or s.shape[1] != 2:
        raise ValueError(f"states must have shape (B, 2, l) (rows: EI, beta), got {s.shape}")
    scale = np.asarray(state_scale, dtype=np.float32).reshape(1, 2, 1)
    return (s / scale).reshape(s.shape[0], -1)


# ---------------------------------------------------------------------------------------------------- policy


def gaussian_log_density(x: np.ndarray, mean: np.ndarray, sigma: float) -> np.ndarray:
    """Σ_i log N(x_i; mean_i, σ²) over the last axis, float64."""
    z = (np.asarray(x, dtype=np.float64) - np.asarray(mean, dtype=np.float64)) / sigma
    d = z.shape[-1]
    return -0.5 * np.sum(z * z, axis=-1) - d * (math.log(sigma) + 0.5 * math.log(2 * math.pi))


class ScoresPolicy:
    """A frozen actor as a ``dbsope.policy`` "scores" policy: a ~ N(π_θu(s), σ²I) (mdp.md §5).

    Behaviour and target forms are the same object (σ = 0.1); ``sigma = 0`` gives the deterministic actor with
    a point density (log-probability 0 at the actor's scores, −inf elsewhere). The actor's forward pass is
    deterministic, so ``log_prob`` of the scores ``act`` returned equals the logged value exactly.
    """

    kind: ActionKind = "scores"

    def __init__(self, actor: Actor, state_scale: tuple[float, float], sigma: float, name: str = "") -> None:
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        self.actor = actor
        self.state_scale = (float(state_scale[0]), float(state_scale[1]))
        self.sigma = float(sigma)
        self.action_dim = int(actor.net[-2].out_features)
        self.name = name

    def __repr__(self) -> str:
        return f"ScoresPolicy({self.name or 'actor'}, sigma={self.sigma:g})"

    def mean_scores(self, states: np.ndarray) -> np.ndarray:
        """π_θu(s): the noiseless scores, (B, n_slots) float64."""
        x = torch.from_numpy(scale_states(states, self.state_scale))
        with torch.no_grad():
            return self.actor(x).numpy().astype(np.float64)

    def distribution_sampler(self, states: np.ndarray) -> RowDraw | None:
        """``act``'s distribution with float32 noise, the mean computed once (``policy.distribution_sampler``)."""
        if type(self).act is not ScoresPolicy.act:
            return None
        mean, sigma = self.mean_scores(states).astype(np.float32), np.float32(self.sigma)

        def draw(rng: np.random.Generator, rows: np.ndarray | None) -> np.ndarray:
            m = mean if rows is None else mean[rows]
            if self.sigma == 0:
                return m.copy()
            z = rng.standard_normal(m.shape, dtype=np.float32)
            z *= sigma
            z += m
            return z

        return draw

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        mean = self.mean_scores(states)
        scores = mean + self.sigma * rng.standard_normal(mean.shape) if self.sigma > 0 else mean
        scores = scores.astype(np.float32)
        return scores, self.log_prob(states, scores)

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        mean = self.mean_scores(states)
        a = np.asarray(actions, dtype=np.float32)
        if a.shape != mean.shape:
            raise ValueError(f"actions must have shape {mean.shape} (B, n_slots), got {a.shape}")
        if self.sigma == 0:
            return np.where(np.all(a == mean.astype(np.float32), axis=1), 0.0, -np.inf)
        return gaussian_log_density(a, mean, self.sigma)


# ---------------------------------------------------------------------------------------------------- agent


class ActorCriticAgent:
    """The learner: actor, critic, their targets, Adam optimisers and the replay buffer (eqs. 9-11)."""

    problem = "pattern"

    def __init__(self, cfg: ActorCriticConfig, state_scale: tuple[float, float], generator: torch.Generator) -> None:
        self.cfg = cfg
        self.state_scale = (float(state_scale[0]), float(state_scale[1]))
        if not all(s > 0 and math.isfinite(s) for s in self.state_scale):
            raise ValueError(f"state_scale must be two positive finite numbers, got {state_scale}")
        self.generator = generator
        self.actor, self.critic = Actor(cfg), Critic(cfg)
        init_weights(self.actor, generator)
        init_weights(self.critic, generator)
        self.actor_target, self.critic_target = Actor(cfg), Critic(cfg)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.alpha_u)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.alpha_c)
        self.buffer = ReplayBuffer(cfg.buffer_size, cfg.state_dim, (cfg.n_slots,), np.float32)
        self.n_updates = 0
        self._params = {
            name: list(getattr(self, name).parameters())
            for name in ("actor", "critic", "actor_target", "critic_target")
        }

    # -- acting
    def policy(self, form: str = "behaviour", exploration: float | None = None) -> ScoresPolicy:
        """The Gaussian-smoothed actor; both forms are σ = cfg.sigma (mdp.md §5), "deterministic" is σ = 0;
        ``exploration``: another σ for the "behaviour" form."""
        if form not in ("behaviour", "target", "deterministic"):
            raise ValueError(f"form must be 'behaviour', 'target' or 'deterministic', got {form!r}")
        if form != "behaviour" and exploration is not None:
            raise ValueError(f"exploration applies to the 'behaviour' form only, got form {form!r}")
        sigma = 0.0 if form == "deterministic" else self.cfg.sigma if exploration is None else exploration
        return ScoresPolicy(self.actor, self.state_scale, sigma)

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Exploratory scores and their log-density (the behaviour of eq. 9)."""
        return self.policy("behaviour").act(states, rng)

    # -- learning
    def observe(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_states: np.ndarray) -> None:
        self.buffer.add(
            scale_states(states, self.state_scale),
            np.asarray(actions, dtype=np.float32),
            np.asarray(rewards, dtype=np.float32),
            scale_states(next_states, self.state_scale),
        )

    def update(self) -> dict[str, float] | None:
        """One critic step (eq. 11), one actor step (eq. 10) and a Polyak target update; None before
        ``learning_starts`` transitions are stored."""
        cfg = self.cfg
        if self.buffer.size < cfg.learning_starts:
            return None
        s, a, r, s2 = self.buffer.sample(cfg.batch_size, self.generator)
        with torch.no_grad():
            y = r + cfg.gamma * self.critic_target(s2, self.actor_target(s2))
        critic_loss = torch.mean((self.critic(s, a) - y) ** 2)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        if cfg.grad_clip > 0:
            clip_grad_norm(self._params["critic"], cfg.grad_clip)
        foreach_step(self.critic_opt)

        for p in self._params["critic"]:  # eq. (10) needs dQ/da only: no critic weight gradients
            p.requires_grad_(False)
        try:
            actor_loss = -self.critic(s, self.actor(s)).mean()
        finally:
            for p in self._params["critic"]:
                p.requires_grad_(True)
        self.actor_opt.zero_grad()
        actor_loss.backward()
        if cfg.grad_clip > 0:
            clip_grad_norm(self._params["actor"], cfg.grad_clip)
        foreach_step(self.actor_opt)
        polyak_params(self._params["actor_target"], self._params["actor"], cfg.tau)
        polyak_params(self._params["critic_target"], self._params["critic"], cfg.tau)
        self.n_updates += 1
        return {"critic_loss": critic_loss.item(), "actor_objective": -actor_loss.item()}

    # -- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything but the replay buffer needed to resume exactly, as tensors and plain values
        (``torch.load(weights_only=True)``). The buffer is rebuilt from the logged episodes (``observe``)."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "generator": self.generator.get_state(),
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.generator.set_state(state["generator"])
        self.n_updates = int(state["n_updates"])

    def weights(self) -> dict[str, Any]:
        """What a frozen policy needs: the actor's weights (the per-episode checkpoint)."""
        return {"actor": self.actor.state_dict()}

    def load_weights(self, weights: dict[str, Any]) -> None:
        self.actor.load_state_dict(weights["actor"])


def make_agent(
    cfg: ActorCriticConfig, state_scale: tuple[float, float], seed_seq: np.random.SeedSequence
) -> ActorCriticAgent:
    """A fresh agent whose weights and minibatch draws come from ``seed_seq`` (a torch Generator seeded from it)."""
    g = torch.Generator().manual_seed(int(seed_seq.generate_state(1, np.uint64)[0] >> np.uint64(1)))
    return ActorCriticAgent(cfg, state_scale, g)


def config_dict(cfg: ActorCriticConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
