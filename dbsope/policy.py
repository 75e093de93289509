"""The one policy protocol every controller, open-loop policy and estimator in dbsope speaks.

A policy maps a batch of states to a batch of *policy actions* and their exact log-probabilities (mdp.md §5):

- ``kind == "discrete"``: actions are integer indices in ``[0, n_actions)`` (frequency control: the 13 frequencies;
  tabular test MDPs). ``log_prob`` is a log-probability mass and ``probs(states)`` returns the full
  ``(B, n_actions)`` table.
- ``kind == "scores"``: actions are real score vectors of length ``action_dim`` (pattern control: 200 slot scores,
  Gaussian-smoothed, mdp.md §5). ``log_prob`` is a log-density on the score vector; the environment executes
  ``project_scores`` of it (the top-k slots). Importance ratios are taken on the score vector.

States arrive batched: ``states`` has shape ``(B, *state_shape)``. Randomness comes only from the ``rng`` argument
(a ``numpy.random.Generator``); a policy never touches global RNG state.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, Protocol, runtime_checkable

import numpy as np

ActionKind = Literal["discrete", "scores"]


@runtime_checkable
class Policy(Protocol):
    """Batched stochastic policy with exact propensities."""

    kind: ActionKind

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Sample actions for ``states`` of shape (B, ...): returns ``(actions, log_probs)``, log_probs of shape
        (B,)."""
        ...

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Exact log-probability (mass or density) of ``actions`` under the policy at ``states``; shape (B,)."""
        ...


@runtime_checkable
class DiscretePolicy(Policy, Protocol):
    """A policy over ``n_actions`` discrete actions that can also return its full probability table."""

    n_actions: int

    def probs(self, states: np.ndarray) -> np.ndarray:
        """Probabilities of every action, shape (B, n_actions), rows summing to 1."""
        ...


def project_scores(scores: np.ndarray, k: int) -> np.ndarray:
    """Top-k projection of score vectors (mdp.md §3, §5): a {0,1} int8 array with exactly ``k`` ones per row.

    Ties are broken by the lower slot index (a stable sort on the negated scores), so the projection is
    deterministic for any input.
    """
    scores = np.asarray(scores)
    if scores.ndim < 1 or not 0 < k <= scores.shape[-1]:
        raise ValueError(f"k must be in [1, {scores.shape[-1] if scores.ndim else 0}], got {k}")
    order = np.argsort(-scores, axis=-1, kind="stable")[..., :k]
    out = np.zeros(scores.shape, dtype=np.int8)
    np.put_along_axis(out, order, 1, axis=-1)
    return out


RowDraw = Callable[[np.random.Generator, np.ndarray | None], np.ndarray]
"""One draw of a policy's actions at some rows of a fixed batch of states (``None``: every row), in row order."""


def distribution_sampler(policy: Policy, states: np.ndarray) -> RowDraw:
    """Draws of π(·|s) for rows of one fixed batch of states, from ``act``'s distribution but not ``act``'s numbers
    (FQE's Monte-Carlo expectation over π, ope.md §5, where only the distribution matters).

    A policy may offer ``distribution_sampler(states) -> RowDraw | None``: Gaussian noise drawn in float32 (the
    precision of the score vectors it is added to) and, for a mixture, each component drawn only at the rows that
    take it; None when it cannot promise ``act``'s distribution (a subclass that overrides ``act``). Otherwise each
    draw calls ``act`` on the rows."""
    fast = getattr(policy, "distribution_sampler", None)
    draw = fast(states) if callable(fast) else None
    if draw is not None:
        return draw
    return lambda rng, rows: policy.act(states if rows is None else states[rows], rng)[0]


def top_k(scores: np.ndarray, k: int) -> np.ndarray:
    """:func:`project_scores` of a (B, D) array (top-k slots, ties to the lower slot index), equal to it element for
    element, by a partition instead of a full stable sort; rows with NaN go to ``project_scores`` itself."""
    scores = np.asarray(scores)
    if scores.ndim != 2 or not 0 < k <= scores.shape[1] or np.isnan(scores).any():
        return project_scores(scores, k)
    neg = -scores
    kth = np.partition(neg, k - 1, axis=1)[:, k - 1 : k]
    above = neg < kth
    ties = neg == kth
    need = k - above.sum(1)
    chosen = above | ties
    rows = np.flatnonzero(ties.sum(1) > need)  # more ties at the k-th score than slots left: the lower slots win
    if len(rows):
        t = ties[rows]
        chosen[rows] = above[rows] | (t & (np.cumsum(t, axis=1) <= need[rows, None]))
    return chosen.astype(np.int8)
