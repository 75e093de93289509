"""Constants of the So, Kent & Grill (2012) basal-ganglia network that the simulator's callers need (bgm.md).

The per-current constants (conductances, reversal potentials, gate curves) live in the two implementations
themselves, next to the equations they belong to (bgm.md §1–3), so each implementation reads like the spec; the
kernel-versus-reference tests keep them in agreement.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Condition = Literal["healthy", "pd"]
CONDITIONS: tuple[str, ...] = ("healthy", "pd")
NUCLEI: tuple[str, ...] = ("th", "stn", "gpe", "gpi")
N_CELLS = 10

DT_MS = 0.01
"""Forward-Euler step (bgm.md §6); the GP Na/K kinetics need it."""

STEPS_PER_MS = 100
GPI_BLOCK_STEPS = 100
"""GPi voltage is recorded as the mean of each 1-ms block of 100 Euler steps (mdp.md §2)."""

SPIKE_THRESHOLD_MV = {"th": -40.0, "stn": -10.0, "gpe": -10.0, "gpi": -10.0}

# Per-brain state: each name is a block of N_CELLS doubles, in this order (bgm.md §1: ≈ 240 variables).
STATE_VARS: tuple[str, ...] = (
    "th_v",
    "th_h",
    "th_r",
    "stn_v",
    "stn_n",
    "stn_h",
    "stn_r",
    "stn_c",
    "stn_ca",
    "stn_s",
    "stn_z",
    "gpe_v",
    "gpe_n",
    "gpe_h",
    "gpe_r",
    "gpe_ca",
    "gpe_s",
    "gpi_v",
    "gpi_n",
    "gpi_h",
    "gpi_r",
    "gpi_ca",
    "gpi_s",
    "gpi_z",
)
VAR_INDEX = {name: i for i, name in enumerate(STATE_VARS)}
VOLTAGE_VARS = {"th": "th_v", "stn": "stn_v", "gpe": "gpe_v", "gpi": "gpi_v"}


@dataclass(frozen=True)
class StimulusParams:
    """Inputs of bgm.md §5: SMC pulses into every TH cell and DBS pulses into every STN cell."""

    smc_amp_uA_cm2: float = 3.5
    smc_width_ms: float = 5.0
    smc_rate_shape: float = 25.0
    """SMC instantaneous rate X ~ Gamma(shape 25, scale 0.56 Hz): mean 14 Hz, CV 0.2; interval = round(1000/X/dt)."""
    smc_rate_scale_hz: float = 0.56
    dbs_amp_uA_cm2: float = 300.0
    dbs_width_ms: float = 0.3

    @property
    def smc_width_steps(self) -> int:
        return int(round(self.smc_width_ms / DT_MS))

    @property
    def dbs_width_steps(self) -> int:
        return int(round(self.dbs_width_ms / DT_MS))


def bias_currents_uA_cm2(pd: float) -> dict[str, float]:
    """Constant applied currents (bgm.md §4); the GPe offsets r_j ~ N(0, 2²) are added per neuron by the caller."""
    return {"stn": 33.0 - 10.0 * pd, "gpe": 21.0 - 13.0 * pd, "gpi": 22.0 - 6.0 * pd}


GPE_OFFSET_SD_UA_CM2 = 2.0
INITIAL_V_MEAN_MV = -62.0
INITIAL_V_SD_MV = 5.0
INITIAL_CA = 0.1
