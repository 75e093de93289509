"""The Figs. 5-6 open-loop runs (paper §2.1.2, §3; mdp.md §2): healthy, PD without DBS and PD under periodic DBS at
45-180 Hz on the same brains, stored as one ``dbsope.cache`` artifact (kind ``open_loop_biomarkers``), and their
biomarker table. Each run is ``dbsope.envs.open_loop.run_open_loop``; the drawing is ``biomarker_figure``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from dbsope import cache
from dbsope.config import KEY_NEUTRAL
from dbsope.envs.core import EnvConfig
from dbsope.envs.fingerprint import simulated_code_version
from dbsope.envs.open_loop import WindowSeries, run_open_loop
from dbsope.envs.rewards import RewardConfig


def biomarker_table(series: list[WindowSeries], reward: RewardConfig) -> list[dict[str, float | str | int]]:
    """Per run: mean ± std over all brain-windows of ē and β̄, and the eq.-(4) rewards earned (mean, fractions)."""
    rows = []
    for s in series:
        r = s.rewards(reward)
        rows.append(
            {
                "condition": s.condition if s.dbs_hz == 0 else f"{s.condition} + {s.dbs_hz:g} Hz",
                "dbs_hz": s.dbs_hz,
                "n_windows": int(r.size),
                "e_bar_mean": float(s.e_bar.mean()),
                "e_bar_std": float(s.e_bar.std()),
                "beta_bar_mean_mv2": float(s.beta_bar.mean()),
                "beta_bar_std_mv2": float(s.beta_bar.std()),
                "reward_mean": float(r.mean()),
                "frac_r_a": float(np.mean(r == reward.r_a)),
                "frac_r_b": float(np.mean(r == reward.r_b)),
                "frac_r_c": float(np.mean(r == reward.r_c)),
            }
        )
    return rows


def format_table(rows: list[dict[str, float | str | int]]) -> str:
    """The biomarker table as Markdown."""
    lines = [
        "| run | windows | ē (mean ± std) | β̄ mV² (mean ± std) | mean reward (eq. 4) | r_a / r_b / r_c |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['condition']} | {r['n_windows']} | {r['e_bar_mean']:.3f} ± {r['e_bar_std']:.3f} | "
            f"{r['beta_bar_mean_mv2']:.2f} ± {r['beta_bar_std_mv2']:.2f} | {r['reward_mean']:.2f} | "
            f"{r['frac_r_a']:.0%} / {r['frac_r_b']:.0%} / {r['frac_r_c']:.0%} |"
        )
    return "\n".join(lines)


RUNS: tuple[tuple[str, str, float], ...] = (
    ("healthy", "healthy", 0.0),
    ("pd", "pd", 0.0),
    ("pd_45hz", "pd", 45.0),
    ("pd_90hz", "pd", 90.0),
    ("pd_130hz", "pd", 130.0),
    ("pd_180hz", "pd", 180.0),
)
"""(key, condition, periodic DBS Hz) of the open-loop runs behind Figs. 5-6 and the biomarker table."""
PLOTTED: tuple[str, ...] = ("healthy", "pd", "pd_45hz", "pd_180hz")
"""The curves of Figs. 5-6 (the paper's RL controllers are added by the controller notebooks)."""


@dataclass(frozen=True)
class OpenLoopFigConfig:
    n_brains: int
    n_windows: int
    """2-s windows per brain after the warm-up window."""
    seed: int = 2022
    window_ms: float = 2000.0
    state_period_ms: float = 100.0
    impl: Literal["kernel", "reference"] = "kernel"
    precision: Literal["float64", "float32"] = field(default="float64", metadata=KEY_NEUTRAL)
    """The BGM kernel's arithmetic of the figure's brains (``EnvConfig.precision``; float32 is the opt-in kernel)."""


FIG_PROFILES = {
    "smoke": {"n_brains": 2, "n_windows": 2},
    "paper": {"n_brains": 8, "n_windows": 10},
}
"""Paper profile: 8 brains × 20 s per run (issue: ≥ 8 brains × 20 s)."""


def open_loop_figure_runs(
    cfg: OpenLoopFigConfig, data_dir: str | Path | None = None, fresh: bool = False
) -> dict[str, WindowSeries]:
    """The six runs of ``RUNS`` (same brains in each), from the ``dbsope.cache`` artifact or simulated and stored."""
    env_cfg = EnvConfig(
        window_ms=cfg.window_ms, state_period_ms=cfg.state_period_ms, impl=cfg.impl, precision=cfg.precision
    )

    def compute(out: Path) -> dict[str, float]:
        arrays = {}
        for key, cond, f in RUNS:
            s = run_open_loop(env_cfg, cond, f, cfg.n_brains, cfg.n_windows, cfg.seed)
            arrays[f"{key}.states"], arrays[f"{key}.warmup_states"] = s.states, s.warmup_states
            arrays[f"{key}.seeds"] = s.seeds
        cache.save_arrays(out / "runs.npz", arrays)
        return {"simulated_brain_s": len(RUNS) * cfg.n_brains * (cfg.n_windows + 1) * cfg.window_ms / 1000.0}

    version = simulated_code_version("bgm", cfg.precision)
    art = cache.get_or_compute(
        "open_loop_biomarkers", cfg, compute, fresh=fresh, data_dir=data_dir, code_version=version
    )
    a = art.arrays("runs.npz")
    return {
        key: WindowSeries(
            cond,
            f,
            a[f"{key}.seeds"],
            a[f"{key}.states"],
            a[f"{key}.warmup_states"],
            cfg.window_ms,
            cfg.state_period_ms,
        )
        for key, cond, f in RUNS
    }


def with_warmup_series(s: WindowSeries) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, e, β) including the warm-up window: t from state_period to (W+1)·window, e and β (B, n)."""
    e, b = s.series()
    e = np.concatenate([s.warmup_states[:, 0], e], axis=1)
    b = np.concatenate([s.warmup_states[:, 1], b], axis=1)
    t_s = s.state_period_ms * np.arange(1, e.shape[1] + 1) / 1000.0
    return t_s, e, b
