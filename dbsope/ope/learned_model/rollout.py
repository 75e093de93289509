"""Policy evaluation in a learned simulator (Gao et al., ICCPS 2022, §4.1, eqs. 16–17): the truncation horizon of
mdp.md §6, rollouts of many targets batched over episodes and targets with common random numbers, and the
model-based value estimates.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from dbsope.data import Trajectories
from dbsope.ope.learned_model.core import LearnedMDP
from dbsope.ope.learned_model.training import seeded_streams, torch_generator
from dbsope.policy import ActionKind, Policy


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


DEFAULT_ROLLOUT = RolloutConfig()
"""The paper's rollout settings (50 episodes per target, the truncation horizon of mdp.md §6)."""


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
            states=self.states[target, :, :-1],
            actions=actions if self.kind == "scores" else actions.astype(np.int64),
            rewards=self.rewards[target],
            next_states=self.states[target, :, 1:],
            behavior_logp=self.log_probs[target],
            policy_ids=np.full(n, target, dtype=np.int64),
            seeds=np.arange(n, dtype=np.int64),
            gamma=self.gamma,
            kind=self.kind,
            env_actions=self.executed[target].astype(np.int8) if self.kind == "scores" else None,
            meta={"source": "learned_mdp_rollout"},
        )


def rollout(
    model: LearnedMDP,
    policies: Sequence[Policy],
    initial_states: np.ndarray,
    gamma: float,
    config: RolloutConfig = DEFAULT_ROLLOUT,
) -> Rollouts:
    """Interact with the learned model via eqs. 16–17, batched over episodes and targets.

    The same ``n_episodes`` initial states (drawn with replacement from ``initial_states``) and the same noise
    streams are used for every target (common random numbers), so each target's result does not depend on which
    other targets share the batch. Only the policy calls loop over targets; the model step is one batched call.
    """
    if not policies:
        raise ValueError("policies must hold at least one policy")
    for i, pi in enumerate(policies):
        if pi.kind != model.action.policy_kind:
            raise ValueError(
                f"policies[{i}].kind is {pi.kind!r}; this model takes {model.action.policy_kind!r} actions"
            )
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
        nxt, r = model.step(
            current.reshape(K * n, *model.state_shape),
            executed[:, :, j].reshape(K * n, -1),
            noise,
            config.sample_reward,
        )
        states[:, :, j + 1] = nxt.reshape(K, n, *model.state_shape)
        rewards[:, :, j] = r.reshape(K, n)
    return Rollouts(states, actions, executed, log_probs, rewards, float(gamma), kind)


def evaluate_policies(
    model: LearnedMDP, policies: Sequence[Policy], traj: Trajectories, config: RolloutConfig = DEFAULT_ROLLOUT
) -> list[ValueEstimate]:
    """Model-based OPE (§4.1): estimate every target's expected return J(π) (eq. 6) from ``traj``'s initial states."""
    ro = rollout(model, policies, traj.states[:, 0], traj.gamma, config)
    returns = ro.returns
    n = returns.shape[1]
    return [
        ValueEstimate(float(g.mean()), float(g.std(ddof=1) / math.sqrt(n)), g, ro.rewards.shape[-1]) for g in returns
    ]
