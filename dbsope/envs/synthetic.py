"""A cheap synthetic stand-in for ``dbsope.bgm.BrainBatch`` with the same ``run`` interface (tests, demos).

Not a neuron model: per window, a pathology level p = severity · (1 − min(1, DBS rate / 100 Hz)) (severity 1 for PD,
0 for healthy) sets how often TH cells answer an SMC pulse wrongly (a miss or a burst, each with probability
0.4·p) and the amplitude of a 20-Hz GPi oscillation (0.5 + 4.5·p mV, plus 1-mV white noise). Seeded per brain, so
a brain is the same alone or in any batch. It exercises the biomarker and environment plumbing in milliseconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

DT_MS = 0.01
N_CELLS = 10


@dataclass
class SyntheticRecording:
    t_start_ms: float
    duration_ms: float
    gpi_v_1khz: np.ndarray
    t_1khz_ms: np.ndarray
    smc_onsets_ms: list[np.ndarray]
    dbs_onsets_ms: list[np.ndarray]
    th_spikes: list[tuple[np.ndarray, np.ndarray]] = field(repr=False)
    dt_ms: float = DT_MS

    def spike_times(self, nucleus: str, brain: int) -> tuple[np.ndarray, np.ndarray]:
        if nucleus != "th":
            raise ValueError(f"the synthetic simulator records TH spikes only, got nucleus {nucleus!r}")
        return self.th_spikes[brain]


class SyntheticBrainBatch:
    """B synthetic brains advanced in lockstep (the ``BrainBatch.run`` contract, TH spikes and GPi V only)."""

    def __init__(self, condition: str, brain_seeds: Sequence[int]) -> None:
        if condition not in ("healthy", "pd"):
            raise ValueError(f"condition must be 'healthy' or 'pd', got {condition!r}")
        self.condition = condition
        self.n_brains = len(brain_seeds)
        self._rng = [np.random.default_rng(np.random.SeedSequence(int(s))) for s in brain_seeds]
        self._phase = np.array([r.uniform(0, 2 * np.pi, N_CELLS) for r in self._rng])
        self._smc_next = np.array([self._interval(b) for b in range(self.n_brains)])
        self._dbs_last = np.full(self.n_brains, -np.inf)
        self._t_ms = 0.0

    @property
    def t_ms(self) -> float:
        return self._t_ms

    def _interval(self, b: int) -> float:
        return round(1000.0 / self._rng[b].gamma(25.0, 0.56), 2)

    def run(
        self,
        duration_ms: float,
        *,
        dbs_hz: float | np.ndarray | None = None,
        pulse_onsets_ms: Sequence[np.ndarray] | None = None,
        record_voltages: Sequence[str] | None = None,
    ) -> SyntheticRecording:
        if dbs_hz is not None and pulse_onsets_ms is not None:
            raise ValueError("give dbs_hz (periodic) or pulse_onsets_ms (pattern), not both")
        t0, n_ms = self._t_ms, int(round(duration_ms))
        t1 = t0 + n_ms
        dbs: list[np.ndarray] = []
        if pulse_onsets_ms is not None:
            dbs = [t0 + np.asarray(on, dtype=np.float64) for on in pulse_onsets_ms]
        else:
            freq = np.broadcast_to(np.asarray(0.0 if dbs_hz is None else dbs_hz, dtype=np.float64), (self.n_brains,))
            for b, f in enumerate(freq):
                if f == 0:
                    dbs.append(np.zeros(0))
                    continue
                period = round(1000.0 / f, 2)
                first = max(self._dbs_last[b] + period, t0)
                dbs.append(np.arange(first, t1, period))
        severity = 1.0 if self.condition == "pd" else 0.0
        t_ms = t0 + np.arange(n_ms) + 1.0
        gpi = np.empty((self.n_brains, n_ms, N_CELLS), dtype=np.float32)
        smc_all, th_all = [], []
        for b, rng in enumerate(self._rng):
            if dbs[b].size:
                self._dbs_last[b] = dbs[b][-1]
            p = severity * (1.0 - min(1.0, dbs[b].size / (duration_ms / 1000.0) / 100.0))
            onsets = []
            while self._smc_next[b] < t1:
                onsets.append(self._smc_next[b])
                self._smc_next[b] += self._interval(b)
            onsets_a = np.asarray(onsets)
            u = rng.random((onsets_a.size, N_CELLS))
            lag = rng.uniform(2.0, 8.0, (onsets_a.size, N_CELLS))
            times = [onsets_a[:, None] + lag]  # a correct single response ...
            keep = [u >= 0.4 * p]  # ... unless a miss (u < 0.4 p)
            burst = (u >= 0.4 * p) & (u < 0.8 * p)
            times.append(onsets_a[:, None] + lag + 6.0)
            keep.append(burst)
            cells = np.broadcast_to(np.arange(N_CELLS), onsets_a.shape + (N_CELLS,))
            t_sp = np.concatenate([t[k] for t, k in zip(times, keep)])
            c_sp = np.concatenate([cells[k] for k in keep])
            order = np.argsort(t_sp, kind="stable")
            th_all.append((np.round(t_sp[order], 2), c_sp[order].astype(np.int64)))
            smc_all.append(onsets_a)
            amp = 0.5 + 4.5 * p
            gpi[b] = (
                -60.0
                + amp * np.sin(2 * np.pi * 0.02 * t_ms[:, None] + self._phase[b])
                + rng.normal(0.0, 1.0, (n_ms, N_CELLS))
            )
        self._t_ms = t1
        return SyntheticRecording(t0, float(n_ms), gpi, t_ms, smc_all, dbs, th_all)
