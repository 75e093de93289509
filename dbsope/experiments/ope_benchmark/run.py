"""One run of Experiment 5.1 for a problem: every stage loaded from the ``dbsope.cache`` or computed on an
executor and stored, then assembled into the ``BenchmarkResult`` behind Figs. 9-10 and their sidecars."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dbsope import cache, parallel, paths
from dbsope.agents import training as tr
from dbsope.config import to_dict
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg
from dbsope.experiments.ope_benchmark.config import OPEBenchmarkConfig
from dbsope.experiments.ope_benchmark.stages import (
    BOOT_STREAM,
    behaviour_data_tasks,
    estimate_tasks,
    ground_truth_env,
    ground_truth_tasks,
    policy_specs,
)
from dbsope.experiments.ope_benchmark.tables import (
    finite_lists,
    ground_truth_summary,
    metric_tables,
    paper_claims,
    ranking_reliability,
)

METRICS_KIND = "ope_metrics"
METRICS_FILE = "metrics.json"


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
            "config": to_dict(self.config),
            "targets": self.target_names,
            "target_roles": self.target_roles,
            "ground_truth": finite_lists(self.truths),
            "ground_truth_stderr": finite_lists(self.truth_stderr),
            "behaviours": self.behaviour_names,
            "behaviour_ground_truth": finite_lists(self.behaviour_truths),
            "n_tuples": self.n_tuples,
            "estimates": {m: finite_lists(v) for m, v in self.estimates.items()},
            "estimates_axes": ["repetition", "data size", "target"],
            "tables": self.tables,
            "ground_truth_summary": self.ground_truth_summary,
            "paper_claims": self.claims,
            "costs": self.costs,
            "artifact_keys": self.keys,
            "reward_in_force": self.reward_in_force,
            "units": "returns: raw discounted sums sum_t gamma^t r_t (gamma 0.5), never per-step normalised",
        }


def run_benchmark(
    cfg: OPEBenchmarkConfig,
    data_dir: str | Path | None = None,
    executor: parallel.Executor | None = None,
    *,
    batch_size: int = 8,
) -> BenchmarkResult:
    """Experiment 5.1 for ``cfg.problem``: every stage loaded from the cache or computed (on ``executor``, default
    in-process, one thread per task) and stored; only what is missing is computed, and a stage whose outputs are all
    stored is never loaded (e.g. behaviour data once every estimate exists). In cached-only mode a missing artifact
    raises ``dbsope.cache.ArtifactMissing`` before anything runs. ``batch_size``: brains per simulator call (the
    results do not depend on it)."""
    root = str(paths.data_dir(data_dir))
    store = cache.Cache(root)
    targets, behaviours = policy_specs(cfg, root)
    data_tasks = behaviour_data_tasks(cfg, behaviours, root)
    gt_tasks = ground_truth_tasks(cfg, [*targets, *behaviours], root)
    data_version = tg.simulation_code_version(data_tasks[0].env)
    data_keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, data_version) for t in data_tasks]
    n_b = len(behaviours)
    est_tasks = estimate_tasks(
        cfg, targets, [data_keys[r * n_b : (r + 1) * n_b] for r in range(cfg.n_repetitions)], root
    )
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
            "first (hours; --backend processes/dask to scale out)"
        )
    if gt_missing or data_missing:
        ensure_controllers(cfg, store)

    own = executor is None
    ex = executor or parallel.make_executor("inprocess", n_threads=1)
    try:
        if est_missing:
            parallel.map_cached(
                ex,
                tg.BEHAVIOUR_DATA_KIND,
                functools.partial(tg.produce_behaviour_data, data_dir=root, batch_size=batch_size),
                data_tasks,
                data_dir=root,
                code_version=data_version,
                desc="behaviour data",
                cost=[t.brain_seconds for t in data_tasks],
                unit="brain-s",
            )
        gt_arts = parallel.map_cached(
            ex,
            tg.GROUND_TRUTH_KIND,
            functools.partial(tg.produce_ground_truth, data_dir=root, batch_size=batch_size),
            gt_tasks,
            data_dir=root,
            code_version=gt_version,
            desc="ground truth",
            cost=[t.brain_seconds for t in gt_tasks],
            unit="brain-s",
        )
        est_arts: list[cache.Artifact] = []
        for f in cfg.families:
            mine = [t for t in est_tasks if t.family == f]
            est_arts += parallel.map_cached(
                ex,
                est.ESTIMATES_KIND,
                functools.partial(est.produce_estimates, data_dir=root),
                mine,
                data_dir=root,
                code_version=est_versions[f],
                desc=f"estimates {f}",
            )
    finally:
        if own:
            ex.close()
    return _assemble(cfg, store, targets, behaviours, data_tasks, gt_arts, est_tasks, est_arts)


def ensure_controllers(cfg: OPEBenchmarkConfig, store: cache.Cache) -> None:
    """Train the four controllers when a needed checkpoint (target or behaviour episode) is not stored."""
    names = tr.config_names(cfg.problem)
    missing = [
        n
        for n in names
        for ep in (cfg.behaviour_episode, cfg.last_episode)
        if not _stored(
            store, tr.ARTIFACT_KIND, tg.checkpoint_key(cfg.problem, n, cfg.training, cfg.train_seed, ep, store.root)
        )
    ]
    if not missing:
        return
    if not cfg.train_if_missing:
        raise cache.CacheMiss(
            f"controller checkpoints of {sorted(set(missing))} are not stored in {store.root}; train "
            f"them with dbsope.agents.training.train_controllers({cfg.problem!r}, training="
            f"{cfg.training}, seed={cfg.train_seed}) or set train_if_missing"
        )
    with tg.task_threads(1):
        tr.train_controllers(
            cfg.problem,
            seed=cfg.train_seed,
            training=dataclasses.replace(cfg.training, n_episodes=cfg.last_episode),
            data_dir=store.root,
        )


def _stored(store: cache.Cache, kind: str, key: str) -> bool:
    return (store.artifact_dir(kind, key) / cache.META_NAME).is_file()


def _assemble(
    cfg: OPEBenchmarkConfig,
    store: cache.Cache,
    targets: list[tg.PolicySpec],
    behaviours: list[tg.PolicySpec],
    data_tasks: list[tg.BehaviourDataTask],
    gt_arts: list[cache.Artifact],
    est_tasks: list[est.EstimateTask],
    est_arts: list[cache.Artifact],
) -> BenchmarkResult:
    K = len(targets)
    gt = [a.json("summary.json") for a in gt_arts]
    truths = np.array([g["value"] for g in gt[:K]])
    stderr = np.array([g["stderr"] for g in gt[:K]])
    b_truths = np.array([g["value"] for g in gt[K:]])
    R, S = cfg.n_repetitions, len(cfg.data_sizes)
    estimates = {m: np.full((R, S, K), np.nan) for m in cfg.methods}
    est_costs: dict[str, list[float]] = {f: [] for f in cfg.families}
    for task, art in zip(est_tasks, est_arts, strict=True):
        doc = art.json(est.ESTIMATES_FILE)
        s = cfg.data_sizes.index(task.episodes_per_behaviour)
        for m, vals in doc["values"].items():
            estimates[m][task.repetition, s] = np.asarray(vals, dtype=np.float64)
        est_costs[task.family].append(float(art.meta["stats"].get("wall_s", np.nan)))
    n_tuples = [len(behaviours) * k * cfg.behaviour_horizon for k in cfg.data_sizes]
    metric_cfg = {
        "problem": cfg.problem,
        "ground_truth": [a.key for a in gt_arts],
        "estimates": [a.key for a in est_arts],
        "n_bootstrap": cfg.n_bootstrap,
        "seed": cfg.seed,
        "data_sizes": list(cfg.data_sizes),
        "n_tuples": n_tuples,
    }

    def compute(out: Path) -> dict[str, Any]:
        rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(BOOT_STREAM,)))
        tables = metric_tables(truths, estimates, n_tuples, cfg.n_bootstrap, rng)
        cache.save_json(
            out / METRICS_FILE,
            {
                "tables": tables,
                "claims": paper_claims(tables, cfg.data_sizes, n_tuples),
                "ground_truth_summary": ground_truth_summary(cfg.problem, truths, b_truths),
            },
        )
        return {"n_methods": len(estimates)}

    met = cache.get_or_compute(METRICS_KIND, metric_cfg, compute, data_dir=store.root).json(METRICS_FILE)
    gt_env = ground_truth_env(cfg, store.root)
    returns = np.stack([a.arrays(tg.GROUND_TRUTH_FILE)["returns_discounted"] for a in gt_arts[:K]])
    summary = {
        **met["ground_truth_summary"],
        "ranking_reliability": ranking_reliability(returns),
        "T_gt": gt_env.horizon,
        "tail_bound": tg.tail_bound(gt_env, gt_env.horizon),
        "n_gt_episodes": cfg.n_gt_episodes,
        "truncation_note": (
            f"ground-truth rollouts stop at T_gt = {gt_env.horizon} steps: the discounted tail "
            f"gamma^T max|r|/(1-gamma) <= {tg.tail_bound(gt_env, gt_env.horizon):.2g} "
            f"(mdp.md §6), exact to that bound"
        ),
    }
    costs = stage_costs(cfg, store, data_tasks, gt_arts, est_costs)
    keys = {
        "ground_truth": [a.key for a in gt_arts],
        "behaviour_data": [store.key(tg.BEHAVIOUR_DATA_KIND, t, tg.simulation_code_version(t.env)) for t in data_tasks],
        "estimates": [a.key for a in est_arts],
    }
    return BenchmarkResult(
        cfg,
        [t.name for t in targets],
        [t.role for t in targets],
        truths,
        stderr,
        [b.name for b in behaviours],
        b_truths,
        n_tuples,
        estimates,
        met["tables"],
        summary,
        met["claims"],
        costs,
        keys,
        dataclasses.asdict(gt_env.reward),
    )


def stage_costs(
    cfg: OPEBenchmarkConfig,
    store: cache.Cache,
    data_tasks: list[tg.BehaviourDataTask],
    gt_arts: list[cache.Artifact],
    est_costs: dict[str, list[float]],
) -> dict[str, Any]:
    """Simulated brain-seconds and producer wall time of each stage (from the artifacts' ``meta.json``)."""
    out: dict[str, Any] = {}
    env = tr.env_config(cfg.problem, cfg.training)
    train_bs = (
        len(tr.config_names(cfg.problem))
        * cfg.training.brains_per_controller
        * tg.brain_seconds(env, cfg.last_episode, cfg.training.horizon)
    )
    train_wall = None
    with contextlib.suppress(cache.CacheMiss, cache.CacheError, ValueError):
        curve = tr.learning_curve(
            cfg.problem,
            tr.config_names(cfg.problem)[0],
            cfg.last_episode,
            seed=cfg.train_seed,
            training=cfg.training,
            data_dir=store.root,
        )
        train_wall = float(np.sum(curve["wall_s"]))
    out["training"] = {"brain_seconds": train_bs, "wall_s": train_wall, "artifacts": "rl_checkpoint (other module)"}
    data_walls: list[float] = []
    for t in data_tasks:
        key = store.key(tg.BEHAVIOUR_DATA_KIND, t, tg.simulation_code_version(t.env))
        with contextlib.suppress(cache.CacheMiss, cache.CacheError, FileNotFoundError):
            data_walls.append(float(store.load_key(tg.BEHAVIOUR_DATA_KIND, key).meta["stats"]["wall_s"]))
    out["behaviour_data"] = {
        "brain_seconds": float(sum(t.brain_seconds for t in data_tasks)),
        "wall_s": float(sum(data_walls)) if len(data_walls) == len(data_tasks) else None,
        "n_tasks": len(data_tasks),
    }
    out["ground_truth"] = {
        "brain_seconds": float(sum(a.meta["stats"].get("brain_seconds", 0.0) for a in gt_arts)),
        "wall_s": float(sum(a.meta["stats"]["wall_s"] for a in gt_arts)),
        "n_tasks": len(gt_arts),
    }
    out["estimates"] = {f: {"wall_s": float(np.sum(v)), "n_tasks": len(v)} for f, v in est_costs.items()}
    out["note"] = "wall_s: producer wall time summed over tasks (one core each unless threads were given)"
    return out
