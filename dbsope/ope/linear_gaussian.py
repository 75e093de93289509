"""A synthetic continuous MDP with known linear-Gaussian dynamics and threshold rewards (paper eqs. 4, 13), for tests.

The state mimics the BGM state of paper eq. 1 at small size: s ∈ R^{2×l}, row 0 an "EI" and row 1 a "β" biomarker,
l samples each. With m_b(s) the mean of row b and φ_b(u) ∈ [0, 1] the stimulation strength of action u on
biomarker b, one step is

    level'_b   = ρ·m_b(s) + (1 − ρ)·pd_b − effect_b·φ_b(u) + σ_level·η_b,
    s'_{b,i}   = level'_b + σ_sample·ε_{b,i},               η, ε ~ N(0, 1) independent,

i.e. s' = A s + B enc(u) + c + noise with Gaussian noise (``matrices`` gives A, B, c and the covariance). Actions:

- ``kind="discrete"`` (frequency-like): a ∈ {0, …, n−1}, φ_b = a/(n−1) for both rows; reward eq. 13 with energy cost
  C·φ;
- ``kind="scores"`` (pattern-like): a score vector of length D, executed as its top-k binary vector u;
  φ_b(u) = w_b·u / max_{|v|=k} w_b·v with fixed non-negative slot weights w_b (different for the two rows); reward
  eq. 4.

Rewards (eq. 4) on the means of s': r_a if both rows are below their thresholds, r_b if one is, r_c if neither.
``sample`` logs behaviour data as ``dbsope.data.Trajectories``; ``monte_carlo_values`` gives true target values by
many rollouts in the true dynamics, truncated as in mdp.md §6. Policy families: linear-softmax "preferred frequency"
policies, linear-Gaussian score policies, and the eq.-26 mixtures.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.special import logsumexp

from dbsope.data import Trajectories
from dbsope.ope.learned_model import ActionEncoding, truncation_horizon
from dbsope.policy import ActionKind, Policy, project_scores


# ============================================================================================ the MDP
@dataclass(frozen=True)
class LinearGaussianConfig:
    """Constants of the synthetic MDP (levels and thresholds in arbitrary biomarker units)."""

    kind: ActionKind = "discrete"
    n_samples: int = 4
    n_actions: int = 13
    action_dim: int = 20
    k: int = 9
    persistence: float = 0.6
    pd_level: tuple[float, float] = (1.0, 1.0)
    effect: tuple[float, float] = (0.35, 0.3)
    level_noise_std: float = 0.15
    sample_noise_std: float = 0.1
    initial_level: tuple[float, float] = (0.6, 0.6)
    initial_std: float = 0.3
    thresholds: tuple[float, float] = (0.5, 0.5)
    rewards: tuple[float, float, float] = (1.0, 0.1, -1.0)
    energy_cost: float = 0.3
    gamma: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("discrete", "scores"):
            raise ValueError(f"kind must be 'discrete' or 'scores', got {self.kind!r}")
        if self.n_samples < 1 or self.n_actions < 2 or not 0 < self.k <= self.action_dim:
            raise ValueError("need n_samples >= 1, n_actions >= 2 and 0 < k <= action_dim")
        if not 0.0 <= self.persistence < 1.0:
            raise ValueError(f"persistence must be in [0, 1), got {self.persistence}")


class LinearGaussianMDP:
    """The MDP of the module docstring, batched over episodes; randomness only from the ``rng`` arguments."""

    def __init__(self, config: LinearGaussianConfig = LinearGaussianConfig()):
        self.config = config
        c = config
        self.state_shape = (2, c.n_samples)
        self.state_dim = 2 * c.n_samples
        if c.kind == "discrete":
            self.action_encoding = ActionEncoding.one_hot(c.n_actions)
            phi = np.arange(c.n_actions) / (c.n_actions - 1)
            self.strength = np.stack([phi, phi])  # (2, n_actions): φ_b of each one-hot column
        else:
            self.action_encoding = ActionEncoding.top_k(c.k, c.action_dim)
            w = np.random.default_rng(np.random.SeedSequence(c.seed)).gamma(2.0, size=(2, c.action_dim))
            best = np.sort(w, axis=1)[:, -c.k :].sum(axis=1, keepdims=True)
            self.strength = w / best  # φ_b(u) = strength_b · u, maximal (= 1) on the top-k slots of w_b
        self.A, self.B, self.c, self.cov = self.matrices()

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, c, Σ) of s' = A s + B enc(u) + c + N(0, Σ) on flattened states (row-major (2, l))."""
        cfg, n = self.config, self.config.n_samples
        rows = np.repeat(np.arange(2), n)
        same = (rows[:, None] == rows[None, :]).astype(float)
        A = cfg.persistence * same / n
        B = -np.asarray(cfg.effect)[rows, None] * self.strength[rows]
        c = (1.0 - cfg.persistence) * np.asarray(cfg.pd_level)[rows]
        cov = cfg.level_noise_std**2 * same + cfg.sample_noise_std**2 * np.eye(2 * n)
        return A, B, c, cov

    @property
    def reward_bound(self) -> float:
        """max |r| over all transitions (the bound of the truncation rule, mdp.md §6)."""
        cost = self.config.energy_cost if self.config.kind == "discrete" else 0.0
        return float(max(abs(r) for r in self.config.rewards) + cost)

    def initial_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config
        level = np.asarray(cfg.initial_level) + cfg.initial_std * rng.standard_normal((n, 2))
        return (level[:, :, None] + cfg.sample_noise_std * rng.standard_normal((n, 2, cfg.n_samples))).astype(
            np.float32
        )

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(s', r) for policy actions (indices or score vectors) at states of shape (n, 2, l)."""
        cfg, n = self.config, len(states)
        u = self.action_encoding.encode(actions).astype(np.float64)
        mean = states.reshape(n, -1) @ self.A.T + u @ self.B.T + self.c
        level_noise = cfg.level_noise_std * rng.standard_normal((n, 2))
        noise = np.repeat(level_noise, cfg.n_samples, axis=1) + cfg.sample_noise_std * rng.standard_normal(mean.shape)
        nxt = (mean + noise).reshape(n, *self.state_shape)
        return nxt.astype(np.float32), self.reward(nxt, u)

    def reward(self, next_states: np.ndarray, u_enc: np.ndarray) -> np.ndarray:
        """Eq. 4 on the row means of s' (eq. 13's energy term C·φ(u) for discrete actions)."""
        cfg = self.config
        below = next_states.mean(axis=-1) < np.asarray(cfg.thresholds)
        r_a, r_b, r_c = cfg.rewards
        r = np.select([below.all(axis=-1), below.any(axis=-1)], [r_a, r_b], default=r_c)
        if cfg.kind == "discrete":
            r = r - cfg.energy_cost * (u_enc @ self.strength[0])
        return r.astype(np.float64)


# ============================================================================================ policies
@dataclass(frozen=True)
class LinearSoftmaxPolicy:
    """π(a|s) ∝ exp(W_a · s + b_a) over ``n_actions`` discrete actions (``dbsope.policy.DiscretePolicy``)."""

    weights: np.ndarray
    bias: np.ndarray
    kind: ClassVar[ActionKind] = "discrete"

    @property
    def n_actions(self) -> int:
        return len(self.bias)

    def _logits(self, states: np.ndarray) -> np.ndarray:
        z = np.asarray(states, dtype=np.float64).reshape(len(states), -1) @ self.weights.T + self.bias
        return z - logsumexp(z, axis=1, keepdims=True)

    def probs(self, states: np.ndarray) -> np.ndarray:
        return np.exp(self._logits(states))

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return np.take_along_axis(self._logits(states), np.asarray(actions)[:, None], axis=1)[:, 0]

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        logp = self._logits(states)
        cdf = np.cumsum(np.exp(logp), axis=1)
        a = np.minimum((cdf < rng.random((len(cdf), 1)) * cdf[:, -1:]).sum(axis=1), self.n_actions - 1)
        return a.astype(np.int64), np.take_along_axis(logp, a[:, None], axis=1)[:, 0]


@dataclass(frozen=True)
class LinearGaussianScoresPolicy:
    """Scores a ~ N(W s + b, σ² I) (a Gaussian-smoothed linear actor, mdp.md §5); executed as top-k of a."""

    weights: np.ndarray
    bias: np.ndarray
    sigma: float
    kind: ClassVar[ActionKind] = "scores"

    def _mean(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(states, dtype=np.float64).reshape(len(states), -1) @ self.weights.T + self.bias

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        z = (np.asarray(actions, dtype=np.float64) - self._mean(states)) / self.sigma
        return -0.5 * (z**2).sum(axis=1) - z.shape[1] * (math.log(self.sigma) + 0.5 * math.log(2 * math.pi))

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        a = self._mean(states) + self.sigma * rng.standard_normal((len(states), len(self.bias)))
        return a.astype(np.float32), self.log_prob(states, a)


@dataclass(frozen=True)
class MixturePolicy:
    """Eq. 26: take ``target``'s action with probability c, else ``behaviour``'s, per step; exact mixture log-prob."""

    target: Policy
    behaviour: Policy
    c: float

    def __post_init__(self) -> None:
        if not 0.0 < self.c < 1.0:
            raise ValueError(f"c must be in (0, 1), got {self.c}")
        if self.target.kind != self.behaviour.kind:
            raise ValueError(f"target and behaviour kinds differ: {self.target.kind!r} vs {self.behaviour.kind!r}")

    @property
    def kind(self) -> ActionKind:
        return self.target.kind

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return np.logaddexp(
            math.log(self.c) + self.target.log_prob(states, actions),
            math.log(1.0 - self.c) + self.behaviour.log_prob(states, actions),
        )

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        pick = rng.random(len(states)) < self.c
        a_t, _ = self.target.act(states, rng)
        a_b, _ = self.behaviour.act(states, rng)
        a = np.where(pick.reshape((-1,) + (1,) * (np.ndim(a_t) - 1)), a_t, a_b)
        return a, self.log_prob(states, a)


def frequency_policy(mdp: LinearGaussianMDP, offset: float, gain: float, width: float = 0.15) -> LinearSoftmaxPolicy:
    """Softmax around a preferred strength φ*(s) = offset + gain·(m̄(s) − threshold): π(a|s) ∝ exp(−(φ_a − φ*)²/2w²)."""
    cfg = mdp.config
    if cfg.kind != "discrete":
        raise ValueError(f"frequency_policy needs a discrete MDP, got kind {cfg.kind!r}")
    phi = mdp.strength[0]
    thr = float(np.mean(cfg.thresholds))
    weights = np.outer(phi, np.full(mdp.state_dim, gain / mdp.state_dim)) / width**2
    bias = (phi * (offset - gain * thr) - 0.5 * phi**2) / width**2
    return LinearSoftmaxPolicy(weights, bias)


def pattern_policy(
    mdp: LinearGaussianMDP, alignment: float, gain: float, sigma: float = 0.1, seed: int = 1
) -> LinearGaussianScoresPolicy:
    """Scores = alignment·(w_e + w_β)/2 + (1 − alignment)·v + gain·(m_e(s) − m_β(s))·(w_e − w_β), v a fixed random
    direction: larger ``alignment`` stimulates the effective slots, ``gain`` trades EI against β by state."""
    cfg = mdp.config
    if cfg.kind != "scores":
        raise ValueError(f"pattern_policy needs a scores MDP, got kind {cfg.kind!r}")
    w = mdp.strength / mdp.strength.max()
    v = np.random.default_rng(np.random.SeedSequence(seed)).random(cfg.action_dim)
    bias = alignment * w.mean(axis=0) + (1.0 - alignment) * v
    row_diff = np.concatenate([np.full(cfg.n_samples, 1.0), np.full(cfg.n_samples, -1.0)]) / cfg.n_samples
    weights = gain * np.outer(w[0] - w[1], row_diff)
    return LinearGaussianScoresPolicy(weights, bias, sigma)


# ============================================================================================ data and truth
def sample(
    mdp: LinearGaussianMDP, policies: Sequence[Policy], n_episodes_per_policy: int, horizon: int, seed: int
) -> Trajectories:
    """Behaviour data: ``n_episodes_per_policy`` episodes of length ``horizon`` from each policy, batched per policy.

    Each policy i runs on its own SeedSequence child stream; ``seeds`` records that stream's integer seed.
    """
    if n_episodes_per_policy < 1 or horizon < 1:
        raise ValueError(f"n_episodes_per_policy and horizon must be >= 1, got {n_episodes_per_policy}, {horizon}")
    parts = []
    for i, (pi, stream) in enumerate(zip(policies, np.random.SeedSequence(seed).spawn(len(policies)))):
        rng = np.random.default_rng(stream)
        n = n_episodes_per_policy
        s = mdp.initial_states(n, rng)
        states, actions, rewards, nexts, logps = [], [], [], [], []
        for _ in range(horizon):
            a, logp = pi.act(s, rng)
            s_next, r = mdp.step(s, a, rng)
            states.append(s), actions.append(a), rewards.append(r), nexts.append(s_next), logps.append(logp)
            s = s_next
        acts = np.stack(actions, axis=1)
        parts.append(
            Trajectories(
                states=np.stack(states, axis=1),
                actions=acts if pi.kind == "scores" else acts.astype(np.int64),
                rewards=np.stack(rewards, axis=1),
                next_states=np.stack(nexts, axis=1),
                behavior_logp=np.stack(logps, axis=1).astype(np.float64),
                policy_ids=np.full(n, i, dtype=np.int64),
                seeds=np.full(n, int(stream.generate_state(1)[0]), dtype=np.int64),
                gamma=mdp.config.gamma,
                kind=pi.kind,
                env_actions=project_scores(acts, mdp.config.k) if pi.kind == "scores" else None,
                meta={"source": "linear_gaussian"},
            )
        )
    return Trajectories.concatenate(parts)


def monte_carlo_values(
    mdp: LinearGaussianMDP,
    policies: Sequence[Policy],
    n_episodes: int,
    seed: int,
    horizon: int | None = None,
    tolerance: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray, int]:
    """True values J(π) (eq. 6) by ``n_episodes`` rollouts each in the true MDP: (values, standard errors, horizon).

    ``horizon=None``: the truncation rule of mdp.md §6 with ``mdp.reward_bound`` (bias ≤ ``tolerance``).
    """
    gamma = mdp.config.gamma
    H = horizon or truncation_horizon(gamma, mdp.reward_bound, tolerance)
    values, errors = [], []
    for pi, stream in zip(policies, np.random.SeedSequence(seed).spawn(len(policies))):
        rng = np.random.default_rng(stream)
        s = mdp.initial_states(n_episodes, rng)
        g = np.zeros(n_episodes)
        for t in range(H):
            a, _ = pi.act(s, rng)
            s, r = mdp.step(s, a, rng)
            g += gamma**t * r
        values.append(g.mean())
        errors.append(g.std(ddof=1) / math.sqrt(n_episodes))
    return np.asarray(values), np.asarray(errors), H
