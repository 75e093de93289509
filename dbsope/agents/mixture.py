"""Synthetic target policies of paper eq. (26) (§5.1.1, after Fu et al. [21]; mdp.md §5).

π_{i,c} takes π_i's action with probability c and μ_i's otherwise, independently at every step, so its exact
probability (mass or density) is c·π_i(u|s) + (1 − c)·μ_i(u|s). For "scores" policies (pattern control) that is
the same mixture of the two Gaussian densities on the score vector; log-probabilities are combined with
``logaddexp`` so that neither density underflows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from dbsope.policy import ActionKind, Policy, RowDraw, distribution_sampler

MIXTURE_WEIGHTS: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
"""c of eq. (26) in the paper's experiments."""


class MixturePolicy:
    """π_c = c·π + (1 − c)·μ (eq. 26), in the ``dbsope.policy`` protocol of its two components."""

    def __init__(self, target: Policy, behaviour: Policy, c: float, name: str = "") -> None:
        if target.kind != behaviour.kind:
            raise ValueError(f"the two policies must have the same kind, got {target.kind!r} and {behaviour.kind!r}")
        if not 0.0 <= c <= 1.0:
            raise ValueError(f"c must be in [0, 1], got {c}")
        if target.kind == "discrete" and (not hasattr(target, "probs") or not hasattr(behaviour, "probs")):
            raise TypeError("discrete mixtures need two DiscretePolicy components (with probs and n_actions)")
        self.target, self.behaviour = target, behaviour
        self.c = float(c)
        self.kind: ActionKind = target.kind
        if self.kind == "discrete":
            n_t, n_b = int(target.n_actions), int(behaviour.n_actions)
            if n_t != n_b:
                raise ValueError(f"the two policies must have the same n_actions, got {n_t} and {n_b}")
            self.n_actions = n_t
        self.name = name

    def __repr__(self) -> str:
        return f"MixturePolicy(c={self.c:g}, target={self.target!r}, behaviour={self.behaviour!r})"

    def distribution_sampler(self, states: np.ndarray) -> RowDraw | None:
        """``act``'s distribution (``policy.distribution_sampler``): per row π with probability c, else μ, each
        component drawn only at the rows that take it (its own distribution sampler)."""
        if type(self).act is not MixturePolicy.act:
            return None
        n = np.shape(states)[0]
        target, behaviour = distribution_sampler(self.target, states), distribution_sampler(self.behaviour, states)

        def draw(rng: np.random.Generator, rows: np.ndarray | None) -> np.ndarray:
            r = np.arange(n) if rows is None else np.asarray(rows)
            from_target = rng.random(len(r)) < self.c
            a_t, a_b = target(rng, r[from_target]), behaviour(rng, r[~from_target])
            out = np.empty((len(r), *np.shape(a_t)[1:]), dtype=np.result_type(a_t, a_b))
            out[from_target], out[~from_target] = a_t, a_b
            return out

        return draw

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Per row: π's action with probability c, else μ's; both components draw from ``rng`` every call."""
        from_target = rng.random(np.shape(states)[0]) < self.c
        a_t, _ = self.target.act(states, rng)
        a_b, _ = self.behaviour.act(states, rng)
        mask = from_target.reshape((-1,) + (1,) * (np.ndim(a_t) - 1))
        actions = np.where(mask, a_t, a_b).astype(np.asarray(a_t).dtype)
        return actions, self.log_prob(states, actions)

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        lp_t = np.asarray(self.target.log_prob(states, actions), dtype=np.float64)
        lp_b = np.asarray(self.behaviour.log_prob(states, actions), dtype=np.float64)
        with np.errstate(divide="ignore"):
            log_c, log_1c = math.log(self.c) if self.c > 0 else -np.inf, math.log1p(-self.c) if self.c < 1 else -np.inf
        return np.logaddexp(log_c + lp_t, log_1c + lp_b)

    def probs(self, states: np.ndarray) -> np.ndarray:
        """The full table c·π + (1 − c)·μ (discrete mixtures only)."""
        if self.kind != "discrete":
            raise TypeError("probs is defined for discrete mixtures only (a 'scores' policy has a density)")
        p_t = self.target.probs(states)  # type: ignore[attr-defined]
        p_b = self.behaviour.probs(states)  # type: ignore[attr-defined]
        return self.c * p_t + (1.0 - self.c) * p_b


def synthetic_targets(
    target: Policy, behaviour: Policy, cs: Sequence[float] = MIXTURE_WEIGHTS, name: str = ""
) -> list[MixturePolicy]:
    """The synthetic targets π_{i,c}, c ∈ ``cs``, of one (π_i, μ_i) pair (eq. 26)."""
    return [MixturePolicy(target, behaviour, c, name=f"{name}_c{c:g}" if name else "") for c in cs]
