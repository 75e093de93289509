"""Algorithm 1 runs as cached artifacts (kind ``ope_rl_run``): the run keys and code version, one (method, seed)
run as an independent task for ``dbsope.parallel`` executors (resuming from the per-visit state), loading the
stored runs, and what a run will simulate.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dbsope import cache, paths, versions
from dbsope.agents import training as tr
from dbsope.config import to_dict
from dbsope.envs.calibration import resolved_reward
from dbsope.experiments.ope_rl_algorithm import run_algorithm1
from dbsope.experiments.ope_rl_config import (
    ARTIFACT_KIND,
    METHODS,
    OpeRLConfig,
    candidate_config,
    run_reward,
    training_of,
)
from dbsope.experiments.ope_rl_state import RESUME_DIR, RunResult

ALGORITHM_VERSION = versions.ALGORITHM1
"""Version of the Algorithm 1 loop in the run keys (``dbsope.versions.ALGORITHM1``): bumped when an edit changes what
a run computes."""


def code_version(cfg: OpeRLConfig) -> str:
    """``dbsope.versions.algorithm1``: the simulator version + ``ALGORITHM_VERSION``. The candidates' agent
    configs and the environment are in the key itself; edits of the agent or DL-MDP code do not invalidate runs
    (as for ``rl_checkpoint``) -- pass ``fresh=True`` after such a change."""
    return versions.algorithm1(cfg.simulator, cfg.precision)


def run_key_config(cfg: OpeRLConfig, method: str, seed: int, data_dir: str | Path | None) -> dict[str, Any]:
    """The cache-key config of one (method, seed) run: every setting but the other seeds and methods, the
    candidates' resolved agent configs and the environment in force (ξ_β resolved in ``data_dir``)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    env_cfg = tr.env_config(cfg.problem, training_of(cfg))
    keyed_env = dataclasses.replace(env_cfg, n_threads=None, reward=resolved_reward(env_cfg, data_dir))
    settings = {k: v for k, v in to_dict(cfg).items() if k not in ("seeds", "methods", "claim_from_episode")}
    if method == "random":  # the DL-MDP settings do not change a baseline run
        settings = {k: v for k, v in settings.items() if not k.startswith(("dlmdp_", "ope_episodes", "ope_horizon"))}
        if not cfg.truth_for_random:
            settings = {k: v for k, v in settings.items() if not k.startswith("truth_")}
    return {
        "method": method,
        "seed": int(seed),
        "settings": settings,
        "candidates": list(cfg.candidate_names),
        "agents": {n: to_dict(candidate_config(cfg, n)) for n in cfg.candidate_names},
        "env": to_dict(keyed_env),
        "env_class": type(env_cfg).__name__,
    }


@dataclass(frozen=True)
class RunTask:
    """One (method, seed) run as an independent, picklable task for ``dbsope.parallel`` executors."""

    cfg: OpeRLConfig
    method: str
    seed: int
    data_dir: str
    fresh: bool = False
    n_threads: int | None = 1
    torch_threads: int | None = 1
    progress: bool = False


def run_task(task: RunTask) -> str:
    """Load or compute (and store) one run's ``ope_rl_run`` artifact; returns its key (top-level: picklable)."""
    store = cache.Cache(task.data_dir)
    key_cfg = run_key_config(task.cfg, task.method, task.seed, task.data_dir)
    reward = run_reward(task.cfg, task.data_dir)
    version = code_version(task.cfg)
    resume_dir = store.root / RESUME_DIR / ARTIFACT_KIND / store.key(ARTIFACT_KIND, key_cfg, version)
    if task.fresh and resume_dir.exists():
        shutil.rmtree(resume_dir)

    def compute(out: Path) -> dict[str, Any]:
        res = run_algorithm1(
            task.cfg,
            task.method,
            task.seed,
            reward=reward,
            resume_dir=resume_dir,
            n_threads=task.n_threads,
            torch_threads=task.torch_threads,
            progress=task.progress,
        )
        cache.save_arrays(out / "run.npz", res.arrays)
        cache.save_json(out / "summary.json", _summary(task.cfg, res))
        return {
            k: res.cost[k] for k in ("bgm_brain_s_visits", "bgm_brain_s_truth", "dlmdp_model_brain_s", "wall_total_s")
        }

    art = store.get_or_compute(ARTIFACT_KIND, key_cfg, compute, fresh=task.fresh, code_version=version)
    if resume_dir.exists():
        shutil.rmtree(resume_dir, ignore_errors=True)
    return art.key


def _summary(cfg: OpeRLConfig, res: RunResult) -> dict[str, Any]:
    a = res.arrays
    per_visit = {
        k: a[k].tolist()
        for k in (
            "visit_episode",
            "deployed",
            "return_undiscounted",
            "return_discounted",
            "pulse_hz_mean",
            "e_bar_mean",
            "beta_bar_mean_mv2",
        )
    }
    per_selection = {
        k: _finite(a[k].tolist())
        for k in (
            "selection_episode",
            "chosen",
            "estimate",
            "estimate_stderr",
            "truth",
            "regret",
            "regret_uniform",
            "rank_corr",
            "dlmdp_best_step",
        )
    }
    return {
        "method": res.method,
        "seed": res.seed,
        "candidates": list(res.candidates),
        "config": to_dict(cfg),
        "per_visit": per_visit,
        "per_selection": per_selection,
        "cost": res.cost,
        "units": {
            "returns": "raw sums of rewards (eq. 13); discounted: gamma 0.5",
            "pulse_hz_mean": "Hz",
            "brain_s": "simulated seconds (model steps x T_w for the DL-MDP)",
            "wall": "s",
        },
    }


def _finite(x: Any) -> Any:
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def load_run(art: cache.Artifact) -> RunResult:
    """A stored run as a ``RunResult`` (arrays verified against the artifact's sha256)."""
    summary = art.json("summary.json")
    return RunResult(
        summary["method"],
        int(summary["seed"]),
        tuple(summary["candidates"]),
        art.arrays("run.npz"),
        {k: float(v) for k, v in summary["cost"].items()},
        art.key,
    )


def run_experiment(
    cfg: OpeRLConfig,
    *,
    data_dir: str | Path | None = None,
    executor: Any = None,
    fresh: bool = False,
    n_threads: int | None = 1,
    torch_threads: int | None = 1,
    progress: bool = False,
) -> dict[tuple[str, int], RunResult]:
    """Every (method, seed) run of ``cfg``, loaded from the cache or computed and stored.

    ``executor``: a ``dbsope.parallel`` executor to map the missing runs over (in-process when None). Under
    ``DBSOPE_CACHED_ONLY=1`` a missing run raises ``dbsope.cache.ArtifactMissing``.
    """
    root = str(paths.data_dir(data_dir))
    tasks = [
        RunTask(cfg, m, s, root, fresh, n_threads, torch_threads, progress) for m in cfg.methods for s in cfg.seeds
    ]
    if executor is None:
        keys = [run_task(t) for t in tasks]
    else:
        cost = [planned_cost(cfg, t.method)["bgm_brain_s"] for t in tasks]
        keys = executor.map(run_task, tasks, desc="Alg. 1 runs", cost=cost, unit="brain-s")
    store = cache.Cache(root)
    return {(t.method, t.seed): load_run(store.load_key(ARTIFACT_KIND, k)) for t, k in zip(tasks, keys, strict=True)}


def planned_cost(cfg: OpeRLConfig, method: str) -> dict[str, float]:
    """What one run will simulate: BGM brain-seconds (visits + held-out truth) and DL-MDP gradient steps."""
    window_s = tr.env_config(cfg.problem, training_of(cfg)).window_ms / 1000.0
    visits = len(cfg.visit_episodes) * (cfg.horizon + cfg.warmup_windows) * window_s
    n_sel, n_c = len(cfg.selection_episodes), len(cfg.candidate_names)
    truth = 0.0
    if cfg.truth_episodes and (method == "ope" or cfg.truth_for_random):
        truth = n_sel * n_c * cfg.truth_episodes * (cfg.truth_steps + cfg.warmup_windows) * window_s
    steps = n_sel * cfg.dlmdp_steps if method == "ope" else 0
    return {
        "bgm_brain_s_visits": visits,
        "bgm_brain_s_truth": truth,
        "bgm_brain_s": visits + truth,
        "dlmdp_fit_steps": float(steps),
    }
