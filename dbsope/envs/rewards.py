"""Rewards of the two DBS control MDPs: paper eq. (4) (pattern control) and eq. (13) (frequency control).

Both read the window means ē_{j+1} and β̄_{j+1} of the 20 samples of the next state s_{j+1} (mdp.md §4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RewardConfig:
    """Thresholds and reward levels of eqs. (4)/(13) (mdp.md §4; r_a ≫ r_b > 0 > r_c, paper §3.1)."""

    xi_e: float = 0.1
    """EI threshold ξ_e (whole-run EI of the original code: healthy ≈ 0.01, PD ≈ 0.26)."""
    xi_beta_mv2: float = float("nan")
    """Beta threshold ξ_β in mV²: the calibrated midpoint of healthy and PD (``dbsope.envs.calibration``)."""
    r_a: float = 1.0
    r_b: float = 0.1
    r_c: float = -1.0

    def __post_init__(self) -> None:
        for name in ("xi_e", "r_a", "r_b", "r_c"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not np.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        xi_beta = self.xi_beta_mv2
        if (
            isinstance(xi_beta, bool)
            or not isinstance(xi_beta, (int, float, np.number))
            or not (np.isnan(xi_beta) or (np.isfinite(xi_beta) and xi_beta > 0))
        ):
            raise ValueError(
                f"xi_beta_mv2 must be NaN (use the calibrated value) or a finite number > 0 mV², got {xi_beta!r}"
            )
        if not self.r_a > self.r_b > 0 > self.r_c:
            raise ValueError(f"rewards must satisfy r_a > r_b > 0 > r_c, got {self.r_a}, {self.r_b}, {self.r_c}")


def window_means(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ē, β̄) of states shaped (..., 2, l): the means of the EI row and of the beta row (mdp.md §4)."""
    s = np.asarray(states)
    if s.ndim < 2 or s.shape[-2] != 2:
        raise ValueError(f"states must have shape (..., 2, l) (EI row, beta row), got {s.shape}")
    return s[..., 0, :].mean(axis=-1), s[..., 1, :].mean(axis=-1)


def qoc_reward(e_bar: np.ndarray, beta_bar: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """Eq. (4): r_a if ē < ξ_e and β̄ < ξ_β; r_b if exactly one holds; r_c if neither."""
    if not np.isfinite(cfg.xi_beta_mv2):
        raise ValueError("RewardConfig.xi_beta_mv2 is not set: pass the calibrated ξ_β (dbsope.envs.calibration)")
    ok_e = np.asarray(e_bar) < cfg.xi_e
    ok_b = np.asarray(beta_bar) < cfg.xi_beta_mv2
    return np.where(ok_e & ok_b, cfg.r_a, np.where(ok_e | ok_b, cfg.r_b, cfg.r_c)).astype(np.float64)


def frequency_reward(
    e_bar: np.ndarray, beta_bar: np.ndarray, freq_hz: np.ndarray, cfg: RewardConfig, cost_per_hz: float
) -> np.ndarray:
    """Eq. (13): the reward of eq. (4) minus C·u_j, u_j the stimulation frequency in Hz (mdp.md §4: C = 0.002)."""
    return qoc_reward(e_bar, beta_bar, cfg) - cost_per_hz * np.asarray(freq_hz, dtype=np.float64)
