"""Open-loop runs measured window by window with the MDP's biomarkers (mdp.md §2): the simulation behind the ξ_β
calibration (``dbsope.envs.calibration``) and the Figs. 5-6 runs (``dbsope.experiments.open_loop_runs``). Periodic DBS
at any frequency (e.g. 130 Hz, not one of the 13 actions)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbsope.envs.core import EnvConfig, make_simulator
from dbsope.envs.rewards import RewardConfig, qoc_reward, window_means
from dbsope.envs.seeding import episode_seeds
from dbsope.envs.state import StateTracker


@dataclass(frozen=True)
class WindowSeries:
    """States of consecutive windows of B brains under one open-loop stimulation."""

    condition: str
    dbs_hz: float
    seeds: np.ndarray
    """(B,) brain seeds."""
    states: np.ndarray
    """(B, W, 2, l) float32: e(t) and β(t) of windows 1..W after the warm-up window (window 0)."""
    warmup_states: np.ndarray
    """(B, 2, l): the warm-up window (no stimulation), s_0 of an episode."""
    window_ms: float
    state_period_ms: float

    @property
    def e_bar(self) -> np.ndarray:
        return window_means(self.states)[0]

    @property
    def beta_bar(self) -> np.ndarray:
        return window_means(self.states)[1]

    def series(self) -> tuple[np.ndarray, np.ndarray]:
        """(e, β), each (B, W·n): the biomarkers over time after the warm-up."""
        B, W, _, n = self.states.shape
        return self.states[:, :, 0, :].reshape(B, W * n), self.states[:, :, 1, :].reshape(B, W * n)

    def rewards(self, reward: RewardConfig) -> np.ndarray:
        """(B, W) eq.-(4) reward of every window."""
        return qoc_reward(self.e_bar, self.beta_bar, reward)


def run_open_loop(
    config: EnvConfig, condition: str, dbs_hz: float, n_brains: int, n_windows: int, seed: int
) -> WindowSeries:
    """Warm-up window without DBS, then ``n_windows`` windows of periodic ``dbs_hz`` (0 = none) for brains
    ``episode_seeds(seed, n_brains)`` of ``condition``. Windows, state period and simulator come from ``config``."""
    if n_windows < 1 or n_brains < 1:
        raise ValueError(f"n_windows and n_brains must be >= 1, got {n_windows}, {n_brains}")
    seeds = episode_seeds(seed, n_brains)
    sim = make_simulator(config, seeds, condition=condition)
    tracker = StateTracker(n_brains, state_period_ms=config.state_period_ms)
    warm = tracker.update(sim.run(config.window_ms, dbs_hz=0.0))
    states = np.stack([tracker.update(sim.run(config.window_ms, dbs_hz=float(dbs_hz))) for _ in range(n_windows)], 1)
    return WindowSeries(condition, float(dbs_hz), seeds, states, warm, config.window_ms, config.state_period_ms)
