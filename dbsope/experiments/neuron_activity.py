"""Fig. 2 of the paper: TH and GPi activity of a healthy brain, a PD brain and a PD brain with 180-Hz DBS.

The simulation half of ``notebooks/fig02_neuron_activity.ipynb`` (plotting stays in the notebook). Each condition is
one brain (the same seed, so the PD brains share initial state, offsets and SMC train), run for ``warmup_ms``
unrecorded, then ``duration_ms`` with full-rate voltages of the displayed cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from dbsope.bgm import BrainBatch
from dbsope.bgm.biomarkers import beta_power, error_index
from dbsope.config import KEY_NEUTRAL
from dbsope.versions import check_precision

PANELS: tuple[tuple[str, str, float], ...] = (
    ("healthy", "healthy", 0.0),
    ("pd", "PD, no DBS", 0.0),
    ("pd_dbs", "PD, periodic DBS", -1.0),  # -1: cfg.dbs_hz
)


@dataclass(frozen=True)
class NeuronActivityConfig:
    """Parameters of Fig. 2 (profiles in ``PROFILES``)."""

    duration_ms: float
    warmup_ms: float
    seed: int = 2
    dbs_hz: float = 180.0
    th_cell: int = 0
    gpi_cell: int = 0
    trace_decimation: int = 20
    """Sidecar traces keep every 20th sample (0.2 ms); the figure draws every sample."""
    precision: Literal["float64", "float32"] = field(default="float64", metadata=KEY_NEUTRAL)
    """The BGM kernel's arithmetic (``BrainBatch(precision=...)``; float32 is the opt-in fast kernel)."""

    def __post_init__(self) -> None:
        check_precision(self.precision)


PROFILES = {
    "smoke": {"duration_ms": 300.0, "warmup_ms": 100.0},
    "paper": {"duration_ms": 1000.0, "warmup_ms": 500.0},
}


def simulate_neuron_activity(cfg: NeuronActivityConfig) -> dict[str, Any]:
    """Per panel: full-rate TH and GPi traces, SMC and DBS onsets, TH spikes, and whole-window EI, rates and beta."""
    for name in ("th_cell", "gpi_cell"):
        if not 0 <= getattr(cfg, name) < 10:
            raise ValueError(f"{name} must be in 0..9, got {getattr(cfg, name)}")
    for name in ("duration_ms", "warmup_ms"):
        value = getattr(cfg, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0.01:
            raise ValueError(f"{name} must be a finite number >= 0.01 ms (one Euler step), got {value!r}")
    out: dict[str, Any] = {}
    cells = [f"th{cfg.th_cell}", f"gpi{cfg.gpi_cell}"]
    for key, label, hz in PANELS:
        hz = cfg.dbs_hz if hz < 0 else hz
        condition = "healthy" if key == "healthy" else "pd"
        sim = BrainBatch.from_seed(condition, seed=cfg.seed, n_brains=1, precision=cfg.precision)
        warm = sim.run(cfg.warmup_ms, dbs_hz=hz)
        rec = sim.run(cfg.duration_ms, dbs_hz=hz, record_voltages=cells)
        th_t, th_c = rec.spike_times("th", 0)
        smc = np.concatenate([warm.smc_onsets_ms[0], rec.smc_onsets_ms[0]])
        th_all_t = np.concatenate([warm.spike_times("th", 0)[0], th_t])
        th_all_c = np.concatenate([warm.spike_times("th", 0)[1], th_c])
        assert rec.voltages is not None and rec.t_full_ms is not None
        out[key] = {
            "label": label,
            "condition": condition,
            "dbs_hz": hz,
            "t_ms": rec.t_full_ms,
            "th_v_mv": rec.voltages[0, :, 0],
            "gpi_v_mv": rec.voltages[0, :, 1],
            "smc_onsets_ms": rec.smc_onsets_ms[0],
            "dbs_onsets_ms": rec.dbs_onsets_ms[0],
            "th_spikes_ms": th_t[th_c == cfg.th_cell],
            "ei": error_index(th_all_t, th_all_c, smc, sim.t_ms),
            "rates_hz": dict(zip(("th", "stn", "gpe", "gpi"), rec.rates_hz()[0].tolist())),
            "beta_mv2": beta_power(rec.gpi_v_1khz[0]),
        }
    return out
