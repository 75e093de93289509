"""DQN frequency controller (paper §3.2, eqs. 12-15; mdp.md §3, §5), CleanRL style: read top to bottom.

Q_θq(s, ·) maps a state s ∈ R^{2×20} (paper eq. 1) to the values of the 13 frequencies {0, 15, …, 180} Hz
(eq. 12).

- Policy, eq. (14): π_θq(s) = argmax_u Q_θq(s, u) (ties: the lowest frequency). Behaviour policies are ε-greedy
  with ε = 0.1 (mdp.md §5), targets greedy; both as exact probability tables (``EpsilonGreedyPolicy``).
- Loss, eq. (15): (r + γ max_u' Q'(s', u') − Q(s, u))² over replayed transitions, Q' a Polyak-averaged target
  network (Mnih et al. 2015, ref. [35]); Adam with the learning rate α_q. The four α_q of §5.1.2 are ``CONFIGS``.
- Architecture "same as the critic of §5.1.1" (paper): the state embedding and trunk of
  ``actor_critic.Critic``, with one output per action instead of an action input.

States are scaled by the reward thresholds (e / ξ_e, β / ξ_β) as in ``actor_critic``. Randomness: a seeded
``torch.Generator`` (weights, minibatches) and the numpy ``Generator`` passed to ``act``; no global RNG state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from dbsope.agents.actor_critic import ReplayBuffer, init_weights, mlp, scale_states
from dbsope.agents.optim_steps import clip_grad_norm, foreach_step, polyak_params
from dbsope.policy import ActionKind

# ---------------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class DQNConfig:
    """Every hyperparameter of the frequency controller (paper §3.2, §5.1.2; unstated ones chosen here)."""

    alpha_q: float = 1e-4
    """Learning rate α_q of eq. (15)."""
    epsilon: float = 0.1
    """Exploration of the behaviour policy (mdp.md §5), constant during training."""
    gamma: float = 0.5
    n_actions: int = 13
    """The 13 frequencies of eq. (12)."""
    state_dim: int = 40
    hidden: tuple[int, ...] = (256, 256)
    """The critic's widths (paper: 'architecture same as the critic')."""
    buffer_size: int = 10_000
    batch_size: int = 64
    learning_starts: int = 64
    updates_per_step: int = 1
    tau: float = 0.01
    """Polyak rate of the target network."""
    grad_clip: float = 10.0

    def __post_init__(self) -> None:
        for name in ("alpha_q", "tau"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive finite number, got {v}")
        if not 0 <= self.epsilon <= 1:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon}")
        if not 0 <= self.gamma < 1:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if self.n_actions < 2:
            raise ValueError(f"n_actions must be >= 2, got {self.n_actions}")
        if self.batch_size < 1 or self.buffer_size < self.batch_size or self.learning_starts < self.batch_size:
            raise ValueError(
                "need 1 <= batch_size <= learning_starts and batch_size <= buffer_size, got "
                f"{self.batch_size}, {self.learning_starts}, {self.buffer_size}"
            )
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden must be a non-empty tuple of positive widths, got {self.hidden}")


CONFIGS: dict[str, DQNConfig] = {
    "dqn_aq1e-3": DQNConfig(alpha_q=1e-3),
    "dqn_aq1e-4": DQNConfig(alpha_q=1e-4),
    "dqn_aq5e-5": DQNConfig(alpha_q=5e-5),
    "dqn_aq1e-5": DQNConfig(alpha_q=1e-5),
}
"""The four α_q of paper §5.1.2, π_1 … π_4 in this order."""


def get_config(name: str) -> DQNConfig:
    """The named config of ``CONFIGS`` (a ValueError listing the names otherwise)."""
    if name not in CONFIGS:
        raise ValueError(f"config_name must be one of {sorted(CONFIGS)}, got {name!r}")
    return CONFIGS[name]


# ---------------------------------------------------------------------------------------------------- network


class QNetwork(nn.Module):
    """Q_θq(s, ·): the critic's state embedding (first hidden width) and trunk, one output per frequency."""

    def __init__(self, cfg: DQNConfig) -> None:
        super().__init__()
        self.state_in = nn.Linear(cfg.state_dim, cfg.hidden[0])
        self.trunk = mlp([cfg.hidden[0], *cfg.hidden[1:], cfg.n_actions])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.trunk(torch.relu(self.state_in(x)))


# ---------------------------------------------------------------------------------------------------- policy


class EpsilonGreedyPolicy:
    """A frozen Q-network as a ``dbsope.policy`` discrete policy: greedy (eq. 14) with probability 1 − ε, uniform
    with probability ε, so π(u|s) = ε/n + (1 − ε)·[u = argmax Q(s, ·)] exactly (ε = 0: greedy)."""

    kind: ActionKind = "discrete"

    def __init__(self, q: QNetwork, state_scale: tuple[float, float], epsilon: float, name: str = "") -> None:
        if not 0 <= epsilon <= 1:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        self.q = q
        self.state_scale = (float(state_scale[0]), float(state_scale[1]))
        self.epsilon = float(epsilon)
        self.n_actions = int(q.trunk[-1].out_features)
        self.name = name

    def __repr__(self) -> str:
        return f"EpsilonGreedyPolicy({self.name or 'dqn'}, epsilon={self.epsilon:g})"

    def q_values(self, states: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(scale_states(states, self.state_scale))
        with torch.no_grad():
            return self.q(x).numpy()

    def greedy(self, states: np.ndarray) -> np.ndarray:
        """argmax_u Q(s, u), the lowest index among ties, (B,) int64."""
        return np.argmax(self.q_values(states), axis=1).astype(np.int64)

    def probs(self, states: np.ndarray) -> np.ndarray:
        g = self.greedy(states)
        p = np.full((g.size, self.n_actions), self.epsilon / self.n_actions)
        p[np.arange(g.size), g] += 1.0 - self.epsilon
        return p

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        p = self.probs(states)
        u = rng.random(p.shape[0])
        a = np.minimum((np.cumsum(p, axis=1) < u[:, None]).sum(axis=1), self.n_actions - 1).astype(np.int64)
        return a, np.log(p[np.arange(a.size), a])

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        p = self.probs(states)
        a = np.asarray(actions)
        if a.shape != (p.shape[0],) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"actions must be integer indices of shape ({p.shape[0]},), got {a.dtype} {a.shape}")
        if a.size and (a.min() < 0 or a.max() >= self.n_actions):
            raise ValueError(f"actions must be in [0, {self.n_actions}), got {a.tolist()}")
        with np.errstate(divide="ignore"):
            return np.log(p[np.arange(a.size), a])


# ---------------------------------------------------------------------------------------------------- agent


class DQNAgent:
    """The learner: Q-network, its target, Adam and the replay buffer (eqs. 14-15)."""

    problem = "frequency"

    def __init__(self, cfg: DQNConfig, state_scale: tuple[float, float], generator: torch.Generator) -> None:
        self.cfg = cfg
        self.state_scale = (float(state_scale[0]), float(state_scale[1]))
        if not all(s > 0 and math.isfinite(s) for s in self.state_scale):
            raise ValueError(f"state_scale must be two positive finite numbers, got {state_scale}")
        self.generator = generator
        self.q = QNetwork(cfg)
        init_weights(self.q, generator)
        self.q_target = QNetwork(cfg)
        self.q_target.load_state_dict(self.q.state_dict())
        self.opt = torch.optim.Adam(self.q.parameters(), lr=cfg.alpha_q)
        self.buffer = ReplayBuffer(cfg.buffer_size, cfg.state_dim, (), np.int64)
        self.n_updates = 0
        self._q_params, self._q_target_params = list(self.q.parameters()), list(self.q_target.parameters())

    def policy(self, form: str = "behaviour", exploration: float | None = None) -> EpsilonGreedyPolicy:
        """ε-greedy for "behaviour" (ε = ``exploration``, default cfg.epsilon), greedy for "target" (mdp.md §5)."""
        if form not in ("behaviour", "target"):
            raise ValueError(f"form must be 'behaviour' or 'target', got {form!r}")
        if form == "target" and exploration is not None:
            raise ValueError("exploration applies to the 'behaviour' form only (the target form is greedy)")
        eps = (self.cfg.epsilon if exploration is None else exploration) if form == "behaviour" else 0.0
        return EpsilonGreedyPolicy(self.q, self.state_scale, eps)

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        return self.policy("behaviour").act(states, rng)

    def observe(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_states: np.ndarray) -> None:
        self.buffer.add(
            scale_states(states, self.state_scale),
            np.asarray(actions, dtype=np.int64),
            np.asarray(rewards, dtype=np.float32),
            scale_states(next_states, self.state_scale),
        )

    def update(self) -> dict[str, float] | None:
        """One gradient step of eq. (15) and a Polyak target update; None before ``learning_starts``."""
        cfg = self.cfg
        if self.buffer.size < cfg.learning_starts:
            return None
        s, a, r, s2 = self.buffer.sample(cfg.batch_size, self.generator)
        with torch.no_grad():
            y = r + cfg.gamma * self.q_target(s2).max(dim=1).values
        q = self.q(s).gather(1, a.view(-1, 1)).squeeze(1)
        loss = torch.mean((q - y) ** 2)
        self.opt.zero_grad()
        loss.backward()
        if cfg.grad_clip > 0:
            clip_grad_norm(self._q_params, cfg.grad_clip)
        foreach_step(self.opt)
        polyak_params(self._q_target_params, self._q_params, cfg.tau)
        self.n_updates += 1
        return {"q_loss": loss.item()}

    def state_dict(self) -> dict[str, Any]:
        """Everything but the replay buffer needed to resume exactly (``torch.load(weights_only=True)``)."""
        return {
            "q": self.q.state_dict(),
            "q_target": self.q_target.state_dict(),
            "opt": self.opt.state_dict(),
            "generator": self.generator.get_state(),
            "n_updates": self.n_updates,
        }

    def weights(self) -> dict[str, Any]:
        """What a frozen policy needs: the Q-network's weights (the per-episode checkpoint)."""
        return {"q": self.q.state_dict()}

    def load_weights(self, weights: dict[str, Any]) -> None:
        self.q.load_state_dict(weights["q"])

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.q.load_state_dict(state["q"])
        self.q_target.load_state_dict(state["q_target"])
        self.opt.load_state_dict(state["opt"])
        self.generator.set_state(state["generator"])
        self.n_updates = int(state["n_updates"])


def make_agent(cfg: DQNConfig, state_scale: tuple[float, float], seed_seq: np.random.SeedSequence) -> DQNAgent:
    """A fresh agent whose weights and minibatch draws come from ``seed_seq``."""
    g = torch.Generator().manual_seed(int(seed_seq.generate_state(1, np.uint64)[0] >> np.uint64(1)))
    return DQNAgent(cfg, state_scale, g)
