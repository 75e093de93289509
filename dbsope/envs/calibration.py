"""Calibration of the beta threshold ξ_β (mdp.md §4), stored as a cached artifact with its data.

ξ_β = midpoint of the mean window β̄ of healthy brains and of PD brains without DBS, over ``n_brains × n_windows``
windows each (≥ 20; windows after the warm-up window). The artifact is a ``dbsope.cache`` entry of kind
``xi_beta_calibration``: the per-window ē and β̄ of both groups (``windows.npz``) and ξ_β with its summary
(``calibration.json``). Its code version carries a hash of the simulator and biomarker sources, so a changed
simulator is recalibrated automatically.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dbsope import cache, paths
from dbsope.config import KEY_NEUTRAL
from dbsope.config import quiet as config_quiet
from dbsope.envs.core import EnvConfig
from dbsope.envs.fingerprint import simulated_code_version, simulator_fingerprint
from dbsope.envs.open_loop import run_open_loop
from dbsope.envs.rewards import RewardConfig


@dataclass(frozen=True)
class CalibrationConfig:
    n_brains: int = 10
    n_windows: int = 3
    """Windows per brain after the warm-up: 10 × 3 = 30 windows per condition (mdp.md §4 asks ≥ 20)."""
    seed: int = 20220
    window_ms: float = 2000.0
    state_period_ms: float = 100.0
    simulator: Literal["bgm", "synthetic"] = "bgm"
    impl: Literal["kernel", "reference"] = "kernel"
    precision: Literal["float64", "float32"] = dataclasses.field(default="float64", metadata=KEY_NEUTRAL)
    """The kernel's arithmetic (``EnvConfig.precision``): a float32 environment is calibrated on float32 brains."""

    def __post_init__(self) -> None:
        if self.n_brains * self.n_windows < 20:
            raise ValueError(f"calibration needs >= 20 windows per condition, got {self.n_brains} × {self.n_windows}")

    @staticmethod
    def for_env(config: EnvConfig, **overrides: Any) -> CalibrationConfig:
        base = dict(
            window_ms=config.window_ms,
            state_period_ms=config.state_period_ms,
            simulator=config.simulator,
            impl=config.impl,
            precision=config.precision,
        )
        return CalibrationConfig(**{**base, **overrides})

    def env_config(self) -> EnvConfig:
        return EnvConfig(
            window_ms=self.window_ms,
            state_period_ms=self.state_period_ms,
            simulator=self.simulator,
            impl=self.impl,
            precision=self.precision,
        )


@dataclass(frozen=True)
class Calibration:
    xi_beta_mv2: float
    healthy_beta_bar: np.ndarray
    pd_beta_bar: np.ndarray
    healthy_e_bar: np.ndarray
    pd_e_bar: np.ndarray
    config: CalibrationConfig
    fingerprint: str

    def summary(self) -> dict[str, Any]:
        """What a figure sidecar records about the threshold in force."""
        return {
            "xi_beta_mv2": self.xi_beta_mv2,
            "healthy_beta_bar_mean_mv2": float(self.healthy_beta_bar.mean()),
            "pd_beta_bar_mean_mv2": float(self.pd_beta_bar.mean()),
            "healthy_e_bar_mean": float(self.healthy_e_bar.mean()),
            "pd_e_bar_mean": float(self.pd_e_bar.mean()),
            "n_windows_per_condition": int(self.healthy_beta_bar.size),
            "config": dataclasses.asdict(self.config),
            "simulator_fingerprint": self.fingerprint,
        }


def brain_seconds(cfg: CalibrationConfig) -> float:
    """Simulated brain-seconds of a calibration: two groups × n_brains × (warm-up + n_windows) windows."""
    return 2 * cfg.n_brains * (1 + cfg.n_windows) * cfg.window_ms / 1000.0


def calibrate(cfg: CalibrationConfig, progress: bool | None = None) -> Calibration:
    """Run both groups (no DBS) and take the midpoint of their mean window β̄ (mdp.md §4); a progress bar in
    simulated brain-seconds unless ``progress`` is False (None: unless ``DBSOPE_QUIET``)."""
    from dbsope.config import progress as bar

    env_cfg = cfg.env_config()
    per_group = brain_seconds(cfg) / 2
    with bar(
        total=2 * per_group,
        desc=f"calibrating ξ_β ({cfg.simulator})",
        unit="brain-s",
        **({} if progress is None else {"disable": not progress}),
    ) as pbar:
        h = run_open_loop(env_cfg, "healthy", 0.0, cfg.n_brains, cfg.n_windows, cfg.seed)
        pbar.update(per_group)
        p = run_open_loop(env_cfg, "pd", 0.0, cfg.n_brains, cfg.n_windows, cfg.seed)
        pbar.update(per_group)
    xi = 0.5 * (float(h.beta_bar.mean()) + float(p.beta_bar.mean()))
    return Calibration(xi, h.beta_bar, p.beta_bar, h.e_bar, p.e_bar, cfg, simulator_fingerprint(cfg.simulator))


ARTIFACT_KIND = "xi_beta_calibration"


def code_version(cfg: CalibrationConfig) -> str:
    """The package version plus the simulator fingerprint: a changed simulator is a new artifact."""
    return simulated_code_version(cfg.simulator, cfg.precision)


_MEMO: dict[tuple[str, str], Calibration] = {}


def load_or_calibrate(
    cfg: CalibrationConfig | None = None, data_dir: str | Path | None = None, fresh: bool = False
) -> Calibration:
    """The calibration for ``cfg``: the ``dbsope.cache`` artifact (sha256-verified) if stored, else computed and
    stored (``windows.npz``: per-window ē and β̄ of both groups; ``calibration.json``: ξ_β and its summary)."""
    cfg = cfg or CalibrationConfig()
    memo_key = (str(paths.data_dir(data_dir)), cache.Cache(data_dir).key(ARTIFACT_KIND, cfg, code_version(cfg)))
    if not fresh and memo_key in _MEMO:
        return _MEMO[memo_key]

    def compute(out: Path) -> dict[str, Any]:
        if not config_quiet():
            print(
                f"dbsope: ξ_β is not calibrated for this environment ({cfg.simulator} simulator, "
                f"{cfg.window_ms:g} ms windows); simulating {brain_seconds(cfg):g} brain-seconds once and storing "
                f"the result in {cache.Cache(data_dir).root} (pass data_dir or set {paths.DATA_DIR_ENV} to choose "
                "where)",
                file=sys.stderr,
                flush=True,
            )
        cal = calibrate(cfg)
        cache.save_arrays(
            out / "windows.npz",
            {
                "healthy_beta_bar": cal.healthy_beta_bar,
                "pd_beta_bar": cal.pd_beta_bar,
                "healthy_e_bar": cal.healthy_e_bar,
                "pd_e_bar": cal.pd_e_bar,
            },
        )
        cache.save_json(out / "calibration.json", {**cal.summary(), "units": {"beta": "mV^2", "ei": "1"}})
        return {"xi_beta_mv2": cal.xi_beta_mv2}

    art = cache.get_or_compute(
        ARTIFACT_KIND, cfg, compute, fresh=fresh, data_dir=data_dir, code_version=code_version(cfg)
    )
    a, meta = art.arrays("windows.npz"), art.json("calibration.json")
    cal = Calibration(
        float(meta["xi_beta_mv2"]),
        a["healthy_beta_bar"],
        a["pd_beta_bar"],
        a["healthy_e_bar"],
        a["pd_e_bar"],
        cfg,
        meta["simulator_fingerprint"],
    )
    _MEMO[memo_key] = cal
    return cal


def calibrated_xi_beta(config: EnvConfig, data_dir: str | Path | None) -> float:
    """ξ_β (mV²) for an environment config: the default calibration for its window, simulator and implementation,
    loaded from (or computed into) ``data_dir`` (None: ``dbsope.paths.data_dir()``)."""
    return load_or_calibrate(CalibrationConfig.for_env(config), data_dir).xi_beta_mv2


def resolved_reward(config: EnvConfig, data_dir: str | Path | None) -> RewardConfig:
    """The config's reward settings with ξ_β filled in from the calibration artifact in ``data_dir`` (None: the
    default, ``dbsope.paths.data_dir``) when it is NaN; computed and stored there when missing (mdp.md §4)."""
    if np.isfinite(config.reward.xi_beta_mv2):
        return config.reward
    return replace(config.reward, xi_beta_mv2=calibrated_xi_beta(config, data_dir))
