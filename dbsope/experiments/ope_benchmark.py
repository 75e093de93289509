"""Experiment 5.1 of Gao et al. (ICCPS 2022), Figs. 9-10: offline evaluation of 20 target controllers per control
problem (mdp.md §6; ope.md). The pipeline behind ``notebooks/fig09_ope_pattern.ipynb`` and
``notebooks/fig10_ope_frequency.ipynb``, as functions over one ``OPEBenchmarkConfig``; every expensive stage is a
``dbsope.cache`` artifact, so a run resumes stage by stage and ``make figures`` (cached-only) never simulates:

1. controllers (``rl_checkpoint``, ``dbsope.agents.training``): 4 configs trained ``training.n_episodes`` episodes;
   targets π_i = the last checkpoint, behaviours μ_i = the ``behaviour_episode`` checkpoint, + 16 synthetic
   targets (eq. 26) → 20 targets (``ope_targets.policy_specs``);
2. behaviour data (``ope_behaviour_data``): ``n_repetitions`` × 4 behaviours × ``n_behaviour_episodes`` episodes of
   ``behaviour_horizon`` steps, exact log-propensities; one task per (repetition, behaviour);
3. ground truth (``ope_ground_truth``): each target (and each behaviour, for the paper's summary) for
   ``n_gt_episodes`` BGM episodes truncated at T_gt (mdp.md §6), one task per policy, common brains;
4. estimates (``ope_estimates``): every estimator family × repetition × data size k ∈ ``data_sizes`` (the first k
   episodes of each behaviour, |ρ^μ| = 4·k·T), one task each (``ope_estimates``);
5. metric tables (``ope_metrics``): RMSE, MAE, Spearman ρ, regret@1 over the 20 targets per repetition, mean ± std
   over repetitions, bootstrap CIs over targets; the ground-truth summary beside the paper's; the paper's claims.

Stages 2-4 are lists of independent tasks mapped with ``dbsope.parallel.map_cached`` on any executor (in-process,
local processes, Dask: the data directory must then be shared). One call runs a whole problem::

    from dbsope.experiments.ope_benchmark import benchmark_config, run_benchmark
    result = run_benchmark(benchmark_config("pattern", "paper"), executor=ex)     # hours at the paper profile
    result.tables["methods"]["dlmdp"]["rmse"]["mean"]                              # one value per data size

or from a shell: ``python -m dbsope.experiments.ope_benchmark --problem both --profile paper --train-if-missing
--backend dask --scheduler tcp://host:8786`` (``-p FIELD=JSON`` overrides a config field, e.g. ``-p
behaviour_episode=5`` if the targets' true values do not spread widely enough; the run prints that check).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np

from dbsope import cache, parallel, paths
from dbsope.agents import training as tr
from dbsope.agents.mixture import MIXTURE_WEIGHTS
from dbsope.config import KEY_NEUTRAL, resolve, to_dict
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg
from dbsope.ope import metrics

METRICS_KIND = "ope_metrics"
METRICS_FILE = "metrics.json"
METRIC_NAMES: tuple[str, ...] = ("rmse", "mae", "spearman", "regret_at_1")
BOOTSTRAPPED: tuple[str, ...] = ("rmse", "spearman")
"""The metrics of the figures, which get bootstrap CIs over targets."""
_DATA, _GT, _EST, _BOOT = 51, 52, 53, 54

PAPER_GROUND_TRUTH: dict[str, dict[str, dict[str, float]]] = {
    "pattern": {"targets": {"mean": -0.51, "max": 1.56, "min": -1.59, "std": 0.93},
                "behaviours": {"mean": -0.91, "max": 0.83, "min": -1.52, "std": 1.0}},
    "frequency": {"targets": {"mean": 2.14, "max": 3.65, "min": -0.78, "std": 1.42},
                  "behaviours": {"mean": -0.37, "max": 2.08, "min": -1.7, "std": 1.25}},
}  # fmt: skip
"""The paper's ground-truth summaries (§5.1.1-5.1.2, γ = 0.5)."""


@dataclass(frozen=True)
class OPEBenchmarkConfig:
    """Everything Experiment 5.1 of one problem depends on (profiles in ``PROFILES``; mdp.md §6)."""

    problem: Literal["pattern", "frequency"]
    training: tr.TrainingConfig
    """The controllers' training run (paper: 4 configs × 50 episodes × 200 steps on the BGM)."""
    train_if_missing: bool
    """Train the controllers when a stage needs them and their checkpoints are not stored (else an error)."""
    behaviour_episode: int = 10
    """μ_i = the checkpoint after this many training episodes (paper: 10)."""
    target_episode: int | None = None
    """π_i = the checkpoint after this many episodes; None: the training run's last (paper: 50)."""
    behaviour_exploration: float | None = None
    """μ_i's exploration: ε of the ε-greedy DQN (frequency) or σ of the actor's score noise (pattern); None: the
    agents' own (0.1, mdp.md §5). The paper-profile frequency run sets ε = 1 (``PROBLEM_SETTINGS``, README
    "Constants")."""
    mixture_weights: tuple[float, ...] = MIXTURE_WEIGHTS
    behaviour_periodic_weight: float = field(default=0.0, metadata=KEY_NEUTRAL)
    """Pattern only: μ_i = w·(periodic 45 Hz + score noise) + (1 − w)·checkpoint (``tg.PolicySpec``); 0: the
    checkpoint alone. The paper-profile pattern run sets w = 0.8 (``PROBLEM_SETTINGS``, README "Constants")."""
    n_repetitions: int = 3
    n_behaviour_episodes: int = 15
    behaviour_horizon: int = 200
    data_sizes: tuple[int, ...] = (3, 6, 9, 12, 15)
    """Episodes per behaviour of each data size (|ρ^μ| = 4 · k · behaviour_horizon)."""
    n_gt_episodes: int = 50
    gt_tolerance: float = 1e-4
    """T_gt = the smallest T with γ^T·max|r|/(1 − γ) ≤ gt_tolerance (mdp.md §6)."""
    families: tuple[str, ...] = est.FAMILIES
    estimators: est.EstimatorSettings = field(default_factory=est.EstimatorSettings)
    n_bootstrap: int = 2000
    train_seed: int = 0
    seed: int = 0
    """Seed of the behaviour data, the ground-truth brains, the estimators and the bootstrap (SeedSequence streams)."""

    def __post_init__(self) -> None:
        if self.problem not in tr.PROBLEMS:
            raise ValueError(f"problem must be one of {list(tr.PROBLEMS)}, got {self.problem!r}")
        last = self.training.n_episodes
        target = last if self.target_episode is None else self.target_episode
        if not 1 <= self.behaviour_episode < target <= last:
            raise ValueError(f"need 1 <= behaviour_episode ({self.behaviour_episode}) < target_episode ({target}) "
                             f"<= training.n_episodes ({last})")  # fmt: skip
        for name in ("n_repetitions", "n_behaviour_episodes", "behaviour_horizon", "n_gt_episodes", "n_bootstrap"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_gt_episodes < 2:
            raise ValueError(f"n_gt_episodes must be >= 2 (for a standard error), got {self.n_gt_episodes}")
        if not self.data_sizes or any(not 1 <= k <= self.n_behaviour_episodes for k in self.data_sizes) or \
                list(self.data_sizes) != sorted(set(self.data_sizes)):
            raise ValueError(f"data_sizes must be increasing episode counts in [1, n_behaviour_episodes="
                             f"{self.n_behaviour_episodes}], got {self.data_sizes}")  # fmt: skip
        for f in self.families:
            est.check_family(f)
        tg.check_exploration(self.problem, self.behaviour_exploration)
        tg.check_periodic_weight(self.problem, self.behaviour_periodic_weight)
        if not self.gt_tolerance > 0:
            raise ValueError(f"gt_tolerance must be > 0, got {self.gt_tolerance}")

    @property
    def last_episode(self) -> int:
        return self.training.n_episodes if self.target_episode is None else self.target_episode

    @property
    def methods(self) -> list[str]:
        return [m for f in self.families for m in est.FAMILY_METHODS[f]]


PROFILES = {
    "smoke": {
        "training": {"n_episodes": 2, "horizon": 3, "simulator": "synthetic"}, "train_if_missing": True,
        "behaviour_episode": 1, "n_repetitions": 2, "n_behaviour_episodes": 3, "behaviour_horizon": 4,
        "data_sizes": (1, 2, 3), "n_gt_episodes": 2, "gt_tolerance": 0.05, "n_bootstrap": 20,
        "estimators": {"dlmdp_steps": 20, "dlmdp_batch_size": 32, "dlmdp_eval_every": 10, "model_rollouts": 3,
                       "deis_steps": 4, "deis_batch_size": 32, "fqe_iterations": 2, "fqe_steps_per_iteration": 3,
                       "fqe_batch_size": 32, "fqe_action_samples": 2, "plus_steps": 20, "plus_eval_every": 10,
                       "plus_rollouts": 10},
    },
    "paper": {"training": {"n_episodes": 50, "horizon": 200}, "train_if_missing": False},
}  # fmt: skip
"""``smoke``: the whole pipeline in seconds on the synthetic stand-in simulator (tiny sizes); ``paper``: mdp.md §6."""


PROBLEM_SETTINGS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {"frequency": {"behaviour_exploration": 1.0}, "pattern": {"behaviour_periodic_weight": 0.8}},
}  # fmt: skip
"""Per-(profile, problem) settings on top of ``PROFILES``. At the paper profile the checkpoints' own behaviour forms
would leave the 20 targets within noise of each other, so frequency logs its behaviour data with ε = 1 (then
π_{i,c} is the ε-greedy π_i with ε = 1 − c) and pattern mixes the periodic 45 Hz pattern into μ_i with weight 0.8.
The previews behind both choices are in the README (its section "Constants the paper does not give")."""


def benchmark_config(problem: str, profile: str = "smoke", **overrides: Any) -> OPEBenchmarkConfig:
    """The config of ``problem`` at ``profile`` with per-field overrides (None: from the profile and
    ``PROBLEM_SETTINGS``)."""
    given = {k: v for k, v in overrides.items() if v is not None}  # None must not hide a PROBLEM_SETTINGS value
    settings = PROBLEM_SETTINGS.get(profile, {}).get(problem, {})
    return resolve(OPEBenchmarkConfig, PROFILES, profile, overrides={**settings, **given, "problem": problem})


# ---------------------------------------------------------------------------------------------------- stage tasks
def behaviour_env(cfg: OPEBenchmarkConfig, data_dir: str | Path | None) -> tg.EnvConfigT:
    """The environment of the behaviour data, ξ_β resolved from the calibration in ``data_dir``."""
    return tg.keyed_env(_unresolved_env(cfg), data_dir)


def _unresolved_env(cfg: OPEBenchmarkConfig) -> tg.EnvConfigT:
    return dataclasses.replace(tr.env_config(cfg.problem, cfg.training), horizon=cfg.behaviour_horizon)


def gt_steps(cfg: OPEBenchmarkConfig) -> int:
    """T_gt (15 at γ = 0.5 for both problems; the reward bound does not depend on ξ_β)."""
    return tg.truncation_steps(_unresolved_env(cfg), cfg.gt_tolerance)


def ground_truth_env(cfg: OPEBenchmarkConfig, data_dir: str | Path | None) -> tg.EnvConfigT:
    return dataclasses.replace(behaviour_env(cfg, data_dir), horizon=gt_steps(cfg))


def policy_specs(cfg: OPEBenchmarkConfig, data_dir: str | Path | None = None
                 ) -> tuple[list[tg.PolicySpec], list[tg.PolicySpec]]:
    """(20 targets, 4 behaviours) of the problem."""
    return tg.policy_specs(cfg.problem, cfg.training, cfg.train_seed, cfg.last_episode, cfg.behaviour_episode,
                           cfg.mixture_weights, data_dir, cfg.behaviour_exploration,
                           cfg.behaviour_periodic_weight)  # fmt: skip


def behaviour_data_tasks(cfg: OPEBenchmarkConfig, behaviours: Sequence[tg.PolicySpec],
                         data_dir: str | Path | None) -> list[tg.BehaviourDataTask]:
    """One task per (repetition r, behaviour i), in (r, i) order; independent brains per task."""
    env = behaviour_env(cfg, data_dir)
    return [tg.BehaviourDataTask(env, spec, i, r, tg.stage_seed(cfg.seed, _DATA, r, i), cfg.n_behaviour_episodes)
            for r in range(cfg.n_repetitions) for i, spec in enumerate(behaviours)]  # fmt: skip


def ground_truth_tasks(cfg: OPEBenchmarkConfig, policies: Sequence[tg.PolicySpec],
                       data_dir: str | Path | None) -> list[tg.GroundTruthTask]:
    """One task per policy, every one on the same brains (seed stream ``_GT``)."""
    env = ground_truth_env(cfg, data_dir)
    return [tg.GroundTruthTask(env, spec, tg.stage_seed(cfg.seed, _GT), cfg.n_gt_episodes, env.horizon)
            for spec in policies]  # fmt: skip


def estimator_seed(cfg: OPEBenchmarkConfig, repetition: int) -> int:
    return tg.stage_seed(cfg.seed, _EST, repetition) % (2**31)


def estimate_tasks(cfg: OPEBenchmarkConfig, targets: Sequence[tg.PolicySpec], data_keys: Sequence[Sequence[str]],
                   data_dir: str | Path | None) -> list[est.EstimateTask]:
    """One task per (family, repetition, data size), in that order; ``data_keys[r]`` = repetition r's data keys."""
    env, T_gt = behaviour_env(cfg, data_dir), gt_steps(cfg)
    return [est.EstimateTask(f, cfg.estimators.family_params(f), env, tuple(data_keys[r]), tuple(targets), k, T_gt, r,
                             estimator_seed(cfg, r))
            for f in cfg.families for r in range(cfg.n_repetitions) for k in cfg.data_sizes]  # fmt: skip


# ---------------------------------------------------------------------------------------------------- the run
@dataclass
class BenchmarkResult:
    """What Figs. 9-10 and their sidecars need (returns: raw discounted sums, γ = 0.5)."""

    config: OPEBenchmarkConfig
    target_names: list[str]
    target_roles: list[str]
    truths: np.ndarray
    """(K,) ground-truth J(π_k)."""
    truth_stderr: np.ndarray
    behaviour_names: list[str]
    behaviour_truths: np.ndarray
    n_tuples: list[int]
    """|ρ^μ| of each data size."""
    estimates: dict[str, np.ndarray]
    """method → (repetitions, data sizes, K) estimates."""
    tables: dict[str, Any]
    ground_truth_summary: dict[str, Any]
    claims: list[dict[str, Any]]
    costs: dict[str, Any]
    keys: dict[str, Any]
    reward_in_force: dict[str, Any]
    """The reward of the ground-truth environment, ξ_β resolved from the run's calibration."""

    def sidecar(self) -> dict[str, Any]:
        """Every number of the figure, JSON-able."""
        return {
            "config": to_dict(self.config), "targets": self.target_names, "target_roles": self.target_roles,
            "ground_truth": _finite(self.truths), "ground_truth_stderr": _finite(self.truth_stderr),
            "behaviours": self.behaviour_names, "behaviour_ground_truth": _finite(self.behaviour_truths),
            "n_tuples": self.n_tuples, "estimates": {m: _finite(v) for m, v in self.estimates.items()},
            "estimates_axes": ["repetition", "data size", "target"], "tables": self.tables,
            "ground_truth_summary": self.ground_truth_summary, "paper_claims": self.claims, "costs": self.costs,
            "artifact_keys": self.keys,
            "reward_in_force": self.reward_in_force,
            "units": "returns: raw discounted sums sum_t gamma^t r_t (gamma 0.5), never per-step normalised",
        }  # fmt: skip


def run_benchmark(cfg: OPEBenchmarkConfig, data_dir: str | Path | None = None,
                  executor: parallel.Executor | None = None, *, batch_size: int = 8) -> BenchmarkResult:
    """Experiment 5.1 for ``cfg.problem``: every stage loaded from the cache or computed (on ``executor``, default
    in-process, one thread per task) and stored; only what is missing is computed, and a stage whose outputs are all stored is never
    loaded (e.g. behaviour data once every estimate exists). In cached-only mode a missing artifact raises
    ``dbsope.cache.ArtifactMissing`` before anything runs. ``batch_size``: brains per simulator call (the results
    do not depend on it)."""
    root = str(paths.data_dir(data_dir))
    store = cache.Cache(root)
    targets, behaviours = policy_specs(cfg, root)
    data_tasks = behaviour_data_tasks(cfg, behaviours, root)
    gt_tasks = ground_truth_tasks(cfg, [*targets, *behaviours], root)
    data_version = tg.simulation_code_version(data_tasks[0].env)
    data_keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, data_version) for t in data_tasks]
    n_b = len(behaviours)
    est_tasks = estimate_tasks(cfg, targets, [data_keys[r * n_b:(r + 1) * n_b] for r in range(cfg.n_repetitions)],
                               root)
    est_versions = {f: est.estimator_code_version(f) for f in cfg.families}
    est_keys = [store.key(est.ESTIMATES_KIND, t, est_versions[t.family]) for t in est_tasks]
    gt_version = tg.simulation_code_version(gt_tasks[0].env)
    gt_keys = [store.key(tg.GROUND_TRUTH_KIND, t, gt_version) for t in gt_tasks]

    est_missing = [k for k in est_keys if not _stored(store, est.ESTIMATES_KIND, k)]
    gt_missing = [k for k in gt_keys if not _stored(store, tg.GROUND_TRUTH_KIND, k)]
    data_missing = [k for k in data_keys if not _stored(store, tg.BEHAVIOUR_DATA_KIND, k)] if est_missing else []
    if cache.cached_only() and (est_missing or gt_missing or data_missing):
        raise cache.ArtifactMissing(
            f"cached-only: {cfg.problem} Experiment 5.1 lacks {len(gt_missing)} ground-truth, {len(data_missing)} "
            f"behaviour-data and {len(est_missing)} estimate artifacts in {root}; run "
            f"`python -m dbsope.experiments.ope_benchmark --problem {cfg.problem} --profile paper --train-if-missing` "
            "first (hours; --backend processes/dask to scale out)")  # fmt: skip
    if gt_missing or data_missing:
        ensure_controllers(cfg, store)

    own = executor is None
    ex = executor or parallel.make_executor("inprocess", n_threads=1)
    try:
        if est_missing:
            parallel.map_cached(ex, tg.BEHAVIOUR_DATA_KIND,
                                functools.partial(tg.produce_behaviour_data, data_dir=root, batch_size=batch_size),
                                data_tasks, data_dir=root, code_version=data_version, desc="behaviour data",
                                cost=[t.brain_seconds for t in data_tasks], unit="brain-s")  # fmt: skip
        gt_arts = parallel.map_cached(ex, tg.GROUND_TRUTH_KIND,
                                      functools.partial(tg.produce_ground_truth, data_dir=root, batch_size=batch_size),
                                      gt_tasks, data_dir=root, code_version=gt_version, desc="ground truth",
                                      cost=[t.brain_seconds for t in gt_tasks], unit="brain-s")  # fmt: skip
        est_arts: list[cache.Artifact] = []
        for f in cfg.families:
            mine = [t for t in est_tasks if t.family == f]
            est_arts += parallel.map_cached(ex, est.ESTIMATES_KIND, functools.partial(est.produce_estimates, data_dir=root),
                                            mine, data_dir=root, code_version=est_versions[f], desc=f"estimates {f}")
    finally:
        if own:
            ex.close()
    return _assemble(cfg, store, targets, behaviours, data_tasks, gt_arts, est_tasks, est_arts)


def ensure_controllers(cfg: OPEBenchmarkConfig, store: cache.Cache) -> None:
    """Train the four controllers when a needed checkpoint (target or behaviour episode) is not stored."""
    names = tr.config_names(cfg.problem)
    missing = [n for n in names for ep in (cfg.behaviour_episode, cfg.last_episode)
               if not _stored(store, tr.ARTIFACT_KIND, tg.checkpoint_key(cfg.problem, n, cfg.training, cfg.train_seed,
                                                                           ep, store.root))]  # fmt: skip
    if not missing:
        return
    if not cfg.train_if_missing:
        raise cache.CacheMiss(f"controller checkpoints of {sorted(set(missing))} are not stored in {store.root}; train "
                              f"them with dbsope.agents.training.train_controllers({cfg.problem!r}, training="
                              f"{cfg.training}, seed={cfg.train_seed}) or set train_if_missing")  # fmt: skip
    with tg.task_threads(1):
        tr.train_controllers(cfg.problem, seed=cfg.train_seed, training=dataclasses.replace(
            cfg.training, n_episodes=cfg.last_episode), data_dir=store.root)  # fmt: skip


def _stored(store: cache.Cache, kind: str, key: str) -> bool:
    return (store.artifact_dir(kind, key) / cache.META_NAME).is_file()


# ---------------------------------------------------------------------------------------------------- assembly
def _assemble(cfg: OPEBenchmarkConfig, store: cache.Cache, targets: list[tg.PolicySpec],
              behaviours: list[tg.PolicySpec], data_tasks: list[tg.BehaviourDataTask],
              gt_arts: list[cache.Artifact], est_tasks: list[est.EstimateTask],
              est_arts: list[cache.Artifact]) -> BenchmarkResult:
    K = len(targets)
    gt = [a.json("summary.json") for a in gt_arts]
    truths = np.array([g["value"] for g in gt[:K]])
    stderr = np.array([g["stderr"] for g in gt[:K]])
    b_truths = np.array([g["value"] for g in gt[K:]])
    R, S = cfg.n_repetitions, len(cfg.data_sizes)
    estimates = {m: np.full((R, S, K), np.nan) for m in cfg.methods}
    est_costs: dict[str, list[float]] = {f: [] for f in cfg.families}
    for task, art in zip(est_tasks, est_arts):
        doc = art.json(est.ESTIMATES_FILE)
        s = cfg.data_sizes.index(task.episodes_per_behaviour)
        for m, vals in doc["values"].items():
            estimates[m][task.repetition, s] = np.asarray(vals, dtype=np.float64)
        est_costs[task.family].append(float(art.meta["stats"].get("wall_s", np.nan)))
    n_tuples = [len(behaviours) * k * cfg.behaviour_horizon for k in cfg.data_sizes]
    metric_cfg = {"problem": cfg.problem, "ground_truth": [a.key for a in gt_arts],
                  "estimates": [a.key for a in est_arts], "n_bootstrap": cfg.n_bootstrap, "seed": cfg.seed,
                  "data_sizes": list(cfg.data_sizes), "n_tuples": n_tuples}  # fmt: skip

    def compute(out: Path) -> dict[str, Any]:
        rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(_BOOT,)))
        tables = metric_tables(truths, estimates, n_tuples, cfg.n_bootstrap, rng)
        cache.save_json(out / METRICS_FILE, {
            "tables": tables, "claims": paper_claims(tables, cfg.data_sizes, n_tuples),
            "ground_truth_summary": ground_truth_summary(cfg.problem, truths, b_truths),
        })  # fmt: skip
        return {"n_methods": len(estimates)}

    met = cache.get_or_compute(METRICS_KIND, metric_cfg, compute, data_dir=store.root).json(METRICS_FILE)
    gt_env = ground_truth_env(cfg, store.root)
    returns = np.stack([a.arrays(tg.GROUND_TRUTH_FILE)["returns_discounted"] for a in gt_arts[:K]])
    summary = {**met["ground_truth_summary"], "ranking_reliability": ranking_reliability(returns),
               "T_gt": gt_env.horizon, "tail_bound": tg.tail_bound(gt_env, gt_env.horizon),
               "n_gt_episodes": cfg.n_gt_episodes,
               "truncation_note": (f"ground-truth rollouts stop at T_gt = {gt_env.horizon} steps: the discounted tail "
                                   f"gamma^T max|r|/(1-gamma) <= {tg.tail_bound(gt_env, gt_env.horizon):.2g} "
                                   f"(mdp.md §6), exact to that bound")}  # fmt: skip
    costs = stage_costs(cfg, store, data_tasks, gt_arts, est_costs)
    keys = {"ground_truth": [a.key for a in gt_arts], "behaviour_data": [store.key(tg.BEHAVIOUR_DATA_KIND, t,
            tg.simulation_code_version(t.env)) for t in data_tasks], "estimates": [a.key for a in est_arts]}  # fmt: skip
    return BenchmarkResult(cfg, [t.name for t in targets], [t.role for t in targets], truths, stderr,
                           [b.name for b in behaviours], b_truths, n_tuples, estimates, met["tables"], summary,
                           met["claims"], costs, keys, dataclasses.asdict(gt_env.reward))  # fmt: skip


def metric_tables(truths: np.ndarray, estimates: dict[str, np.ndarray], n_tuples: Sequence[int], n_bootstrap: int,
                  rng: np.random.Generator) -> dict[str, Any]:
    """Per method and metric: per-repetition values (R, S), mean and std (ddof 1) over repetitions per data size,
    and, for ``BOOTSTRAPPED`` metrics, the 95 % bootstrap CI over targets of each repetition (ope.md §6)."""
    out: dict[str, Any] = {"n_tuples": list(n_tuples), "methods": {}}
    funcs = {"rmse": metrics.rmse, "mae": metrics.mae, "spearman": lambda e, t: metrics.spearman(e, t)[0],
             "regret_at_1": metrics.regret_at_1}  # fmt: skip
    truths = np.asarray(truths)
    if truths.ndim != 1 or not np.issubdtype(truths.dtype, np.number) or not np.isfinite(truths).all():
        raise ValueError(f"truths must be a finite 1-D array (one true value per target), got shape {truths.shape}")
    for m, E in estimates.items():
        E = np.asarray(E)
        if E.ndim != 3 or E.shape[1:] != (len(n_tuples), len(truths)):
            raise ValueError(f"estimates[{m!r}] must have shape (repetitions, {len(n_tuples)} data sizes, "
                             f"{len(truths)} targets), got {E.shape}")  # fmt: skip
        R, S, _ = E.shape
        row: dict[str, Any] = {}
        for name, fn in funcs.items():
            per = np.full((R, S), np.nan)
            ci = np.full((R, S, 2), np.nan)
            for r in range(R):
                for s in range(S):
                    if not np.all(np.isfinite(E[r, s])):
                        continue
                    try:
                        per[r, s] = fn(E[r, s], truths)
                        if name in BOOTSTRAPPED:
                            ci[r, s] = metrics.bootstrap_ci(fn, E[r, s], truths, rng=rng, n_boot=n_bootstrap)
                    except (ValueError, TypeError, FloatingPointError) as e:
                        raise ValueError(f"metric {name} of method {m!r}, repetition {r}, data size "
                                         f"{n_tuples[s]} tuples: {e}") from e  # fmt: skip
            ms = [_mean_std(per[:, s]) for s in range(S)]
            row[name] = {"mean": [a for a, _ in ms], "std": [b for _, b in ms], "per_repetition": _finite(per),
                         "ci95_per_repetition": _finite(ci)}  # fmt: skip
        row["spearman_p"] = {"per_repetition": _finite(np.array(
            [[metrics.spearman(E[r, s], truths)[1] for s in range(S)] for r in range(R)]))}  # fmt: skip
        out["methods"][m] = row
    return out


def _mean_std(v: np.ndarray) -> tuple[float | None, float | None]:
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return None, None
    return metrics.mean_std(v)


def paper_claims(tables: dict[str, Any], data_sizes: Sequence[int], n_tuples: Sequence[int]) -> list[dict[str, Any]]:
    """The paper's claims of §5.1 checked on the mean over repetitions: DL-MDP RMSE below PDWIS at every size and
    below DEIS at the two largest sizes; DL-MDP Spearman above both (at every size). The same four for DL-MDP+
    (``dlmdp_plus``) when it is in the tables, and issue 16's targets for it: RMSE ≤ FQE's at ≥ 4 of the sizes (all
    but one) and Spearman ≥ 0.9 at every size. ``holds`` is None (undetermined) where a compared number is
    undefined, e.g. Spearman ρ when every true value is equal."""
    meth = tables["methods"]
    out: list[dict[str, Any]] = []

    def check(claim: str, metric: str, ours_m: str, other: str | float, sizes: range, op: str,
              need: int | None = None) -> None:
        if ours_m not in meth or (isinstance(other, str) and other not in meth):
            return
        ours = meth[ours_m][metric]["mean"]
        theirs = meth[other][metric]["mean"] if isinstance(other, str) else [other] * len(ours)
        name = other if isinstance(other, str) else "threshold"
        rows = []
        for s in sizes:
            a, b = ours[s], theirs[s]
            ok = None if a is None or b is None else bool({"<": a < b, ">": a > b, "<=": a <= b, ">=": a >= b}[op])
            rows.append({"n_tuples": n_tuples[s], ours_m: a, name: b, "holds": ok})
        verdicts = [r["holds"] for r in rows]
        holds = None if None in verdicts else (all(verdicts) if need is None else sum(verdicts) >= need)
        out.append({"claim": claim, "holds": holds, "per_size": rows, "ours": ours_m, "other": name, "need": need})

    S = len(data_sizes)
    for m, label in (("dlmdp", "DL-MDP"), ("dlmdp_plus", "DL-MDP+")):
        check(f"{label} RMSE < PDWIS RMSE at every data size", "rmse", m, "pdwis", range(S), "<")
        check(f"{label} RMSE < DEIS RMSE at the two largest data sizes", "rmse", m, "deis", range(max(0, S - 2), S),
              "<")
        check(f"{label} Spearman > PDWIS Spearman at every data size", "spearman", m, "pdwis", range(S), ">")
        check(f"{label} Spearman > DEIS Spearman at every data size", "spearman", m, "deis", range(S), ">")
    check(f"DL-MDP+ RMSE <= FQE RMSE at >= {max(S - 1, 1)} of {S} data sizes (issue 16)", "rmse", "dlmdp_plus", "fqe",
          range(S), "<=", need=max(S - 1, 1))
    check("DL-MDP+ Spearman >= 0.9 at every data size (issue 16)", "spearman", "dlmdp_plus", 0.9, range(S), ">=")
    return out


def verdict(holds: bool | None) -> str:
    return "undetermined" if holds is None else "holds" if holds else "does not hold"


def value_summary(values: np.ndarray) -> dict[str, float]:
    """Mean, max, min, std (sample, ddof 1) and range of a set of returns, and std / range."""
    v = np.asarray(values, dtype=np.float64)
    std = float(v.std(ddof=1)) if len(v) > 1 else 0.0
    span = float(v.max() - v.min())
    return {"mean": float(v.mean()), "max": float(v.max()), "min": float(v.min()), "std": std, "range": span,
            "std_over_range": std / span if span > 0 else float("nan")}  # fmt: skip


def ground_truth_summary(problem: str, truths: np.ndarray, behaviour_truths: np.ndarray) -> dict[str, Any]:
    """The ground truth of the 20 targets and 4 behaviours beside the paper's, and the spread check of the task
    (std of the true values at least a third of their range, else the ranking test means little)."""
    t = value_summary(truths)
    return {"targets": t, "behaviours": value_summary(behaviour_truths), "paper": PAPER_GROUND_TRUTH[problem],
            "wide_range": bool(t["range"] > 0 and t["std"] >= t["range"] / 3.0),
            "std_convention": "sample std (ddof 1); the paper does not say which"}  # fmt: skip


def ranking_reliability(returns: np.ndarray) -> dict[str, Any]:
    """How well the ground truth itself ranks the targets, from their per-episode returns (K, n) on common brains:
    the share of target pairs whose paired mean difference exceeds 2 standard errors, and the Spearman ρ between
    the values of the first and the second half of the episodes (split-half: how far a perfect estimator's ρ
    against this ground truth is limited by its own noise)."""
    K, n = returns.shape
    resolved, pairs = 0, 0
    for i in range(K):
        for j in range(i + 1, K):
            d = returns[i] - returns[j]
            se = d.std(ddof=1) / math.sqrt(n)
            resolved += bool(abs(d.mean()) > 2.0 * se)
            pairs += 1
    half = n // 2
    rho = metrics.spearman(returns[:, :half].mean(axis=1), returns[:, half:2 * half].mean(axis=1))[0] if half >= 2 \
        else float("nan")
    return {"pairs_resolved_2se": resolved / pairs if pairs else float("nan"), "n_pairs": pairs,
            "split_half_spearman": rho if math.isfinite(rho) else None, "n_episodes": n}  # fmt: skip


def stage_costs(cfg: OPEBenchmarkConfig, store: cache.Cache, data_tasks: list[tg.BehaviourDataTask],
                gt_arts: list[cache.Artifact], est_costs: dict[str, list[float]]) -> dict[str, Any]:
    """Simulated brain-seconds and producer wall time of each stage (from the artifacts' ``meta.json``)."""
    out: dict[str, Any] = {}
    env = tr.env_config(cfg.problem, cfg.training)
    train_bs = len(tr.config_names(cfg.problem)) * cfg.training.brains_per_controller * tg.brain_seconds(
        env, cfg.last_episode, cfg.training.horizon)  # fmt: skip
    train_wall = None
    with contextlib.suppress(cache.CacheMiss, cache.CacheError, ValueError):
        curve = tr.learning_curve(cfg.problem, tr.config_names(cfg.problem)[0], cfg.last_episode, seed=cfg.train_seed,
                                  training=cfg.training, data_dir=store.root)  # fmt: skip
        train_wall = float(np.sum(curve["wall_s"]))
    out["training"] = {"brain_seconds": train_bs, "wall_s": train_wall, "artifacts": "rl_checkpoint (other module)"}
    data_walls: list[float] = []
    for t in data_tasks:
        key = store.key(tg.BEHAVIOUR_DATA_KIND, t, tg.simulation_code_version(t.env))
        with contextlib.suppress(cache.CacheMiss, cache.CacheError, FileNotFoundError):
            data_walls.append(float(store.load_key(tg.BEHAVIOUR_DATA_KIND, key).meta["stats"]["wall_s"]))
    out["behaviour_data"] = {"brain_seconds": float(sum(t.brain_seconds for t in data_tasks)),
                             "wall_s": float(sum(data_walls)) if len(data_walls) == len(data_tasks) else None,
                             "n_tasks": len(data_tasks)}  # fmt: skip
    out["ground_truth"] = {"brain_seconds": float(sum(a.meta["stats"].get("brain_seconds", 0.0) for a in gt_arts)),
                           "wall_s": float(sum(a.meta["stats"]["wall_s"] for a in gt_arts)), "n_tasks": len(gt_arts)}
    out["estimates"] = {f: {"wall_s": float(np.sum(v)), "n_tasks": len(v)} for f, v in est_costs.items()}
    out["note"] = "wall_s: producer wall time summed over tasks (one core each unless threads were given)"
    return out


def _finite(x: Any) -> Any:
    """An array as nested lists with NaN/inf as None (strict JSON)."""
    return _clean(np.asarray(x, dtype=np.float64).tolist())


def _clean(v: Any) -> Any:
    if isinstance(v, list):
        return [_clean(u) for u in v]
    return v if math.isfinite(v) else None


# ---------------------------------------------------------------------------------------------------- command line
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dbsope.experiments.ope_benchmark``: run Experiment 5.1 for one or both problems."""
    ap = argparse.ArgumentParser(description="Experiment 5.1 (Figs. 9-10): OPE of 20 target controllers")
    ap.add_argument("--problem", choices=[*tr.PROBLEMS, "both"], default="both")
    ap.add_argument("--profile", choices=sorted(PROFILES), default="paper")
    ap.add_argument("--train-if-missing", action="store_true", help="train the controllers when not stored")
    ap.add_argument("--backend", choices=list(parallel.BACKENDS), default="inprocess")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler", default=None, help="Dask scheduler address (backend dask)")
    ap.add_argument("--n-threads", type=int, default=1, help="threads per task")
    ap.add_argument("--batch-size", type=int, default=8, help="brains per simulator call")
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("-p", "--set", action="append", default=[], metavar="FIELD=JSON",
                    help="override a config field, e.g. -p behaviour_episode=5 -p 'families=[\"is\",\"dlmdp\"]'")
    args = ap.parse_args(argv)
    overrides: dict[str, Any] = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep:
            ap.error(f"-p needs FIELD=JSON, got {item!r}")
        try:
            overrides[name] = json.loads(value)
        except json.JSONDecodeError:
            overrides[name] = value
    problems = tr.PROBLEMS if args.problem == "both" else (args.problem,)
    prog = "python -m dbsope.experiments.ope_benchmark"
    if args.batch_size < 1:
        ap.error(f"--batch-size must be >= 1 (brains per simulator call), got {args.batch_size}")
    try:
        return _run_main(args, problems, overrides)
    except (ValueError, TypeError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except (cache.CacheMiss, cache.CacheError, OSError) as e:  # ConnectionError is an OSError
        print(f"{prog}: {type(e).__name__}: {e.args[0] if e.args else e}", file=sys.stderr)
        return 1


def _run_main(args: argparse.Namespace, problems: Sequence[str], overrides: dict[str, Any]) -> int:
    with parallel.make_executor(args.backend, args.workers, args.scheduler, n_threads=args.n_threads) as ex:
        for p in problems:
            t0 = time.perf_counter()
            cfg = benchmark_config(p, args.profile, **{"train_if_missing": args.train_if_missing or None, **overrides})
            res = run_benchmark(cfg, args.data_dir, ex, batch_size=args.batch_size)
            gt = res.ground_truth_summary["targets"]
            print(f"{p}: ground truth mean {gt['mean']:.3f} (max {gt['max']:.3f}, min {gt['min']:.3f}, std "
                  f"{gt['std']:.3f}); {time.perf_counter() - t0:.0f} s")  # fmt: skip
            for c in res.claims:
                print(f"  {c['claim']}: {verdict(c['holds'])}")
            print(f"  targets span a wide range (std >= range / 3): {res.ground_truth_summary['wide_range']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
