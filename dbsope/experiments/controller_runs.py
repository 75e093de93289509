"""Closed-loop runs of the trained RL controllers measured window by window: the RL rows of Figs. 5 and 6.

The paper's Figs. 5-6 draw EI and β over time for the open-loop runs *and* for the RL pattern and RL frequency
controllers. ``controller_series`` runs a stored controller (``dbsope.agents.training``, target form: the DQN
greedy, the actor Gaussian-smoothed as in every evaluation, mdp.md §5) on the same PD brains as the open-loop
runs of ``dbsope.experiments.open_loop_runs`` (``episode_seeds(cfg.seed, cfg.n_brains)``): the MDP's warm-up window
without DBS, then ``cfg.n_windows`` windows of closed-loop control. The result is a ``WindowSeries`` like the open-loop
ones, stored as a ``dbsope.cache`` artifact of kind ``closed_loop_biomarkers`` keyed by the figure config and the
controller's checkpoint key.

Which controller: ``config_name=None`` picks the problem's controller with the best held-out return
(``training.best_controller``), so the figure shows the trained controller a user would deploy.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from dbsope import cache
from dbsope.agents import training as tr
from dbsope.config import to_dict
from dbsope.envs.calibration import resolved_reward
from dbsope.envs.core import make_env
from dbsope.envs.fingerprint import simulated_code_version
from dbsope.envs.open_loop import WindowSeries
from dbsope.envs.rewards import RewardConfig
from dbsope.envs.rollout import rollout
from dbsope.experiments.open_loop_runs import OpenLoopFigConfig, biomarker_table
from dbsope.problems import PROBLEMS

ARTIFACT_KIND = "closed_loop_biomarkers"
RL_ROWS: tuple[tuple[str, str], ...] = tuple((p.name, p.controller_label) for p in PROBLEMS.values())
"""(problem, label) of the RL rows of Figs. 5-6."""


def controller_series(
    fig: OpenLoopFigConfig,
    problem: str,
    config_name: str | None = None,
    training_profile: str = "paper",
    train_seed: int = 0,
    episode: int | None = None,
    *,
    data_dir: str | Path | None = None,
    train_if_missing: bool = False,
    fresh: bool = False,
) -> tuple[WindowSeries, dict[str, Any]]:
    """The biomarker windows of one trained controller on the figure's PD brains, and what identifies it
    (config name, episode, checkpoint key, mean pulse rate in Hz, thresholds in force). The controller is the one
    trained at ``fig.precision`` (a float32 figure draws the float32 training run's controllers).

    Raises ``dbsope.cache.CacheMiss`` when the controller is not stored and ``train_if_missing`` is False.
    """
    training = tr.training_config(training_profile, precision=fig.precision)
    agent, art = tr.resolve_controller(
        problem,
        config_name,
        training_profile,
        train_seed,
        episode,
        training=training,
        data_dir=data_dir,
        train_if_missing=train_if_missing,
    )
    name = art.config["config_name"]
    env_cfg = dataclasses.replace(
        tr.env_config(problem, training),
        horizon=fig.n_windows,
        window_ms=fig.window_ms,
        state_period_ms=fig.state_period_ms,
        impl=fig.impl,
        precision=fig.precision,
    )
    key_cfg = {"figure": to_dict(fig), "problem": problem, "checkpoint": art.key, "form": "target"}

    def compute(out: Path) -> dict[str, Any]:
        env = make_env(env_cfg, resolved_reward(env_cfg, data_dir))
        data = rollout(env, agent.policy("target"), fig.n_brains, seed=fig.seed, batch_size=fig.n_brains)
        cache.save_arrays(
            out / "series.npz",
            {
                "states": data.next_states,
                "warmup_states": data.states[:, 0],
                "seeds": data.seeds,
                "pulses_per_window": tr.pulses_per_window(env, data).astype(np.float64),
                "rewards": data.rewards,
            },
        )
        return {"simulated_brain_s": fig.n_brains * (fig.n_windows + env_cfg.warmup_windows) * fig.window_ms / 1e3}

    stored = cache.get_or_compute(
        ARTIFACT_KIND,
        key_cfg,
        compute,
        fresh=fresh,
        data_dir=data_dir,
        code_version=simulated_code_version("bgm", fig.precision),
    )
    a = stored.arrays("series.npz")
    pulse_hz = float(a["pulses_per_window"].mean() / (fig.window_ms / 1000.0))
    series = WindowSeries(
        "pd", pulse_hz, a["seeds"], a["states"], a["warmup_states"], fig.window_ms, fig.state_period_ms
    )
    info = {
        "problem": problem,
        "config_name": name,
        "episode": art.config["episode"],
        "checkpoint_key": art.key,
        "training_profile": training_profile,
        "pulse_hz_mean": pulse_hz,
        "return_discounted_mean": float(
            (a["rewards"] * env_cfg.gamma ** np.arange(a["rewards"].shape[1])).sum(1).mean()
        ),
        "reward_in_force": art.json("summary.json")["reward_in_force"],
    }
    return series, info


def controller_rows(
    fig: OpenLoopFigConfig,
    training_profile: str,
    *,
    train_seed: int = 0,
    data_dir: str | Path | None = None,
    train_if_missing: bool = False,
) -> tuple[dict[str, tuple[WindowSeries, dict[str, Any]]], dict[str, str]]:
    """The RL rows of Figs. 5-6 that can be drawn, and for each missing one why (e.g. the training command):
    a figure drawn from a partial ``data/`` keeps its open-loop rows and names what it lacks."""
    rows: dict[str, tuple[WindowSeries, dict[str, Any]]] = {}
    missing: dict[str, str] = {}
    for problem, _ in RL_ROWS:
        try:
            rows[problem] = controller_series(
                fig, problem, None, training_profile, train_seed, data_dir=data_dir, train_if_missing=train_if_missing
            )
        except (cache.CacheMiss, cache.ArtifactMissing) as e:
            missing[problem] = _not_stored(problem, training_profile, e)
    return rows, missing


def _not_stored(problem: str, training_profile: str, error: Exception) -> str:
    return f"not stored ({type(error).__name__}); train with `{tr.train_command(problem, training_profile)}`"


def rl_biomarker_table(
    rows: dict[str, tuple[WindowSeries, dict[str, Any]]], reward: RewardConfig
) -> list[dict[str, float | str | int]]:
    """``biomarker_table`` of the RL rows, each labelled with its problem, config and mean pulse rate."""
    table = biomarker_table([series for series, _ in rows.values()], reward)
    for row, (problem, (series, info)) in zip(table, rows.items()):
        row["condition"] = f"PD + RL {problem} ({info['config_name']}, {series.dbs_hz:.0f} Hz mean)"
    return table


CURVE_FIELDS: tuple[str, ...] = (
    "return_discounted",
    "return_undiscounted",
    "frac_r_a",
    "pulse_hz_mean",
    "e_bar_mean",
    "beta_bar_mean_mv2",
    "wall_s",
    "env_s",
)
"""The per-episode learning-curve fields shown and stored by Fig. 7's companion figure."""


def training_summaries(
    training_profile: str,
    *,
    train_seed: int = 0,
    data_dir: str | Path | None = None,
    train_if_missing: bool = False,
    precision: str = "float64",
) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """Per problem that is stored: the learning curves of its four configs (``CURVE_FIELDS`` per training
    episode) and the held-out evaluation of the final controllers next to the baselines
    (``training.evaluate_controllers``); and, per problem that is not, why. ``precision``: that of the training
    run (``TrainingConfig.precision``; "float32" reads the float32 replicate's controllers)."""
    training = tr.training_config(training_profile, precision=precision)
    out: dict[str, dict[str, Any]] = {}
    missing: dict[str, str] = {}
    for problem, _ in RL_ROWS:
        try:
            if train_if_missing and not tr.controllers_stored(
                problem, training_profile, train_seed, training=training, data_dir=data_dir
            ):
                tr.train_controllers(problem, None, training_profile, train_seed, training=training, data_dir=data_dir)
            curves = {}
            for name in tr.config_names(problem):
                curve = tr.learning_curve(
                    problem, name, None, training_profile, train_seed, training=training, data_dir=data_dir
                )
                curves[name] = {f: np.asarray(curve[f], dtype=np.float64).tolist() for f in CURVE_FIELDS if f in curve}
            evaluation = tr.evaluate_controllers(
                problem, training_profile, train_seed, training=training, data_dir=data_dir
            )
            out[problem] = {
                "curves": curves,
                "evaluation": evaluation["rows"],
                "best": tr.best_controller(problem, training_profile, train_seed, training=training, data_dir=data_dir),
            }
        except (cache.CacheMiss, cache.ArtifactMissing) as e:
            missing[problem] = _not_stored(problem, training_profile, e)
    return out, missing
