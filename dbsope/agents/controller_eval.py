"""Stored RL controllers as policies, and their evaluation (paper §5.1, mdp.md §5-6; Must-show 2): a checkpoint
as a ``dbsope.policy`` Policy, its learning curve, the mean return / pulse frequency / ē / β̄ of the final
controllers next to open-loop references on held-out brains, and the best of them by that held-out return.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dbsope import cache
from dbsope.agents.checkpoints import controllers_stored, load_checkpoint
from dbsope.agents.train_loop import train_controllers
from dbsope.agents.training_setup import Agent, TrainingConfig, config_names, env_config, training_config
from dbsope.config import resolve, to_dict
from dbsope.data import Trajectories
from dbsope.envs.calibration import resolved_reward
from dbsope.envs.core import DBSEnv, make_env
from dbsope.envs.rewards import qoc_reward, window_means
from dbsope.policy import Policy
from dbsope.problems import problem_of


def controller_policy(
    problem: str,
    config_name: str,
    episode: int | None = None,
    profile: str = "smoke",
    seed: int = 0,
    form: str = "target",
    *,
    training: TrainingConfig | None = None,
    data_dir: str | Path | None = None,
    train_if_missing: bool = False,
) -> Policy:
    """A stored controller as a ``dbsope.policy`` Policy (mdp.md §5).

    ``form``: "behaviour" (DQN ε-greedy ε = 0.1; actor + N(0, 0.1²I)) or "target" (DQN greedy; the same
    Gaussian-smoothed actor). E.g. μ_i = ``controller_policy(p, name, episode=10, form="behaviour")``.
    ``train_if_missing``: train (resuming) up to the profile's episodes when the checkpoint is not stored.
    """
    try:
        agent, _ = load_checkpoint(problem, config_name, episode, profile, seed, training=training, data_dir=data_dir)
    except cache.CacheMiss:
        if not train_if_missing:
            raise
        train_controllers(problem, [config_name], profile, seed, training=training, data_dir=data_dir)
        agent, _ = load_checkpoint(problem, config_name, episode, profile, seed, training=training, data_dir=data_dir)
    pol = agent.policy(form)
    pol.name = f"{config_name}@{episode or 'final'}"
    return pol


def learning_curve(
    problem: str,
    config_name: str,
    episode: int | None = None,
    profile: str = "smoke",
    seed: int = 0,
    *,
    training: TrainingConfig | None = None,
    data_dir: str | Path | None = None,
) -> dict[str, np.ndarray]:
    """The learning curve stored with a checkpoint (rows: episodes 1..episode; columns ``CURVE_FIELDS``)."""
    _, art = load_checkpoint(problem, config_name, episode, profile, seed, training=training, data_dir=data_dir)
    return art.arrays("curve.npz")


def evaluate_policy(
    env: DBSEnv, policy: Policy, n_episodes: int, seed: int, n_steps: int | None = None, batch_size: int = 8
) -> dict[str, float]:
    """Mean return (eq. 5, raw discounted and undiscounted), mean pulse frequency, ē and β̄ of ``policy``."""
    from dbsope.envs.rollout import rollout

    data = rollout(env, policy, n_episodes, seed=seed, batch_size=batch_size, n_steps=n_steps)
    e_bar, beta_bar = window_means(data.next_states)
    qoc = qoc_reward(e_bar, beta_bar, env.reward_config)
    pulses = pulses_per_window(env, data)
    return {
        "return_discounted": float(data.episode_returns().mean()),
        "return_discounted_std": float(data.episode_returns().std()),
        "return_undiscounted": float(data.rewards.sum(axis=1).mean()),
        "qoc_return_discounted": float((qoc @ (env.config.gamma ** np.arange(qoc.shape[1]))).mean()),
        "pulse_hz_mean": float(np.mean(pulses) / (env.config.window_ms / 1000.0)),
        "e_bar_mean": float(e_bar.mean()),
        "beta_bar_mean_mv2": float(beta_bar.mean()),
        "frac_r_a": float(np.mean(qoc == env.reward_config.r_a)),
        "n_episodes": n_episodes,
        "n_steps": int(data.horizon),
    }


def pulses_per_window(env: DBSEnv, data: Trajectories) -> np.ndarray:
    """(episodes, steps): the DBS pulses each window of a rollout delivered."""
    return problem_of(env).pulses_per_window(env.config, data.actions, data.executed_actions)


def baseline_policies() -> dict[str, Policy]:
    """The open-loop references of Must-show 2 on the frequency MDP: no DBS, periodic 45 Hz and 180 Hz."""
    from dbsope.agents.open_loop import NoStimulation, PeriodicFrequency

    return {
        "no DBS": NoStimulation(),
        "periodic 45 Hz": PeriodicFrequency(45.0),
        "periodic 180 Hz": PeriodicFrequency(180.0),
    }


@dataclass(frozen=True)
class EvaluationConfig:
    """Sizes of the final-controller evaluation of Must-show 2 (mdp.md §6: T_gt = 15 steps bounds the γ = 0.5 tail
    of the return by 1e-4)."""

    n_episodes: int = 10
    n_steps: int = 15
    seed: int = 20221
    """Seed of the evaluation brains (distinct from every training brain: those use spawn key 7)."""
    batch_size: int = 10


EVALUATION_PROFILES = {
    "smoke": {"n_episodes": 1, "n_steps": 1, "batch_size": 1},
    "paper": {},
}
"""Evaluation sizes per training profile (paper: the ``EvaluationConfig`` defaults)."""


def evaluation_config(profile: str) -> EvaluationConfig:
    """The evaluation sizes that go with a training profile (the defaults for a profile not listed)."""
    if profile not in EVALUATION_PROFILES:
        return EvaluationConfig()
    return resolve(EvaluationConfig, EVALUATION_PROFILES, profile)


def evaluate_controllers(
    problem: str,
    profile: str = "smoke",
    seed: int = 0,
    episode: int | None = None,
    *,
    evaluation: EvaluationConfig | None = None,
    training: TrainingConfig | None = None,
    data_dir: str | Path | None = None,
    fresh: bool = False,
) -> dict[str, Any]:
    """Mean return, mean pulse frequency, ē and β̄ of each of the problem's four stored controllers (target
    form) next to no DBS, periodic 45 Hz and 180 Hz, on the same evaluation brains; a cached ``rl_evaluation``
    artifact (``evaluation.json``) whose config names the evaluated checkpoints."""
    evaluation = evaluation or evaluation_config(profile)
    training = training or training_config(profile)
    env_cfg = env_config(problem, training)
    names = config_names(problem)
    policies: dict[str, Policy] = {}
    keys: dict[str, str] = {}
    for name in names:
        agent, art = load_checkpoint(problem, name, episode, profile, seed, training=training, data_dir=data_dir)
        policies[name], keys[name] = agent.policy("target"), art.key
    key_cfg = {"problem": problem, "checkpoints": keys, "evaluation": to_dict(evaluation)}

    def compute(out: Path) -> dict[str, Any]:
        horizon = max(env_cfg.horizon, evaluation.n_steps)
        env = make_env(dataclasses.replace(env_cfg, horizon=horizon), resolved_reward(env_cfg, data_dir))
        freq_cfg = dataclasses.replace(env_config("frequency", training), horizon=horizon)
        freq_env = make_env(freq_cfg, resolved_reward(freq_cfg, data_dir))
        rows: dict[str, Any] = {}
        for name, pol in policies.items():
            rows[name] = evaluate_policy(
                env, pol, evaluation.n_episodes, evaluation.seed, evaluation.n_steps, evaluation.batch_size
            )
        for name, pol in baseline_policies().items():
            rows[name] = {
                **evaluate_policy(
                    freq_env, pol, evaluation.n_episodes, evaluation.seed, evaluation.n_steps, evaluation.batch_size
                ),
                "note": "frequency MDP (eq. 13 reward, C = 0.002/Hz); qoc_return_discounted is eq. 4",
            }
        cache.save_json(
            out / "evaluation.json",
            {
                "problem": problem,
                "rows": _finite_rows(rows),
                "checkpoints": keys,
                "reward_in_force": to_dict(env.reward_config),
                "evaluation": to_dict(evaluation),
                "units": {"returns": "raw discounted sums, gamma 0.5", "pulse_hz_mean": "Hz", "beta": "mV^2"},
            },
        )
        return {"n_policies": len(rows)}

    art = cache.get_or_compute("rl_evaluation", key_cfg, compute, fresh=fresh, data_dir=data_dir)
    return art.json("evaluation.json")


def resolve_controller(
    problem: str,
    config_name: str | None = None,
    profile: str = "smoke",
    seed: int = 0,
    episode: int | None = None,
    *,
    training: TrainingConfig | None = None,
    data_dir: str | Path | None = None,
    train_if_missing: bool = False,
) -> tuple[Agent, cache.Artifact]:
    """The stored controller ``config_name`` (None: ``best_controller``) and its checkpoint artifact, trained first
    when missing and ``train_if_missing`` (all four configs when the best one is asked for). ``training``: the
    training run whose checkpoints are meant (default: the profile's, float64; pass ``training_config(profile,
    precision="float32")`` for the float32 replicate's controllers). Raises ``CacheMiss`` (or ``ArtifactMissing``
    in cached-only mode) when it is not stored and not trained here."""
    needed = None if config_name is None else [config_name]
    if train_if_missing and not controllers_stored(
        problem, profile, seed, episode, needed, training=training, data_dir=data_dir
    ):
        train_controllers(problem, needed, profile, seed, training=training, data_dir=data_dir)
    name = config_name or best_controller(problem, profile, seed, episode, training=training, data_dir=data_dir)
    return load_checkpoint(problem, name, episode, profile, seed, training=training, data_dir=data_dir)


def best_controller(
    problem: str,
    profile: str = "smoke",
    seed: int = 0,
    episode: int | None = None,
    *,
    evaluation: EvaluationConfig | None = None,
    training: TrainingConfig | None = None,
    data_dir: str | Path | None = None,
) -> str:
    """The config name of the problem's stored controller with the largest held-out discounted return
    (``evaluate_controllers``: evaluation brains never used in training, so no selection on training data)."""
    rows = evaluate_controllers(
        problem, profile, seed, episode, evaluation=evaluation, training=training, data_dir=data_dir
    )["rows"]
    return max(config_names(problem), key=lambda n: rows[n]["return_discounted"])


def _finite_rows(rows: dict[str, Any]) -> dict[str, Any]:
    return {
        k: {f: (None if isinstance(v, float) and not math.isfinite(v) else v) for f, v in r.items()}
        for k, r in rows.items()
    }
