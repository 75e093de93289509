"""Fig. 7 of the paper: TH and GPi activity of a PD brain under the RL pattern and the RL frequency controller.

The simulation half of ``notebooks/fig07_controlled_activity.ipynb`` (plotting stays in the notebook). For each
problem a trained controller is loaded from its ``rl_checkpoint`` artifact (``dbsope.agents.training``; trained
first at the given training profile when missing and ``train_if_missing``), then one PD brain runs the MDP's
warm-up window without DBS and ``duration_ms`` of closed-loop control, window by window exactly as in
``dbsope.envs`` (state → policy → pulses for the next window), with full-rate voltages of the displayed cells.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dbsope import cache
from dbsope.agents import training as tr
from dbsope.config import KEY_NEUTRAL
from dbsope.envs.calibration import resolved_reward
from dbsope.envs.core import make_simulator
from dbsope.envs.rewards import window_means
from dbsope.envs.state import StateTracker
from dbsope.policy import Policy
from dbsope.problems import PROBLEMS, control_problem
from dbsope.versions import check_precision

ROWS: tuple[tuple[str, str], ...] = tuple((p.name, p.controller_label) for p in PROBLEMS.values())


@dataclass(frozen=True)
class ControlledActivityConfig:
    """Parameters of Fig. 7 (profiles in ``PROFILES``)."""

    training_profile: str
    """Which trained checkpoints to use: those of ``dbsope.agents.training.PROFILES[training_profile]``."""
    train_if_missing: bool
    """Train the two controllers at ``training_profile`` when their checkpoints are not stored (else an error)."""
    duration_ms: float = 4000.0
    """Controlled span shown (paper: 4 s = two 2-s windows), after the warm-up window."""
    pattern_config: str | None = None
    """Actor-critic config name; None: the one with the best held-out return (``training.best_controller``)."""
    frequency_config: str | None = None
    """DQN config name; None: the one with the best held-out return."""
    episode: int | None = None
    """Checkpoint after this many training episodes; None: the profile's last."""
    train_seed: int = 0
    brain_seed: int = 7
    policy_seed: int = 0
    """Seed of the controllers' own randomness (the pattern target's N(0, σ²I) score smoothing)."""
    th_cell: int = 0
    gpi_cell: int = 0
    trace_decimation: int = 100
    """Sidecar traces keep every 100th sample (1 ms)."""
    precision: Literal["float64", "float32"] = field(default="float64", metadata=KEY_NEUTRAL)
    """The BGM kernel's arithmetic of the brain shown and of the training run whose controllers are loaded
    (``TrainingConfig.precision``; float32 is the opt-in fast kernel)."""

    def __post_init__(self) -> None:
        check_precision(self.precision)
        if self.training_profile not in tr.PROFILES:
            raise ValueError(f"training_profile must be one of {sorted(tr.PROFILES)}, got {self.training_profile!r}")
        for name in ("th_cell", "gpi_cell"):
            if not 0 <= getattr(self, name) < 10:
                raise ValueError(f"{name} must be in 0..9, got {getattr(self, name)}")
        if self.duration_ms <= 0:
            raise ValueError(f"duration_ms must be > 0, got {self.duration_ms}")


PROFILES = {
    "smoke": {"training_profile": "smoke", "train_if_missing": True},
    "paper": {"training_profile": "paper", "train_if_missing": False},
}


def training_config(cfg: ControlledActivityConfig) -> tr.TrainingConfig:
    """The training run whose controllers Fig. 7 shows: ``cfg.training_profile`` at ``cfg.precision``."""
    return tr.training_config(cfg.training_profile, precision=cfg.precision)


def load_controllers(
    cfg: ControlledActivityConfig, data_dir: str | None = None
) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """The controllers of Fig. 7 as target-form Policies, with their checkpoint keys and last curve rows, and for
    each problem whose controller is not stored (and not trained here) the reason, so a figure drawn from a partial
    ``data/`` keeps the rows it has."""
    out: dict[str, dict[str, Any]] = {}
    missing: dict[str, str] = {}
    training = training_config(cfg)
    for problem, name in (("pattern", cfg.pattern_config), ("frequency", cfg.frequency_config)):
        try:
            agent, art = tr.resolve_controller(
                problem,
                name,
                cfg.training_profile,
                cfg.train_seed,
                cfg.episode,
                training=training,
                data_dir=data_dir,
                train_if_missing=cfg.train_if_missing,
            )
        except (cache.CacheMiss, cache.ArtifactMissing) as e:
            missing[problem] = (
                f"not stored ({type(e).__name__}); train with `{tr.train_command(problem, cfg.training_profile)}`"
            )
            continue
        out[problem] = {
            "policy": agent.policy("target"),
            "config_name": art.config["config_name"],
            "checkpoint_key": art.key,
            "episode": art.config["episode"],
            "curve": art.arrays("curve.npz"),
        }
    return out, missing


def simulate_controlled(
    problem: str, policy: Policy, cfg: ControlledActivityConfig, data_dir: str | Path | None
) -> dict[str, Any]:
    """One PD brain under ``policy``: warm-up window, then closed loop for ``duration_ms`` (whole windows); the
    reward in force is recorded with ξ_β from the calibration in ``data_dir``."""
    env_cfg = tr.env_config(problem, training_config(cfg))
    control = control_problem(problem)
    window_ms = env_cfg.window_ms
    n_windows = int(np.ceil(cfg.duration_ms / window_ms))
    sim = make_simulator(env_cfg, [cfg.brain_seed])
    tracker = StateTracker(1, state_period_ms=env_cfg.state_period_ms)
    warm = sim.run(window_ms, dbs_hz=0.0)
    s = tracker.update(warm)
    rng = np.random.default_rng(np.random.SeedSequence(cfg.policy_seed))
    cells = [f"th{cfg.th_cell}", f"gpi{cfg.gpi_cell}"]
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("t_ms", "th", "gpi", "smc", "dbs", "spk")}
    e_bars, beta_bars, freqs = [], [], []
    for _ in range(n_windows):
        a, _ = policy.act(s, rng)
        stimulus = control.stimulus(env_cfg, control.executed_actions(env_cfg, a))
        rec = sim.run(window_ms, **stimulus, record_voltages=cells)
        s = tracker.update(rec)
        e, b = window_means(s)
        e_bars.append(float(e[0]))
        beta_bars.append(float(b[0]))
        freqs.append(len(rec.dbs_onsets_ms[0]) / (window_ms / 1000.0))
        assert rec.voltages is not None and rec.t_full_ms is not None
        parts["t_ms"].append(rec.t_full_ms)
        parts["th"].append(rec.voltages[0, :, 0])
        parts["gpi"].append(rec.voltages[0, :, 1])
        parts["smc"].append(rec.smc_onsets_ms[0])
        parts["dbs"].append(rec.dbs_onsets_ms[0])
        t_sp, c_sp = rec.spike_times("th", 0)
        parts["spk"].append(t_sp[c_sp == cfg.th_cell])
    t = np.concatenate(parts["t_ms"])
    keep = t <= t[0] + cfg.duration_ms
    t_end = t[keep][-1]

    def clip(x: np.ndarray) -> np.ndarray:
        return x[x <= t_end]

    return {
        "t_ms": t[keep],
        "th_v_mv": np.concatenate(parts["th"])[keep],
        "gpi_v_mv": np.concatenate(parts["gpi"])[keep],
        "smc_onsets_ms": clip(np.concatenate(parts["smc"])),
        "dbs_onsets_ms": clip(np.concatenate(parts["dbs"])),
        "th_spikes_ms": clip(np.concatenate(parts["spk"])),
        "window_e_bar": e_bars,
        "window_beta_bar_mv2": beta_bars,
        "window_pulse_hz": freqs,
        "window_ms": window_ms,
        "reward_in_force": dataclasses.asdict(resolved_reward(env_cfg, data_dir)),
    }


def simulate_controlled_activity(
    cfg: ControlledActivityConfig, data_dir: str | None = None
) -> tuple[dict[str, Any], dict[str, str]]:
    """Per row of Fig. 7 (pattern, frequency) whose controller is stored: the controller's identity and its
    simulated activity; and the rows left out, with why. Raises ``CacheMiss`` when neither controller is stored."""
    ctrls, missing = load_controllers(cfg, data_dir)
    if not ctrls:
        raise cache.CacheMiss("no RL controller is stored: " + "; ".join(f"{k}: {v}" for k, v in missing.items()))
    out: dict[str, Any] = {}
    for problem, label in ROWS:
        if problem not in ctrls:
            continue
        c = ctrls[problem]
        sim = simulate_controlled(problem, c["policy"], cfg, data_dir)
        out[problem] = {
            "label": label,
            "config_name": c["config_name"],
            "episode": c["episode"],
            "checkpoint_key": c["checkpoint_key"],
            "curve": c["curve"],
            **sim,
        }
    return out, missing
