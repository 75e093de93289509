"""Open-loop policies in the ``dbsope.policy`` protocol: they ignore the state (paper §2.1, Figs. 5-6 baselines).

- ``NoStimulation`` and ``PeriodicFrequency(f)``: the frequency MDP (eq. 12), discrete over the allowed frequencies.
- ``FixedPattern(pattern)``: the pattern MDP (eq. 2), kind "scores": the score vector is the 0/1 pattern itself,
  optionally Gaussian-smoothed with ``sigma`` like the pattern targets (mdp.md §5); its top-k projection is the
  pattern whenever the noise flips no pair of slots. ``evenly_spaced_pattern`` gives the periodic pattern.

A deterministic policy's log-probability is 0 at its action and -inf elsewhere (a mass or a point density).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dbsope.envs.core import FREQUENCIES_HZ, frequency_action
from dbsope.policy import ActionKind, RowDraw


def check_states(states: np.ndarray) -> np.ndarray:
    """States as a (B, 2, l) array, or a ValueError: policies take batches of paper eq.-(1) states."""
    s = np.asarray(states)
    if s.ndim != 3 or s.shape[1] != 2 or s.shape[0] < 1:
        raise ValueError(f"states must have shape (B, 2, l) (rows: EI, beta), got {s.shape}")
    return s


class PeriodicFrequency:
    """Always the same frequency ``freq_hz`` (one of ``freqs_hz``), e.g. the clinical 130/180 Hz open loop."""

    kind: ActionKind = "discrete"

    def __init__(self, freq_hz: float, freqs_hz: Sequence[float] = FREQUENCIES_HZ) -> None:
        self.freq_hz = float(freq_hz)
        self.freqs_hz = tuple(float(f) for f in freqs_hz)
        self.n_actions = len(self.freqs_hz)
        self.action = frequency_action(self.freq_hz, self.freqs_hz)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(freq_hz={self.freq_hz:g})"

    def probs(self, states: np.ndarray) -> np.ndarray:
        p = np.zeros((check_states(states).shape[0], self.n_actions))
        p[:, self.action] = 1.0
        return p

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        B = check_states(states).shape[0]
        return np.full(B, self.action, dtype=np.int64), np.zeros(B)

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        a = np.asarray(actions).reshape(check_states(states).shape[0])
        return np.where(a == self.action, 0.0, -np.inf)


class NoStimulation(PeriodicFrequency):
    """0 Hz in every window."""

    def __init__(self, freqs_hz: Sequence[float] = FREQUENCIES_HZ) -> None:
        super().__init__(0.0, freqs_hz)

    def __repr__(self) -> str:
        return "NoStimulation()"


def evenly_spaced_pattern(n_pulses: int = 90, n_slots: int = 200) -> np.ndarray:
    """The periodic pattern on the slot grid: pulse k at slot ⌊k·n_slots/n_pulses⌋ (90 of 200: ≈ 45 Hz)."""
    if not 0 < n_pulses <= n_slots:
        raise ValueError(f"n_pulses must be in [1, n_slots={n_slots}], got {n_pulses}")
    out = np.zeros(n_slots, dtype=np.int8)
    out[(np.arange(n_pulses) * n_slots) // n_pulses] = 1
    return out


class FixedPattern:
    """The same pulse pattern in every window; kind "scores" (score vector = the pattern, plus N(0, σ²I) if σ > 0)."""

    kind: ActionKind = "scores"

    def __init__(self, pattern: np.ndarray, n_pulses: int | None = None, sigma: float = 0.0) -> None:
        p = np.asarray(pattern)
        if p.ndim != 1 or not np.all((p == 0) | (p == 1)):
            raise ValueError(f"pattern must be a 1-D 0/1 slot vector, got shape {p.shape}")
        if n_pulses is not None and int(p.sum()) != n_pulses:
            raise ValueError(f"pattern must have exactly n_pulses={n_pulses} pulses, got {int(p.sum())}")
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        self.pattern = p.astype(np.float32)
        self.action_dim = p.size
        self.sigma = float(sigma)

    def __repr__(self) -> str:
        return f"FixedPattern(n_pulses={int(self.pattern.sum())}, n_slots={self.action_dim}, sigma={self.sigma:g})"

    def distribution_sampler(self, states: np.ndarray) -> RowDraw | None:
        """``act``'s distribution with float32 noise (``policy.distribution_sampler``)."""
        if type(self).act is not FixedPattern.act:
            return None
        n, pattern, sigma = check_states(states).shape[0], self.pattern, np.float32(self.sigma)

        def draw(rng: np.random.Generator, rows: np.ndarray | None) -> np.ndarray:
            shape = (n if rows is None else len(rows), self.action_dim)
            if self.sigma == 0:
                return np.broadcast_to(pattern, shape).copy()
            z = rng.standard_normal(shape, dtype=np.float32)
            z *= sigma
            z += pattern
            return z

        return draw

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        B = check_states(states).shape[0]
        scores = np.broadcast_to(self.pattern, (B, self.action_dim)).astype(np.float32)
        if self.sigma > 0:
            scores = (scores + self.sigma * rng.standard_normal(scores.shape)).astype(np.float32)
        return scores, self.log_prob(states, scores)

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        B = check_states(states).shape[0]
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (B, self.action_dim):
            raise ValueError(f"actions must have shape (B={B}, {self.action_dim}), got {a.shape}")
        if self.sigma == 0:
            return np.where(np.all(a == self.pattern, axis=1), 0.0, -np.inf)
        z = (a - self.pattern) / self.sigma
        return -0.5 * np.sum(z * z, axis=1) - self.action_dim * (np.log(self.sigma) + 0.5 * np.log(2 * np.pi))
