"""Small tabular MDPs with exact answers: the test bench of every OPE estimator (ope.md §7).

- :class:`TabularMDP` — transition tensor ``P[s, a, s']``, mean reward ``R[s, a]``, initial distribution ``d0``,
  discount and horizon; :func:`random_mdp` (seeded Dirichlet transitions) and :func:`chain_mdp` (a chain with a
  closed-form value, :func:`chain_value_always_right`).
- Exact answers: :func:`exact_value` (finite-horizon Bellman recursion, the quantity every estimator targets),
  :func:`exact_q` (stationary Bellman equation), :func:`discounted_visitation` (flow equations
  d = (1 − γ) d0 + γ P_πᵀ d, or the T-step truncation) and :func:`exact_density_ratio` (d_π / d_μ, ope.md §4).
- :class:`TabularPolicy` — a probability table following the :class:`dbsope.policy.DiscretePolicy` protocol on
  one-hot states, plus constructors (:func:`random_policy`, :func:`mixture_policy` = paper eq. 26).
- :func:`sample_trajectories` — logged data in the :class:`dbsope.data.Trajectories` schema, states one-hot so the
  neural estimators run unchanged. Each episode draws from its own seed (stored in ``seeds``), so a dataset with more
  episodes per behaviour policy starts with exactly the episodes of a smaller one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dbsope.data import Trajectories
from dbsope.policy import ActionKind

__all__ = [
    "TabularMDP",
    "TabularPolicy",
    "random_mdp",
    "chain_mdp",
    "chain_value_always_right",
    "random_policy",
    "mixture_policy",
    "policy_transition",
    "exact_value",
    "exact_q",
    "discounted_visitation",
    "exact_density_ratio",
    "one_hot",
    "state_index",
    "sample_trajectories",
]


@dataclass(frozen=True)
class TabularMDP:
    """A finite MDP: ``P[s, a, s']`` transition probabilities, ``R[s, a]`` mean rewards, ``d0[s]`` start distribution.

    Observed rewards are ``R[s, a] + reward_noise_std · N(0, 1)``; values are raw discounted sums over ``horizon``
    steps.
    """

    P: np.ndarray
    R: np.ndarray
    d0: np.ndarray
    gamma: float
    horizon: int
    reward_noise_std: float = 0.0

    def __post_init__(self) -> None:
        P, R, d0 = np.asarray(self.P), np.asarray(self.R), np.asarray(self.d0)
        if P.ndim != 3 or P.shape[0] != P.shape[2]:
            raise ValueError(f"P must have shape (n_states, n_actions, n_states), got {P.shape}")
        if R.shape != P.shape[:2]:
            raise ValueError(f"R must have shape (n_states, n_actions) = {P.shape[:2]}, got {R.shape}")
        if d0.shape != (P.shape[0],):
            raise ValueError(f"d0 must have shape ({P.shape[0]},), got {d0.shape}")
        if (P < 0).any() or not np.allclose(P.sum(-1), 1.0):
            raise ValueError("every P[s, a, :] must be a probability vector")
        if (d0 < 0).any() or not np.isclose(d0.sum(), 1.0):
            raise ValueError("d0 must be a probability vector")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.reward_noise_std < 0:
            raise ValueError(f"reward_noise_std must be >= 0, got {self.reward_noise_std}")

    @property
    def n_states(self) -> int:
        return int(self.P.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.P.shape[1])


def random_mdp(
    n_states: int = 10,
    n_actions: int = 3,
    *,
    gamma: float = 0.5,
    horizon: int = 20,
    seed: int = 0,
    dirichlet_alpha: float = 0.5,
    reward_noise_std: float = 0.0,
) -> TabularMDP:
    """A seeded random MDP: ``P[s, a] ~ Dirichlet(α)``, ``R[s, a] ~ U(−1, 1)``, ``d0 ~ Dirichlet(1)``."""
    if n_states < 1 or n_actions < 1:
        raise ValueError(f"n_states and n_actions must be >= 1, got {n_states}, {n_actions}")
    if dirichlet_alpha <= 0:
        raise ValueError(f"dirichlet_alpha must be > 0, got {dirichlet_alpha}")
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.full(n_states, dirichlet_alpha), size=(n_states, n_actions))
    R = rng.uniform(-1.0, 1.0, size=(n_states, n_actions))
    d0 = rng.dirichlet(np.ones(n_states))
    return TabularMDP(P=P, R=R, d0=d0, gamma=gamma, horizon=horizon, reward_noise_std=reward_noise_std)


def chain_mdp(n_states: int = 5, *, gamma: float = 0.5, horizon: int = 20) -> TabularMDP:
    """A deterministic chain 0 → … → n−1 starting at 0: action 0 moves left (clamped), 1 moves right (the last state
    absorbs); the reward is 1 for any action taken in the last state, else 0. See :func:`chain_value_always_right`."""
    if n_states < 2:
        raise ValueError(f"n_states must be >= 2, got {n_states}")
    P = np.zeros((n_states, 2, n_states))
    for s in range(n_states):
        P[s, 0, max(s - 1, 0)] = 1.0
        P[s, 1, min(s + 1, n_states - 1)] = 1.0
    R = np.zeros((n_states, 2))
    R[-1, :] = 1.0
    d0 = np.zeros(n_states)
    d0[0] = 1.0
    return TabularMDP(P=P, R=R, d0=d0, gamma=gamma, horizon=horizon)


def chain_value_always_right(n_states: int, gamma: float, horizon: int) -> float:
    """Closed form for :func:`chain_mdp` under "always right": reward 1 at t = n−1, …, T−1, so
    V = Σ_{t=n−1}^{T−1} γ^t = γ^{n−1} (1 − γ^{T−n+1}) / (1 − γ) (0 if the end is out of reach)."""
    first = n_states - 1
    if first >= horizon:
        return 0.0
    return float(gamma**first * (1 - gamma ** (horizon - first)) / (1 - gamma))


# ------------------------------------------------------------------ one-hot states


def one_hot(indices: np.ndarray, n_states: int) -> np.ndarray:
    """float32 one-hot encoding of integer states, shape ``indices.shape + (n_states,)``."""
    indices = np.asarray(indices)
    return np.eye(n_states, dtype=np.float32)[indices]


def state_index(states: np.ndarray, n_states: int) -> np.ndarray:
    """Integer state of one-hot ``states`` of shape (B, n_states); raises if a row is not one-hot."""
    states = np.asarray(states)
    if states.ndim != 2 or states.shape[1] != n_states:
        raise ValueError(f"states must be one-hot of shape (B, {n_states}), got {states.shape}")
    idx = np.argmax(states, axis=1)
    if not (np.all(states.sum(1) == 1) and np.all(states[np.arange(len(idx)), idx] == 1)):
        raise ValueError("states must be one-hot rows (a single 1 per row)")
    return idx


# ------------------------------------------------------------------ policies


@dataclass(frozen=True)
class TabularPolicy:
    """π(a | s) = ``table[s, a]`` on one-hot states; follows :class:`dbsope.policy.DiscretePolicy`."""

    table: np.ndarray
    kind: ActionKind = "discrete"

    def __post_init__(self) -> None:
        t = np.asarray(self.table, dtype=np.float64)
        if t.ndim != 2 or (t < 0).any() or not np.allclose(t.sum(1), 1.0):
            raise ValueError("table must have shape (n_states, n_actions) with rows that are probability vectors")
        object.__setattr__(self, "table", t)

    @property
    def n_actions(self) -> int:
        return int(self.table.shape[1])

    @property
    def n_states(self) -> int:
        return int(self.table.shape[0])

    def probs(self, states: np.ndarray) -> np.ndarray:
        return self.table[state_index(states, self.n_states)]

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        p = self.probs(states)[np.arange(len(states)), np.asarray(actions, dtype=np.int64)]
        with np.errstate(divide="ignore"):
            return np.log(p)

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        p = self.probs(states)
        actions = _inverse_cdf(p, rng.random(len(p)))
        return actions, np.log(p[np.arange(len(p)), actions])


def random_policy(n_states: int, n_actions: int, *, seed: int, temperature: float = 1.0) -> TabularPolicy:
    """Softmax of N(0, 1) logits divided by ``temperature`` (small temperature ⇒ nearly deterministic)."""
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    logits = np.random.default_rng(seed).normal(size=(n_states, n_actions)) / temperature
    logits -= logits.max(1, keepdims=True)
    p = np.exp(logits)
    return TabularPolicy(p / p.sum(1, keepdims=True))


def mixture_policy(target: TabularPolicy, behavior: TabularPolicy, c: float) -> TabularPolicy:
    """Synthetic target of paper eq. (26): c·π(a|s) + (1 − c)·μ(a|s)."""
    if not 0.0 <= c <= 1.0:
        raise ValueError(f"c must be in [0, 1], got {c}")
    return TabularPolicy(c * target.table + (1 - c) * behavior.table)


# ------------------------------------------------------------------ exact answers


def _table(policy: TabularPolicy | np.ndarray, mdp: TabularMDP) -> np.ndarray:
    t = policy.table if isinstance(policy, TabularPolicy) else np.asarray(policy, dtype=np.float64)
    if t.shape != (mdp.n_states, mdp.n_actions):
        raise ValueError(f"policy table must have shape {(mdp.n_states, mdp.n_actions)}, got {t.shape}")
    return t


def policy_transition(mdp: TabularMDP, policy: TabularPolicy | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P_π[s, s'] = Σ_a π(a|s) P[s, a, s'] and r_π[s] = Σ_a π(a|s) R[s, a]."""
    pi = _table(policy, mdp)
    return np.einsum("sa,sat->st", pi, mdp.P), (pi * mdp.R).sum(1)


def exact_value(mdp: TabularMDP, policy: TabularPolicy | np.ndarray, horizon: int | None = None) -> float:
    """V_π = E[Σ_{t<T} γ^t r_t] = Σ_{t<T} γ^t d0ᵀ P_π^t r_π (finite-horizon Bellman recursion, T = mdp.horizon)."""
    T = mdp.horizon if horizon is None else horizon
    P_pi, r_pi = policy_transition(mdp, policy)
    v = np.zeros(mdp.n_states)
    for _ in range(T):
        v = r_pi + mdp.gamma * P_pi @ v
    return float(mdp.d0 @ v)


def exact_q(mdp: TabularMDP, policy: TabularPolicy | np.ndarray) -> np.ndarray:
    """Stationary Q_π[s, a] = R + γ P V_π with V_π = (I − γ P_π)⁻¹ r_π (the fixed point FQE targets)."""
    P_pi, r_pi = policy_transition(mdp, policy)
    v = np.linalg.solve(np.eye(mdp.n_states) - mdp.gamma * P_pi, r_pi)
    return mdp.R + mdp.gamma * mdp.P @ v


def discounted_visitation(
    mdp: TabularMDP, policy: TabularPolicy | np.ndarray, horizon: int | None = None
) -> np.ndarray:
    """Normalised discounted state visitation d_π (ope.md §4, paper eq. 46).

    ``horizon=None``: the flow equations d = (1 − γ) d0 + γ P_πᵀ d, solved exactly. An integer T: the truncated
    d_π = Σ_{t<T} γ^t d_{π,t} / Σ_{t<T} γ^t, which is what T-step logged episodes weighted by γ^t sample.
    """
    P_pi, _ = policy_transition(mdp, policy)
    g = mdp.gamma
    if horizon is None:
        return np.linalg.solve(np.eye(mdp.n_states) - g * P_pi.T, (1 - g) * mdp.d0)
    d_t, acc = mdp.d0.copy(), np.zeros(mdp.n_states)
    for t in range(horizon):
        acc += g**t * d_t
        d_t = P_pi.T @ d_t
    return acc / acc.sum()


def exact_density_ratio(
    mdp: TabularMDP,
    target: TabularPolicy | np.ndarray,
    behaviors: Sequence[TabularPolicy | np.ndarray],
    horizon: int | None = None,
) -> np.ndarray:
    """w(s) = d_π(s) / d_μ(s), with d_μ the equal-weight mixture of the behaviours' visitations (the distribution
    equal-sized logged batches from several behaviour policies sample). ``inf`` where d_μ = 0 < d_π."""
    d_pi = discounted_visitation(mdp, target, horizon)
    d_mu = np.mean([discounted_visitation(mdp, b, horizon) for b in behaviors], axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d_mu > 0, d_pi / np.where(d_mu > 0, d_mu, 1.0), np.where(d_pi > 0, np.inf, 1.0))


# ------------------------------------------------------------------ sampling


def _inverse_cdf(p: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Row-wise categorical sampling: the first index whose cumulative probability exceeds u."""
    cdf = np.cumsum(p, axis=1)
    idx = (cdf < u[:, None] * cdf[:, -1:]).sum(1)
    return np.minimum(idx, p.shape[1] - 1)


def _episode_seed(seed: int, policy_index: int, episode: int) -> int:
    words = np.random.SeedSequence(seed, spawn_key=(policy_index, episode)).generate_state(2, np.uint32)
    return int((int(words[0]) << 31) ^ int(words[1]))


def sample_trajectories(
    mdp: TabularMDP,
    behaviors: Sequence[TabularPolicy],
    n_episodes_per_policy: int,
    *,
    seed: int,
) -> Trajectories:
    """Roll out every behaviour policy for ``n_episodes_per_policy`` episodes of ``mdp.horizon`` steps.

    Episodes are simulated in lockstep but each draws its uniforms from ``default_rng(seeds[i])``, with ``seeds[i]``
    derived from (seed, policy index, episode index): results do not depend on batch sizes, and the first k
    episodes of each policy are the same for every ``n_episodes_per_policy ≥ k``. States are one-hot float32,
    ``behavior_logp`` the exact log μ(u|s), ordering policy-major (all episodes of behaviour 0, then 1, …).
    """
    if n_episodes_per_policy < 1:
        raise ValueError(f"n_episodes_per_policy must be >= 1, got {n_episodes_per_policy}")
    if not behaviors:
        raise ValueError("behaviors must hold at least one TabularPolicy")
    S, A, T = mdp.n_states, mdp.n_actions, mdp.horizon
    for b in behaviors:
        if b.table.shape != (S, A):
            raise ValueError(f"every behaviour table must have shape {(S, A)}, got {b.table.shape}")
    n = len(behaviors) * n_episodes_per_policy
    policy_ids = np.repeat(np.arange(len(behaviors)), n_episodes_per_policy)
    episode_idx = np.tile(np.arange(n_episodes_per_policy), len(behaviors))
    seeds = np.array([_episode_seed(seed, int(p), int(e)) for p, e in zip(policy_ids, episode_idx)], dtype=np.int64)
    # uniforms[i, t] = (action, next state, reward noise); u0 for the initial state
    u0 = np.empty(n)
    uniforms = np.empty((n, T, 2))
    noise = np.empty((n, T))
    for i, s in enumerate(seeds):
        g = np.random.default_rng(int(s))
        u0[i] = g.random()
        uniforms[i] = g.random((T, 2))
        noise[i] = g.standard_normal(T)
    tables = np.stack([b.table for b in behaviors])[policy_ids]  # (n, S, A)
    s_idx = np.zeros((n, T + 1), dtype=np.int64)
    actions = np.zeros((n, T), dtype=np.int64)
    s_idx[:, 0] = _inverse_cdf(np.broadcast_to(mdp.d0, (n, S)), u0)
    rows = np.arange(n)
    for t in range(T):
        p_a = tables[rows, s_idx[:, t]]
        actions[:, t] = _inverse_cdf(p_a, uniforms[:, t, 0])
        s_idx[:, t + 1] = _inverse_cdf(mdp.P[s_idx[:, t], actions[:, t]], uniforms[:, t, 1])
    p_logged = tables[rows[:, None], s_idx[:, :T], actions]
    rewards = mdp.R[s_idx[:, :T], actions] + mdp.reward_noise_std * noise
    states = one_hot(s_idx, S)
    return Trajectories(
        states=states[:, :T],
        actions=actions,
        rewards=rewards.astype(np.float64),
        next_states=states[:, 1:],
        behavior_logp=np.log(p_logged),
        policy_ids=policy_ids.astype(np.int64),
        seeds=seeds,
        gamma=float(mdp.gamma),
        kind="discrete",
        meta={"source": "dbsope.ope.tabular.sample_trajectories", "seed": int(seed)},
    )
