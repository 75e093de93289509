"""The independent tasks of stages 2-4 of Experiment 5.1 (behaviour data, ground truth, estimates), each on its
own ``SeedSequence`` stream of ``OPEBenchmarkConfig.seed``, and the environments they run in."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

from dbsope.agents import training as tr
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg
from dbsope.experiments.ope_benchmark.config import OPEBenchmarkConfig

DATA_STREAM, GT_STREAM, EST_STREAM, BOOT_STREAM = 51, 52, 53, 54
"""Spawn keys of the behaviour data, the ground-truth brains, the estimators and the bootstrap."""


def behaviour_env(cfg: OPEBenchmarkConfig, data_dir: str | Path | None) -> tg.EnvConfigT:
    """The environment of the behaviour data, ξ_β resolved from the calibration in ``data_dir``."""
    return tg.keyed_env(unresolved_env(cfg), data_dir)


def unresolved_env(cfg: OPEBenchmarkConfig) -> tg.EnvConfigT:
    return dataclasses.replace(tr.env_config(cfg.problem, cfg.training), horizon=cfg.behaviour_horizon)


def gt_steps(cfg: OPEBenchmarkConfig) -> int:
    """T_gt (15 at γ = 0.5 for both problems; the reward bound does not depend on ξ_β)."""
    return tg.truncation_steps(unresolved_env(cfg), cfg.gt_tolerance)


def ground_truth_env(cfg: OPEBenchmarkConfig, data_dir: str | Path | None) -> tg.EnvConfigT:
    return dataclasses.replace(behaviour_env(cfg, data_dir), horizon=gt_steps(cfg))


def policy_specs(
    cfg: OPEBenchmarkConfig, data_dir: str | Path | None = None
) -> tuple[list[tg.PolicySpec], list[tg.PolicySpec]]:
    """(20 targets, 4 behaviours) of the problem."""
    return tg.policy_specs(
        cfg.problem,
        cfg.training,
        cfg.train_seed,
        cfg.last_episode,
        cfg.behaviour_episode,
        cfg.mixture_weights,
        data_dir,
        cfg.behaviour_exploration,
        cfg.behaviour_periodic_weight,
    )


def behaviour_data_tasks(
    cfg: OPEBenchmarkConfig, behaviours: Sequence[tg.PolicySpec], data_dir: str | Path | None
) -> list[tg.BehaviourDataTask]:
    """One task per (repetition r, behaviour i), in (r, i) order; independent brains per task."""
    env = behaviour_env(cfg, data_dir)
    return [
        tg.BehaviourDataTask(env, spec, i, r, tg.stage_seed(cfg.seed, DATA_STREAM, r, i), cfg.n_behaviour_episodes)
        for r in range(cfg.n_repetitions)
        for i, spec in enumerate(behaviours)
    ]


def ground_truth_tasks(
    cfg: OPEBenchmarkConfig, policies: Sequence[tg.PolicySpec], data_dir: str | Path | None
) -> list[tg.GroundTruthTask]:
    """One task per policy, every one on the same brains (seed stream ``GT_STREAM``)."""
    env = ground_truth_env(cfg, data_dir)
    return [
        tg.GroundTruthTask(env, spec, tg.stage_seed(cfg.seed, GT_STREAM), cfg.n_gt_episodes, env.horizon)
        for spec in policies
    ]


def estimator_seed(cfg: OPEBenchmarkConfig, repetition: int) -> int:
    return tg.stage_seed(cfg.seed, EST_STREAM, repetition) % (2**31)


def estimate_tasks(
    cfg: OPEBenchmarkConfig,
    targets: Sequence[tg.PolicySpec],
    data_keys: Sequence[Sequence[str]],
    data_dir: str | Path | None,
) -> list[est.EstimateTask]:
    """One task per (family, repetition, data size), in that order; ``data_keys[r]`` = repetition r's data keys."""
    env, T_gt = behaviour_env(cfg, data_dir), gt_steps(cfg)
    return [
        est.EstimateTask(
            f,
            cfg.estimators.family_params(f),
            env,
            tuple(data_keys[r]),
            tuple(targets),
            k,
            T_gt,
            r,
            estimator_seed(cfg, r),
        )
        for f in cfg.families
        for r in range(cfg.n_repetitions)
        for k in cfg.data_sizes
    ]
