"""The MDP state s_j ∈ R^{2×l} (paper eq. 1) assembled from the simulator's recordings, window after window.

``StateTracker`` keeps, per brain, the last ``trailing_ms`` of TH spikes, SMC onsets and 1-kHz GPi voltage, so the
running EI e(t) and beta β(t) (mdp.md §2) at the first samples of a window see the end of the previous window.
At the very start of a brain's life the trailing interval is shorter (only what exists); e(t) repeats its last
value while no pulse is scored (0 before the first).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from dbsope.bgm.biomarkers import (
    GPI_FS_HZ,
    N_TH_CELLS,
    RESPONSE_MS,
    TRAILING_MS,
    running_beta_power,
    running_error_index,
)


class RecordingLike(Protocol):
    """The part of ``dbsope.bgm.batch.Recording`` the state needs."""

    t_start_ms: float
    duration_ms: float
    gpi_v_1khz: np.ndarray
    smc_onsets_ms: list[np.ndarray]
    dbs_onsets_ms: list[np.ndarray]

    def spike_times(self, nucleus: str, brain: int) -> tuple[np.ndarray, np.ndarray]: ...


class StateTracker:
    """Running biomarkers for a batch of brains; ``update(rec)`` returns the (B, 2, l) state of that window."""

    def __init__(
        self,
        n_brains: int,
        *,
        state_period_ms: float = 100.0,
        trailing_ms: float = TRAILING_MS,
        response_ms: float = RESPONSE_MS,
        n_cells: int = N_TH_CELLS,
    ) -> None:
        if n_brains < 1:
            raise ValueError(f"n_brains must be >= 1, got {n_brains}")
        if state_period_ms <= 0 or state_period_ms != round(state_period_ms):
            raise ValueError(f"state_period_ms must be a positive whole number of ms, got {state_period_ms}")
        self.n_brains = n_brains
        self.state_period_ms = float(state_period_ms)
        self.trailing_ms = float(trailing_ms)
        self.response_ms = float(response_ms)
        self.n_cells = n_cells
        self._trail = int(round(trailing_ms * GPI_FS_HZ / 1000.0))
        self._gpi = np.zeros((n_brains, 0, n_cells), dtype=np.float32)
        self._spk_t = [np.zeros(0) for _ in range(n_brains)]
        self._spk_c = [np.zeros(0, dtype=np.int64) for _ in range(n_brains)]
        self._smc = [np.zeros(0) for _ in range(n_brains)]
        self._last_e = np.zeros(n_brains)
        self._t_ms: float | None = None

    def n_samples(self, duration_ms: float) -> int:
        n = duration_ms / self.state_period_ms
        if n != round(n) or n < 1:
            raise ValueError(
                f"the window ({duration_ms} ms) must be a whole number of state periods ({self.state_period_ms} ms)"
            )
        return int(round(n))

    def update(self, rec: RecordingLike) -> np.ndarray:
        """Fold one window's recording in; return its state, float32 (B, 2, l): row 0 e(t), row 1 β(t) in mV²."""
        if len(rec.smc_onsets_ms) != self.n_brains:
            raise ValueError(f"recording has {len(rec.smc_onsets_ms)} brains, the tracker {self.n_brains}")
        if self._t_ms is not None and abs(rec.t_start_ms - self._t_ms) > 1e-6:
            raise ValueError(f"recording starts at {rec.t_start_ms} ms, expected {self._t_ms} ms (windows must abut)")
        n_new = self.n_samples(rec.duration_ms)
        t_end = rec.t_start_ms + rec.duration_ms
        sample_t = rec.t_start_ms + self.state_period_ms * np.arange(1, n_new + 1)

        gpi = np.concatenate([self._gpi, np.asarray(rec.gpi_v_1khz, dtype=np.float32)], axis=1)
        per = int(round(self.state_period_ms * GPI_FS_HZ / 1000.0))
        ends = self._gpi.shape[1] + per * np.arange(1, n_new + 1)
        beta = running_beta_power(gpi, ends, trailing_samples=self._trail)

        ei = np.empty((self.n_brains, n_new))
        keep_from = t_end - self.trailing_ms
        for b in range(self.n_brains):
            t_new, c_new = rec.spike_times("th", b)
            spk_t = np.concatenate([self._spk_t[b], t_new])
            spk_c = np.concatenate([self._spk_c[b], c_new])
            smc = np.concatenate([self._smc[b], np.asarray(rec.smc_onsets_ms[b], dtype=np.float64)])
            ei[b] = running_error_index(
                spk_t,
                spk_c,
                smc,
                sample_t,
                n_cells=self.n_cells,
                trailing_ms=self.trailing_ms,
                response_ms=self.response_ms,
                initial=self._last_e[b],
            )
            self._last_e[b] = ei[b, -1]
            keep = spk_t >= keep_from
            self._spk_t[b], self._spk_c[b] = spk_t[keep], spk_c[keep]
            self._smc[b] = smc[smc >= keep_from]
        self._gpi = gpi[:, -self._trail :, :]
        self._t_ms = t_end
        return np.stack([ei, beta], axis=1).astype(np.float32)


def stack_onsets(slots: np.ndarray, slot_ms: float) -> Sequence[np.ndarray]:
    """Pulse onsets (ms from the window start) of binary slot patterns (B, n_slots): slot k starts at k·slot_ms."""
    return [np.flatnonzero(row) * slot_ms for row in np.asarray(slots)]
