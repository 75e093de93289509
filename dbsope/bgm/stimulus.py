"""Pulse trains of bgm.md §5 as absolute onset indices (Euler steps), generated window by window.

A window covers the transitions k0 → k1; the kernel reads inputs at the new index (k0, k1] and a pulse of onset o
covers the indices [o, o + width). Each train hands the kernel its onsets in [k0, k1]: an onset exactly at k1 is
passed to both adjacent windows (consumed twice, harmlessly) and *owned* — reported, and used for the phase — by the
later one. So a run split into windows is bit-identical to one long run.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dbsope.bgm.params import DT_MS

NEVER = np.iinfo(np.int64).min // 4
"""Onset index meaning "no pulse yet"."""


class SMCTrain:
    """Sensorimotor-cortex pulses into TH: rate X ~ Gamma(shape, scale) drawn before each pulse, next interval =
    round(1000/X/dt) steps, the first pulse one interval after t = 0 (bgm.md §5)."""

    def __init__(self, rng: np.random.Generator, shape: float, scale_hz: float) -> None:
        self._rng, self._shape, self._scale_hz = rng, shape, scale_hz
        self._pending: list[int] = []
        self._next = self._interval()

    def _interval(self) -> int:
        return int(round(1000.0 / self._rng.gamma(self._shape, self._scale_hz) / DT_MS))

    def onsets(self, k0: int, k1: int) -> np.ndarray:
        """The onsets in [k0, k1]; call once per window, windows in order."""
        while self._next <= k1:
            self._pending.append(self._next)
            self._next += self._interval()
        out = np.array([o for o in self._pending if o >= k0], dtype=np.int64)
        self._pending = [o for o in self._pending if o >= k1]
        return out


class PeriodicDBS:
    """Periodic DBS whose phase continues across windows: next pulse = last pulse + the new period; 0 Hz = no pulse;
    with no earlier pulse the first one starts the window (so a run starting with f > 0 pulses at t = 0)."""

    def __init__(self) -> None:
        self.last_onset = NEVER

    def onsets(self, freq_hz: float, k0: int, k1: int) -> np.ndarray:
        if freq_hz == 0:
            return np.zeros(0, dtype=np.int64)
        period = int(round(1000.0 / freq_hz / DT_MS))
        return np.arange(max(self.last_onset + period, k0), k1 + 1, period, dtype=np.int64)

    def own(self, onsets: np.ndarray, k1: int) -> None:
        """Record the window's delivered pulses (those before k1) as the phase reference."""
        owned = onsets[onsets < k1]
        if owned.size:
            self.last_onset = max(self.last_onset, int(owned[-1]))


def pattern_onsets(onsets_ms: np.ndarray, duration_ms: float, k0: int, brain: int) -> np.ndarray:
    """Arbitrary pulse onsets (ms from the window start, in [0, duration_ms)) as absolute step indices, unique.

    A pulse at the window's first index k0 was not visible to the previous window's last transition, which read
    index k0; it therefore drives 29 of its 30 steps. The original code has no pattern stimulation to compare with.
    """
    on = np.asarray(onsets_ms, dtype=np.float64)
    if on.ndim != 1 or (on.size and (not np.isfinite(on).all() or on.min() < 0 or on.max() >= duration_ms)):
        raise ValueError(
            f"pulse_onsets_ms[{brain}]: onsets must be a 1-D array of times in [0, duration_ms={duration_ms}) ms"
        )
    steps = np.round(on / DT_MS).astype(np.int64)
    unique = np.unique(steps)
    if unique.size != steps.size:
        ordered = np.sort(steps)
        repeated = np.unique(ordered[1:][np.diff(ordered) == 0])
        raise ValueError(
            f"pulse_onsets_ms[{brain}]: onsets must be distinct Euler steps ({DT_MS} ms); "
            f"{unique.size} distinct of {steps.size}, repeated at {(repeated * DT_MS).tolist()[:5]} ms"
        )
    return k0 + unique


def as_csr(per_brain: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated onsets and the (B+1,) offsets the kernel takes (never an empty buffer)."""
    ptr = np.zeros(len(per_brain) + 1, dtype=np.int64)
    ptr[1:] = np.cumsum([len(a) for a in per_brain])
    flat = np.concatenate(per_brain) if ptr[-1] else np.zeros(1, dtype=np.int64)
    return np.ascontiguousarray(flat, dtype=np.int64), ptr
