"""``dbsope reproduce``: every stage of the paper in dependency order, then every figure notebook (issue 9).

    dbsope reproduce --profile {smoke,paper} [--fresh] [--only fig09 ...] [--scheduler ADDR | --workers N]
                     [--precision {float64,float32}]

Stages (each a set of ``dbsope.cache`` artifacts, so an interrupted run resumes from what was saved):

==================  =====================================================  ==================  =================
stage               what                                                   needs               figures
==================  =====================================================  ==================  =================
controllers         4 actor-critic + 4 DQN controllers, 50 episodes each   —                   fig05–07, 09, 10
                    (paper §5.1; one task per problem), and their
                    held-out evaluation (the figures show the best)
ope_pattern         Experiment 5.1, pattern control (behaviour data,       controllers         fig09
                    ground truth, every estimator, metric tables)
ope_frequency       Experiment 5.1, frequency control                      controllers         fig10
ope_rl              Algorithm 1, 2 methods × 4 seeds                       —                   fig11
==================  =====================================================  ==================  =================

The simulation-heavy tasks run on one ``dbsope.parallel`` executor (in-process, local processes with
``--workers N``, or a Dask cluster with ``--scheduler ADDR``); the notebooks then draw the figures from the cache
(figures that need no stage — Fig. 2, Fig. 8, and Figs. 5/6's open-loop rows — compute their few seconds of
simulation in the notebook itself). Progress is reported in simulated brain-seconds with an ETA from the measured
rate. ``--fresh`` recomputes everything into a new, empty data directory (default ``fresh-data/``), never touching
the shipped artifacts in ``data/``. ``--precision float32`` runs every stage's simulator on the opt-in float32
kernel (``EnvConfig.precision``; docs/reproduction.md §Fast reproduction): training, behaviour data, ground truth,
Algorithm 1 and their ξ_β calibrations. Its artifacts carry their own keys and code versions, so they never mix
with the float64 ones, and the stored paper data (float64) is not used by such a run. The notebooks then run with
``-p precision float32``, so every figure is drawn from the float32 artifacts (its verdict says "float32
replicate"), into the ``float32/`` folder of the figures directory (``figures/float32/`` at the paper profile,
``dbsope.paths.precision_figures_dir``; ``--figures-dir`` overrides it), never over the float64 figures.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dbsope import parallel, paths
from dbsope.config import PROFILE_NAMES
from dbsope.problems import PROBLEM_NAMES
from dbsope.versions import PRECISIONS, check_precision

WINDOW_S = 2.0


@dataclass(frozen=True)
class TrainingTask:
    """One problem's four controllers (picklable, for the executor)."""

    problem: str
    profile: str
    data_dir: str
    seed: int = 0
    precision: str = "float64"


def training_config(profile: str, precision: str = "float64") -> Any:
    """The profile's ``TrainingConfig`` with the simulator ``precision`` of the run."""
    from dbsope.agents import training

    return training.training_config(profile, precision=precision)


def train_problem(task: TrainingTask) -> str:
    from dbsope.agents import training

    cfg = training_config(task.profile, task.precision)
    training.train_controllers(task.problem, profile=task.profile, seed=task.seed, training=cfg, data_dir=task.data_dir)
    training.evaluate_controllers(task.problem, task.profile, task.seed, training=cfg, data_dir=task.data_dir)
    return task.problem


@dataclass(frozen=True)
class Stage:
    name: str
    needs: tuple[str, ...]
    figures: tuple[str, ...]
    run: Callable[[str, str, parallel.Executor, str], Any]
    """(profile, data_dir, executor, precision) → anything; loads what is stored, computes what is missing."""
    cost_brain_s: Callable[[str], float]
    """Planned simulated brain-seconds at a profile (for progress and ETA)."""


def _training_cost(profile: str) -> float:
    from dbsope.agents import training

    t = training.training_config(profile)
    per_problem = 4 * t.brains_per_controller * t.n_episodes * (t.horizon + t.warmup_windows) * WINDOW_S
    return 2 * per_problem if t.simulator == "bgm" else 0.0


def _run_training(profile: str, data_dir: str, executor: parallel.Executor, precision: str) -> Any:
    tasks = [TrainingTask(p, profile, data_dir, precision=precision) for p in PROBLEM_NAMES]
    return executor.map(train_problem, tasks)


def stage_configs(profile: str, precision: str = "float64") -> dict[str, Any]:
    """The config each simulating stage runs with at ``profile`` and ``precision`` (stage name → config)."""
    from dbsope.experiments.ope_benchmark import benchmark_config, with_precision
    from dbsope.experiments.ope_rl import experiment_config

    configs: dict[str, Any] = {"controllers": training_config(profile, precision)}
    configs |= {f"ope_{p}": with_precision(benchmark_config(p, profile), precision) for p in PROBLEM_NAMES}
    configs["ope_rl"] = experiment_config(profile, precision=precision)
    return configs


def _benchmark_stage(problem: str) -> tuple[Callable[[str, str, parallel.Executor, str], Any], Callable[[str], float]]:
    def run(profile: str, data_dir: str, executor: parallel.Executor, precision: str) -> Any:
        from dbsope.experiments.ope_benchmark import run_benchmark

        return run_benchmark(stage_configs(profile, precision)[f"ope_{problem}"], data_dir, executor)

    def cost(profile: str) -> float:
        from dbsope.experiments.ope_benchmark import benchmark_config, gt_steps

        cfg = benchmark_config(problem, profile)
        if cfg.training.simulator != "bgm":
            return 0.0
        data = cfg.n_repetitions * 4 * cfg.n_behaviour_episodes * (cfg.behaviour_horizon + 1) * WINDOW_S
        truth = (20 + 4) * cfg.n_gt_episodes * (gt_steps(cfg) + 1) * WINDOW_S
        return data + truth

    return run, cost


def _run_ope_rl(profile: str, data_dir: str, executor: parallel.Executor, precision: str) -> Any:
    from dbsope.experiments.ope_rl import run_experiment

    return run_experiment(stage_configs(profile, precision)["ope_rl"], data_dir=data_dir, executor=executor)


def _ope_rl_cost(profile: str) -> float:
    from dbsope.experiments.ope_rl import experiment_config, planned_cost

    cfg = experiment_config(profile)
    if getattr(cfg, "simulator", "bgm") != "bgm":
        return 0.0
    return float(sum(planned_cost(cfg, m)["bgm_brain_s"] * len(cfg.seeds) for m in cfg.methods))


OPE_FIGURES: dict[str, str] = {"pattern": "fig09", "frequency": "fig10"}
"""The figure of each problem's Experiment 5.1 stage."""
STAGES: tuple[Stage, ...] = (
    Stage("controllers", (), ("fig05", "fig06", "fig07", *OPE_FIGURES.values()), _run_training, _training_cost),
    *(Stage(f"ope_{p}", ("controllers",), (OPE_FIGURES[p],), *_benchmark_stage(p)) for p in PROBLEM_NAMES),
    Stage("ope_rl", (), ("fig11",), _run_ope_rl, _ope_rl_cost),
)


def plan(only: Sequence[str] = ()) -> tuple[list[Stage], list[Path]]:
    """The stages (dependency order) and notebooks a run needs; ``only`` holds figure prefixes such as "fig09"."""
    from dbsope.notebooks import list_notebooks

    notebooks = list_notebooks()
    if not only:
        return list(STAGES), notebooks
    known = {nb.stem[:5] for nb in notebooks} | {f for s in STAGES for f in s.figures}
    unknown = [f for f in only if f[:5] not in known]
    if unknown:
        raise ValueError(f"--only: no figure {unknown}; figures: {sorted(known)}")
    wanted = {f[:5] for f in only}
    names: set[str] = set()
    for stage in STAGES:
        if wanted & set(stage.figures):
            names |= {stage.name, *stage.needs}
    return [s for s in STAGES if s.name in names], [nb for nb in notebooks if nb.stem[:5] in wanted]


def reproduce(
    profile: str,
    *,
    only: Sequence[str] = (),
    fresh: bool = False,
    data_dir: str | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    figures_dir: str | None = None,
    out: Any = sys.stdout,
    precision: str = "float64",
) -> int:
    """Run the planned stages on one executor, then the notebooks; returns an exit code (0: all ok).
    ``precision``: the simulator arithmetic of every stage and figure ("float64", or the opt-in "float32", whose
    figures go to ``paths.precision_figures_dir``)."""
    from dbsope.config import quiet
    from dbsope.notebooks import NotebookError, run_notebook

    if profile not in PROFILE_NAMES:
        raise ValueError(f"profile must be one of {list(PROFILE_NAMES)}, got {profile!r}")
    check_precision(precision)
    if fresh:
        root = Path(data_dir) if data_dir else paths.default_root() / "fresh-data"
        if root.exists() and any(root.iterdir()):
            raise ValueError(
                f"--fresh recomputes into an empty data directory, but {root} is not empty; "
                "remove it or pass another --data-dir"
            )
        data_dir = str(root)
    data = str(paths.data_dir(data_dir))
    stages, notebooks = plan(only)
    figures = paths.precision_figures_dir(precision, figures_dir, profile)
    notebook_figures = figures_dir if precision == "float64" else str(figures)
    backend = "dask" if scheduler else ("processes" if workers and workers > 1 else "inprocess")
    planned = {s.name: s.cost_brain_s(profile) for s in stages}
    total = sum(planned.values())
    print(
        f"dbsope reproduce: profile {profile}, precision {precision}, data {data}, backend {backend}; stages "
        f"{[s.name for s in stages]} ({total:,.0f} simulated brain-seconds planned at most; cached artifacts are "
        f"loaded, not recomputed), then {len(notebooks)} notebooks into {figures}",
        file=out,
        flush=True,
    )
    done_brain_s, t_start = 0.0, time.perf_counter()
    from tqdm.auto import tqdm

    bar = tqdm(total=total or None, unit="brain-s", desc="stages", disable=quiet(), file=out)
    # In-process, torch's default threads on the tiny policy/agent networks cost up to a third of a stage's CPU
    # (docs/performance.md §1); one torch thread matches what every worker process gets (dbsope.parallel).
    from dbsope.experiments.ope_targets import task_threads  # imports torch: only when stages run

    torch_threads = task_threads(1) if backend == "inprocess" else contextlib.nullcontext()
    with (
        parallel.make_executor(
            backend, workers=workers if backend != "inprocess" else None, scheduler=scheduler
        ) as executor,
        torch_threads,
    ):
        for stage in stages:
            t0 = time.perf_counter()
            bar.set_postfix_str(stage.name)
            stage.run(profile, data, executor, precision)
            wall = time.perf_counter() - t0
            done_brain_s += planned[stage.name]
            bar.update(planned[stage.name])
            rate = (time.perf_counter() - t_start) / done_brain_s if done_brain_s else 0.0
            eta = rate * (total - done_brain_s)
            print(
                f"  stage {stage.name}: {wall:.1f} s wall (≤ {planned[stage.name]:,.0f} brain-s planned); "
                f"ETA of the remaining stages ≤ {eta / 60:.1f} min",
                file=out,
                flush=True,
            )
    bar.close()
    failures = []
    for nb in notebooks:
        try:
            run = run_notebook(
                nb, profile=profile, parameters={"precision": precision}, figures_dir=notebook_figures, data_dir=data
            )
            print(f"  {nb.stem}: ok in {run.wall_s:.1f} s", file=out, flush=True)
        except NotebookError as e:
            failures.append(nb.stem)
            print(f"  {nb.stem}: FAILED: {e}", file=out, flush=True)
    print(
        f"dbsope reproduce: {len(notebooks) - len(failures)}/{len(notebooks)} notebooks ok in "
        f"{time.perf_counter() - t_start:.0f} s" + (f"; failed: {failures}" if failures else ""),
        file=out,
    )
    return 1 if failures else 0


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser(
        "reproduce",
        help="run every stage in dependency order, then every figure notebook",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--profile", choices=PROFILE_NAMES, default="smoke")
    p.add_argument("--fresh", action="store_true", help="recompute everything into an empty data directory")
    p.add_argument("--only", nargs="+", default=[], metavar="FIG", help="figure prefixes, e.g. fig09 fig11")
    p.add_argument("--scheduler", default=None, help="a Dask scheduler address (tcp://host:8786)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: in-process)")
    p.add_argument("--data-dir", default=None)
    p.add_argument("--figures-dir", default=None)
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="float64",
        help="simulator arithmetic of every stage: float64 (default, the stored data) or the opt-in float32 kernel "
        "(about 2.9x faster; its artifacts are keyed apart)",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    if args.scheduler and args.workers:
        print(
            "dbsope reproduce: give --scheduler (a cluster) or --workers (local processes), not both", file=sys.stderr
        )
        return 2
    if args.workers is not None and args.workers < 1:
        print(f"dbsope reproduce: --workers must be >= 1, got {args.workers}", file=sys.stderr)
        return 2
    try:
        return reproduce(
            args.profile,
            only=args.only,
            fresh=args.fresh,
            data_dir=args.data_dir,
            scheduler=args.scheduler,
            workers=args.workers,
            figures_dir=args.figures_dir,
            precision=args.precision,
        )
    except ValueError as e:
        print(f"dbsope reproduce: {e}", file=sys.stderr)
        return 2
