"""A batch of independent basal-ganglia networks advanced in lockstep, one window at a time (bgm.md §5, §6).

Each brain has its own seed-derived initial state, GPe offsets and SMC pulse train. Brain ``i`` of
``BrainBatch.from_seed(condition, seed=S, n_brains=B)`` is ``SeedSequence(S, spawn_key=(i,))`` whatever ``B``, so a
brain gives bit-identical results alone or in a batch of 64, with any number of threads.

State persists between ``run`` calls: periodic DBS keeps its phase (next pulse = last pulse + the new period), a
pulse that straddles a window edge continues, and the GPi 1-kHz block average carries over.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from dbsope.bgm import kernel, reference
from dbsope.bgm.params import (
    CONDITIONS,
    DT_MS,
    GPE_OFFSET_SD_UA_CM2,
    GPI_BLOCK_STEPS,
    INITIAL_CA,
    INITIAL_V_MEAN_MV,
    INITIAL_V_SD_MV,
    N_CELLS,
    NUCLEI,
    STATE_VARS,
    VAR_INDEX,
    StimulusParams,
    bias_currents_uA_cm2,
)
from dbsope.bgm.stimulus import NEVER, PeriodicDBS, SMCTrain, as_csr, pattern_onsets
from dbsope.versions import check_precision

Impl = Literal["kernel", "reference"]
IMPLS: tuple[str, ...] = ("kernel", "reference")
MAX_DBS_HZ = 1000.0
MAX_THREADS = 1024
THREADS_ENV = "DBSOPE_THREADS"
BRAIN_BYTES = 16 * 1024
"""Memory a brain holds between calls (state, inputs, its random streams), rounded up: sizes the batch limit."""
BRAIN_MS_BYTES = 4 * N_CELLS * 6 + N_CELLS * 4
"""Buffer bytes per brain and simulated ms of one ``run`` call (spike steps and cells, GPi 1-kHz blocks)."""


def memory_bytes() -> int:
    """Physical memory of this machine: the bound on what one batch may allocate."""
    return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def _is_int(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def check_seed(name: str, value: object) -> int:
    """``value`` as a seed: an integer >= 0 (never None, which would draw fresh entropy)."""
    if not _is_int(value) or int(value) < 0:  # type: ignore[call-overload]
        raise ValueError(f"{name} must be an integer >= 0 (None would draw unreproducible entropy), got {value!r}")
    return int(value)  # type: ignore[call-overload]


def check_threads(name: str, value: object) -> int:
    if not _is_int(value) or not 1 <= int(value) <= MAX_THREADS:  # type: ignore[call-overload]
        raise ValueError(f"{name} must be an integer in [1, {MAX_THREADS}], got {value!r}")
    return int(value)  # type: ignore[call-overload]


def check_threads_env() -> None:
    """A ``ValueError`` naming ``DBSOPE_THREADS`` unless it is unset, empty or an integer in [1, MAX_THREADS]."""
    text = os.environ.get(THREADS_ENV, "")
    if text and not (text.strip().isdigit() and 1 <= int(text) <= MAX_THREADS):
        raise ValueError(
            f"{THREADS_ENV} must be an integer in [1, {MAX_THREADS}] (kernel threads) or unset, got {text!r}"
        )


def check_batch_memory(n_brains: int, duration_ms: float = 0.0, n_recorded: int = 0) -> None:
    """A ``ValueError`` when ``n_brains`` brains (and one ``run`` of ``duration_ms`` recording ``n_recorded``
    full-rate voltages) would need more than this machine's memory, with the limit in the message."""
    per_ms = BRAIN_MS_BYTES + n_recorded * 4 * round(1.0 / DT_MS)
    need = n_brains * (BRAIN_BYTES + (duration_ms + 16.0) * per_ms)
    have = memory_bytes()
    if need <= have:
        return
    sizes = f"needs about {need / 2**30:.3g} GiB, more than this machine's {have / 2**30:.3g} GiB"
    if not duration_ms:
        raise ValueError(
            f"n_brains={n_brains} {sizes} (about {BRAIN_BYTES // 1024} KiB per brain): the limit is "
            f"n_brains <= {have // BRAIN_BYTES}"
        )
    limit_ms = max(0.0, (have / n_brains - BRAIN_BYTES) / per_ms - 16.0)
    raise ValueError(
        f"n_brains={n_brains} x duration_ms={duration_ms:g} {sizes} (about {per_ms} bytes per brain "
        f"and simulated ms): the limit is duration_ms <= {limit_ms:.4g} per run call for {n_brains} "
        "brain(s); split the run into shorter windows"
    )


class SimulationError(RuntimeError):
    """A brain's state turned non-finite (or its spike buffer overflowed)."""


def _sig(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def initial_state(v0_mv: np.ndarray) -> np.ndarray:
    """State of shape (len(STATE_VARS), N_CELLS) from initial voltages ``v0_mv`` (4, N_CELLS) (bgm.md §5).

    Every gate with an ODE sits at its steady state for V(0); Ca(0) = 0.1; all synaptic s, z = 0.
    """
    th, stn, gpe, gpi = v0_mv
    x = np.zeros((len(STATE_VARS), N_CELLS))
    x[VAR_INDEX["th_v"]], x[VAR_INDEX["th_h"]], x[VAR_INDEX["th_r"]] = th, _sig(-(th + 41) / 4), _sig(-(th + 84) / 4)
    x[VAR_INDEX["stn_v"]] = stn
    x[VAR_INDEX["stn_n"]] = _sig((stn + 32) / 8)
    x[VAR_INDEX["stn_h"]] = _sig(-(stn + 39) / 3.1)
    x[VAR_INDEX["stn_r"]] = _sig(-(stn + 67) / 2)
    x[VAR_INDEX["stn_c"]] = _sig((stn + 20) / 8)
    x[VAR_INDEX["stn_ca"]] = INITIAL_CA
    for nuc, v in (("gpe", gpe), ("gpi", gpi)):
        x[VAR_INDEX[f"{nuc}_v"]] = v
        x[VAR_INDEX[f"{nuc}_n"]] = _sig((v + 50) / 14)
        x[VAR_INDEX[f"{nuc}_h"]] = _sig(-(v + 58) / 12)
        x[VAR_INDEX[f"{nuc}_r"]] = _sig(-(v + 70) / 2)
        x[VAR_INDEX[f"{nuc}_ca"]] = INITIAL_CA
    return x


def parse_cells(names: Sequence[str]) -> np.ndarray:
    """``["th0", "gpi3"]`` → flat cell indices (nucleus·10 + cell) for full-rate voltage recording."""
    out = []
    for name in names:
        nuc, digits = name.rstrip("0123456789"), name[len(name.rstrip("0123456789")) :]
        if nuc not in NUCLEI or not digits or not 0 <= int(digits) < N_CELLS:
            raise ValueError(
                f"record_voltages: {name!r} is not a cell name; use <nucleus><index> with nucleus in {NUCLEI} "
                f"and index 0..{N_CELLS - 1}, e.g. 'th0', 'gpi3'"
            )
        out.append(NUCLEI.index(nuc) * N_CELLS + int(digits))
    return np.array(out, dtype=np.int32)


@dataclass
class Recording:
    """What one ``BrainBatch.run`` call recorded (only what the biomarkers and figures need)."""

    t_start_ms: float
    duration_ms: float
    dt_ms: float
    spike_steps: list[np.ndarray]
    """Per brain: absolute step index of every spike (upward threshold crossing; time = first sample above)."""
    spike_cells: list[np.ndarray]
    """Per brain: flat cell index of every spike, nucleus·10 + cell (nuclei ordered th, stn, gpe, gpi)."""
    gpi_v_1khz: np.ndarray
    """(B, n_ms, 10) float32: GPi membrane potential, mean of each completed 1-ms block, mV."""
    t_1khz_ms: np.ndarray
    """(n_ms,) absolute end time of each block, ms."""
    smc_onsets_ms: list[np.ndarray]
    dbs_onsets_ms: list[np.ndarray]
    voltages: np.ndarray | None = None
    """(B, n_steps, K) float32 full-rate V of ``voltage_cells`` at every new step of this call, when asked."""
    voltage_cells: tuple[str, ...] = ()
    t_full_ms: np.ndarray | None = None
    spike_counts: np.ndarray = field(init=False)
    """(B, 4, 10) int64: spikes per nucleus (th, stn, gpe, gpi) and cell in this call."""

    def __post_init__(self) -> None:
        counts = [np.bincount(c, minlength=4 * N_CELLS).reshape(4, N_CELLS) for c in self.spike_cells]
        self.spike_counts = np.stack(counts) if counts else np.zeros((0, 4, N_CELLS), dtype=np.int64)

    @property
    def n_brains(self) -> int:
        return len(self.spike_steps)

    def spike_times(self, nucleus: str, brain: int) -> tuple[np.ndarray, np.ndarray]:
        """``(times_ms, cells)`` of one nucleus's spikes in one brain, sorted by time (absolute ms)."""
        if nucleus not in NUCLEI:
            raise ValueError(f"nucleus must be one of {NUCLEI}, got {nucleus!r}")
        u = NUCLEI.index(nucleus)
        cells = self.spike_cells[brain]
        mine = (cells >= u * N_CELLS) & (cells < (u + 1) * N_CELLS)
        return self.spike_steps[brain][mine] * self.dt_ms, (cells[mine] - u * N_CELLS).astype(np.int64)

    def rates_hz(self) -> np.ndarray:
        """(B, 4) mean firing rate per nucleus over this call, spikes per cell per second."""
        return self.spike_counts.sum(axis=2) / N_CELLS / (self.duration_ms / 1000.0)

    def nbytes(self) -> int:
        """Bytes held by this recording (the memory cost of what is recorded)."""
        arrays = [*self.spike_steps, *self.spike_cells, *self.smc_onsets_ms, *self.dbs_onsets_ms, self.gpi_v_1khz]
        if self.voltages is not None:
            arrays.append(self.voltages)
        return int(sum(a.nbytes for a in arrays))


class BrainBatch:
    """B independent brains (healthy or PD) stepped together; ``run`` advances all by one window."""

    def __init__(
        self,
        condition: str,
        brain_seeds: Sequence[int | np.random.SeedSequence],
        *,
        impl: str = "kernel",
        n_threads: int | None = None,
        stimulus: StimulusParams = StimulusParams(),
        precision: str = "float64",
    ) -> None:
        check_precision(precision)
        if precision != "float64" and impl != "kernel":
            raise ValueError(
                f"precision={precision!r} needs impl='kernel' (the reference is float64 only), got impl={impl!r}"
            )
        if condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
        if impl not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
        if len(brain_seeds) < 1:
            raise ValueError(f"the batch needs at least 1 brain (brain_seeds has {len(brain_seeds)})")
        check_batch_memory(len(brain_seeds))
        for i, s in enumerate(brain_seeds):
            if not isinstance(s, np.random.SeedSequence):
                check_seed(f"brain_seeds[{i}]", s)
        if n_threads is not None:
            check_threads("n_threads", n_threads)
        self.condition = condition
        self.impl = impl
        self.n_threads = n_threads
        self.stimulus = stimulus
        self.precision = precision
        seqs = [s if isinstance(s, np.random.SeedSequence) else np.random.SeedSequence(int(s)) for s in brain_seeds]
        self.n_brains = B = len(seqs)
        pd = 1.0 if condition == "pd" else 0.0
        bias = bias_currents_uA_cm2(pd)
        self.state = np.empty((B, len(STATE_VARS), N_CELLS))
        self.iapp = np.empty((B, 3, N_CELLS))
        self._smc: list[SMCTrain] = []
        for b, seq in enumerate(seqs):
            init_seq, offset_seq, smc_seq = seq.spawn(3)
            v0 = INITIAL_V_MEAN_MV + INITIAL_V_SD_MV * np.random.default_rng(init_seq).standard_normal((4, N_CELLS))
            self.state[b] = initial_state(v0)
            offsets = GPE_OFFSET_SD_UA_CM2 * np.random.default_rng(offset_seq).standard_normal(N_CELLS)
            self.iapp[b] = [np.full(N_CELLS, bias["stn"]), bias["gpe"] + offsets, np.full(N_CELLS, bias["gpi"])]
            self._smc.append(
                SMCTrain(np.random.default_rng(smc_seq), stimulus.smc_rate_shape, stimulus.smc_rate_scale_hz)
            )
        self.step = 0
        self._periodic = [PeriodicDBS() for _ in range(B)]
        self._smc_last = np.full(B, NEVER, dtype=np.int64)  # the kernel's latest consumed onset, per brain
        self._dbs_last = np.full(B, NEVER, dtype=np.int64)
        self._gpi_acc = np.zeros((B, N_CELLS))

    @classmethod
    def from_seed(cls, condition: str, seed: int, n_brains: int, **kwargs: object) -> BrainBatch:
        """Brains 0..n_brains−1 of ``seed``: brain i is SeedSequence(seed, spawn_key=(i,)), whatever n_brains."""
        if not _is_int(n_brains) or n_brains < 1:
            raise ValueError(f"n_brains must be >= 1 (an integer), got {n_brains!r}")
        check_seed("seed", seed)
        check_batch_memory(int(n_brains))
        seqs = [np.random.SeedSequence(seed, spawn_key=(i,)) for i in range(n_brains)]
        return cls(condition, seqs, **kwargs)  # type: ignore[arg-type]

    @property
    def t_ms(self) -> float:
        return self.step * DT_MS

    def run(
        self,
        duration_ms: float,
        *,
        dbs_hz: float | np.ndarray | None = None,
        pulse_onsets_ms: Sequence[np.ndarray] | None = None,
        record_voltages: Sequence[str] | None = None,
    ) -> Recording:
        """Advance every brain by ``duration_ms`` with the given stimulation; return what was recorded.

        ``dbs_hz``: periodic DBS per brain (scalar or (B,)), 0 = off, in [0, 1000) Hz. ``pulse_onsets_ms``: instead,
        arbitrary pulse onsets per brain, ms from the window start, in [0, duration_ms). ``record_voltages``: cell
        names (``"th0"``, ``"gpi3"``) whose full-rate V is kept for this call (Fig. 2).
        """
        try:
            finite = not isinstance(duration_ms, (bool, np.bool_)) and bool(np.isfinite(float(duration_ms)))
        except (TypeError, ValueError):
            finite = False
        if not finite or round(float(duration_ms) / DT_MS) < 1:
            raise ValueError(
                f"duration_ms must be > 0: a finite number >= {DT_MS} ms (one Euler step), got {duration_ms!r}"
            )
        n_steps = int(round(duration_ms / DT_MS))
        check_batch_memory(self.n_brains, float(duration_ms), len(record_voltages or ()))
        if self.impl == "kernel" and self.n_threads is None:
            check_threads_env()
        if dbs_hz is not None and pulse_onsets_ms is not None:
            raise ValueError("give dbs_hz (periodic) or pulse_onsets_ms (pattern), not both")
        k0, k1 = self.step, self.step + n_steps
        if pulse_onsets_ms is not None:
            if len(pulse_onsets_ms) != self.n_brains:
                raise ValueError(
                    f"pulse_onsets_ms needs one array per brain ({self.n_brains}), got {len(pulse_onsets_ms)}"
                )
            dbs = [pattern_onsets(on, duration_ms, k0, b) for b, on in enumerate(pulse_onsets_ms)]
        else:
            freq = np.broadcast_to(np.asarray(0.0 if dbs_hz is None else dbs_hz, dtype=np.float64), (self.n_brains,))
            if not (np.isfinite(freq).all() and (freq >= 0).all() and (freq < MAX_DBS_HZ).all()):
                raise ValueError(f"dbs_hz must be in [0, {MAX_DBS_HZ:g}) Hz for every brain, got {dbs_hz}")
            dbs = [train.onsets(f, k0, k1) for train, f in zip(self._periodic, freq)]
        smc = [train.onsets(k0, k1) for train in self._smc]
        rec_idx = parse_cells(record_voltages) if record_voltages else np.zeros(0, dtype=np.int32)

        n_blocks = k1 // GPI_BLOCK_STEPS - k0 // GPI_BLOCK_STEPS
        spk_cap = 4 * N_CELLS * (int(duration_ms) + 16)  # 1 kHz per cell, far above any physiological rate
        B = self.n_brains
        gpi_out = np.zeros((B, n_blocks, N_CELLS), dtype=np.float32)
        spk_step = np.zeros((B, spk_cap), dtype=np.int32)
        spk_cell = np.zeros((B, spk_cap), dtype=np.int16)
        spk_count = np.zeros(B, dtype=np.int64)
        rec_out = np.zeros((B, n_steps, rec_idx.size) if rec_idx.size else (1,), dtype=np.float32)
        err = np.full(B, kernel.ERR_OK, dtype=np.int64)

        smc_on, smc_ptr = as_csr(smc)
        dbs_on, dbs_ptr = as_csr(dbs)
        impl = kernel if self.impl == "kernel" else reference
        extra = {"precision": self.precision} if self.precision != "float64" else {}
        impl.run(
            n_steps=n_steps,
            k0=k0,
            dt=DT_MS,
            state=self.state,
            iapp=self.iapp,
            smc_last=self._smc_last,
            smc_on=smc_on,
            smc_ptr=smc_ptr,
            dbs_last=self._dbs_last,
            dbs_on=dbs_on,
            dbs_ptr=dbs_ptr,
            smc_amp=self.stimulus.smc_amp_uA_cm2,
            smc_width=self.stimulus.smc_width_steps,
            dbs_amp=self.stimulus.dbs_amp_uA_cm2,
            dbs_width=self.stimulus.dbs_width_steps,
            gpi_acc=self._gpi_acc,
            gpi_out=gpi_out,
            block_steps=GPI_BLOCK_STEPS,
            spk_step=spk_step,
            spk_cell=spk_cell,
            spk_count=spk_count,
            rec_idx=rec_idx,
            rec_out=rec_out,
            err=err,
            n_threads=self.n_threads,
            **extra,
        )
        for b in np.flatnonzero(err != kernel.ERR_OK):
            if err[b] == kernel.ERR_NO_MEMORY:
                raise SimulationError(f"the kernel could not allocate its group plan for {B} brains (out of memory)")
            if err[b] == kernel.ERR_SPIKE_OVERFLOW:
                raise SimulationError(f"brain {b}: more than {spk_cap} spikes in {duration_ms} ms (buffer overflow)")
            raise SimulationError(
                f"brain {b}: state became non-finite by t = {err[b] * DT_MS:.2f} ms (step {err[b]}); "
                f"condition {self.condition}, impl {self.impl}"
            )
        for train, on in zip(self._periodic, dbs):
            train.own(on, k1)
        self.step = k1
        first_block = k0 // GPI_BLOCK_STEPS + 1
        return Recording(
            t_start_ms=k0 * DT_MS,
            duration_ms=n_steps * DT_MS,
            dt_ms=DT_MS,
            spike_steps=[k0 + spk_step[b, : spk_count[b]].astype(np.int64) for b in range(B)],
            spike_cells=[spk_cell[b, : spk_count[b]].astype(np.int8) for b in range(B)],
            gpi_v_1khz=gpi_out,
            t_1khz_ms=(first_block + np.arange(n_blocks)) * GPI_BLOCK_STEPS * DT_MS,
            smc_onsets_ms=[on[on < k1] * DT_MS for on in smc],
            dbs_onsets_ms=[on[on < k1] * DT_MS for on in dbs],
            voltages=rec_out if rec_idx.size else None,
            voltage_cells=tuple(record_voltages or ()),
            t_full_ms=(k0 + 1 + np.arange(n_steps)) * DT_MS if rec_idx.size else None,
        )
