"""Float32 on real paper-profile stage tasks, against the stored float64 artifacts of the same tasks (issue 21, item 1).

Each stage task runs at paper size with the opt-in float32 kernel (``EnvConfig.precision = "float32"``) into a
scratch data directory (never ``data/``), with the stored float64 controllers, the same seeds (so the same brains)
and ξ_β from the float32 calibration, as ``dbsope reproduce --precision float32`` would give them; then every
statistic the figures use is compared with the stored float64 artifact of the same task. Float32 and float64
trajectories diverge chaotically, so means over independent units (brains, episodes) are compared, not trajectories:
a statistic passes when |mean_32 − mean_64| ≤ ``TOLERANCE_SE`` combined standard errors,
√(se_32² + se_64²), with se = std(ddof=1)/√n over the units (derived statistics propagate the errors).

    python benchmarks/float32_stages.py [--stages calibration open_loop gt_frequency ...] [--scratch DIR]
        [--out results.json]

Each finished float32 task is a cache artifact in the scratch directory (its producer CPU and wall seconds in the
meta), so a rerun only compares. ``reproduce_cost.py --validate --precision float32`` runs the same tasks and
compares their CPU with the cost model's prediction.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

TOLERANCE_SE = 3.0
"""A statistic agrees when its float32 and float64 means differ by at most this many combined standard errors."""
DEFAULT_SCRATCH = "/tmp/dbsope_float32_stages"
BATCH_SIZE = 8
"""``ope_benchmark``'s rollout batch size (``run_benchmark`` default)."""


@dataclass(frozen=True)
class Stat:
    """A mean over ``n`` independent units and its standard error."""

    mean: float
    se: float
    n: int

    @staticmethod
    def of(units: np.ndarray) -> Stat:
        u = np.asarray(units, dtype=np.float64).ravel()
        return Stat(float(u.mean()), float(u.std(ddof=1) / math.sqrt(u.size)), int(u.size))


def compare(s32: Stat, s64: Stat, tolerance_se: float = TOLERANCE_SE) -> dict[str, Any]:
    """The float32 − float64 difference in combined standard errors, and whether it is within ``tolerance_se``."""
    se = math.hypot(s32.se, s64.se)
    diff = s32.mean - s64.mean
    z = diff / se if se > 0 else (0.0 if diff == 0 else math.inf)
    return {
        "float32": dataclasses.asdict(s32),
        "float64": dataclasses.asdict(s64),
        "diff": diff,
        "z": z,
        "pass": bool(abs(z) <= tolerance_se),
    }


# ---------------------------------------------------------------------------------------------------- statistics
def calibration_stats(healthy_beta: np.ndarray, pd_beta: np.ndarray, healthy_e: np.ndarray, pd_e: np.ndarray):
    """Per-brain window means (units: brains) of both groups, and ξ_β = (β̄_healthy + β̄_PD)/2 (mdp.md §4)."""
    h, p = Stat.of(healthy_beta.mean(-1)), Stat.of(pd_beta.mean(-1))
    xi = Stat(0.5 * (h.mean + p.mean), 0.5 * math.hypot(h.se, p.se), h.n)
    return {
        "xi_beta_mv2": xi,
        "healthy_beta_bar_mv2": h,
        "pd_beta_bar_mv2": p,
        "healthy_e_bar": Stat.of(healthy_e.mean(-1)),
        "pd_e_bar": Stat.of(pd_e.mean(-1)),
    }


def open_loop_stats(states: dict[str, np.ndarray]) -> dict[str, Stat]:
    """ē and β̄ of every Figs. 5-6 run (``states[run]``: (B, W, 2, l)), per brain over its windows (units: brains)."""
    from dbsope.envs.rewards import window_means

    out = {}
    for key, s in states.items():
        e_bar, beta_bar = window_means(s)
        out[f"{key}/e_bar"] = Stat.of(e_bar.mean(-1))
        out[f"{key}/beta_bar_mv2"] = Stat.of(beta_bar.mean(-1))
    return out


def ground_truth_stats(rewards: np.ndarray, returns: np.ndarray) -> dict[str, Stat]:
    """J(π) (eq. 6, the Figs. 9-10 truth) and the mean reward per window (units: episodes)."""
    return {"value": Stat.of(returns), "mean_reward": Stat.of(rewards.mean(-1))}


def behaviour_stats(traj: Any, freqs_hz: Sequence[float] | None = None) -> dict[str, Stat]:
    """Per episode: discounted return, mean reward, mean ē and β̄ of the states, for frequency the mean Hz."""
    out = {
        "return_discounted": Stat.of(traj.episode_returns()),
        "mean_reward": Stat.of(traj.rewards.mean(-1)),
        "e_bar": Stat.of(traj.states[:, :, 0].mean((1, 2))),
        "beta_bar_mv2": Stat.of(traj.states[:, :, 1].mean((1, 2))),
    }
    if freqs_hz is not None:
        out["freq_hz"] = Stat.of(np.asarray(freqs_hz)[traj.actions].mean(-1))
    return out


# ---------------------------------------------------------------------------------------------------- stages
@dataclass(frozen=True)
class Stage:
    name: str
    run: Callable[[str, str, str], tuple[dict[str, Stat], dict[str, float]]]
    """(precision, data dir of that precision's artifacts, stored data dir) → (stats, producer stats)."""
    task: Callable[[], Any]
    """The cost model's ``Task`` of this stage (its brain-s and predicted CPU)."""


def _timed(compute: Callable[[Path], dict[str, Any]]) -> Callable[[Path], dict[str, Any]]:
    def run(out: Path) -> dict[str, Any]:
        c0 = time.process_time()
        stats = dict(compute(out) or {})
        stats["cpu_s"] = time.process_time() - c0
        return stats

    return run


def _producer(meta: dict[str, Any]) -> dict[str, float]:
    s = meta.get("stats", {})
    return {k: float(s[k]) for k in ("cpu_s", "wall_s") if k in s}


def _measured_cpu(root: str, name: str, compute: Callable[[], Any] | None = None) -> dict[str, float]:
    """CPU s of a producer that records only its wall time (``load_or_calibrate``, ``open_loop_figure_runs``):
    measured around ``compute`` when given, kept in ``root``/float32_stages_cpu.json for reruns."""
    path = Path(root) / "float32_stages_cpu.json"
    known = json.loads(path.read_text()) if path.exists() else {}
    if compute is not None:
        c0 = time.process_time()
        compute()
        known[name] = time.process_time() - c0
        path.write_text(json.dumps(known, indent=1) + "\n")
    return {"cpu_s": known[name]} if name in known else {}


def run_calibration(precision: str, root: str, stored: str) -> tuple[dict[str, Stat], dict[str, float]]:
    from dbsope import cache
    from dbsope.envs import calibration as cal

    cfg = cal.CalibrationConfig(precision=precision)  # type: ignore[arg-type]
    store, version = cache.Cache(root), cal.code_version(cfg)
    compute = None
    if precision != "float64" and not store.exists(cal.ARTIFACT_KIND, cfg, version):
        compute = lambda: cal.load_or_calibrate(cfg, root)  # noqa: E731
    cpu = _measured_cpu(root, "calibration", compute) if precision != "float64" else {}
    art = store.load(cal.ARTIFACT_KIND, cfg, version)
    a = art.arrays("windows.npz")
    stats = calibration_stats(a["healthy_beta_bar"], a["pd_beta_bar"], a["healthy_e_bar"], a["pd_e_bar"])
    return stats, {**_producer(art.meta), **cpu}


def run_open_loop(precision: str, root: str, stored: str) -> tuple[dict[str, Stat], dict[str, float]]:
    from dbsope import cache
    from dbsope.envs.fingerprint import simulated_code_version
    from dbsope.experiments import open_loop_runs as ol

    cfg = ol.OpenLoopFigConfig(**ol.FIG_PROFILES["paper"], precision=precision)  # type: ignore[arg-type]
    store, version = cache.Cache(root), simulated_code_version("bgm", precision)
    compute = None
    if precision != "float64" and not store.exists("open_loop_biomarkers", cfg, version):
        compute = lambda: ol.open_loop_figure_runs(cfg, root)  # noqa: E731
    cpu = _measured_cpu(root, "open_loop", compute) if precision != "float64" else {}
    art = store.load("open_loop_biomarkers", cfg, version)  # float64: loaded, never computed into data/
    a = art.arrays("runs.npz")
    return open_loop_stats({key: a[f"{key}.states"] for key, _, _ in ol.RUNS}), {**_producer(art.meta), **cpu}


def _benchmark_task(problem: str, kind: str, index: int, precision: str, root: str, stored: str) -> tuple[Any, str]:
    """The stored float64 task (controllers and seeds from the shipped data); at float32 its environment at
    float32 precision with ξ_β from the float32 calibration in ``root`` (everything else asserted equal)."""
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_targets as tg

    cfg = ob.benchmark_config(problem, "paper")  # type: ignore[arg-type]
    targets, behaviours = ob.policy_specs(cfg, stored)
    if kind == "data":
        task = ob.behaviour_data_tasks(cfg, behaviours, stored)[index]
        env = ob.behaviour_env(ob.with_precision(cfg, precision), root)
    else:
        task = ob.ground_truth_tasks(cfg, [*targets, *behaviours], stored)[index]
        env = ob.ground_truth_env(ob.with_precision(cfg, precision), root)
    if env != dataclasses.replace(task.env, precision=precision, reward=env.reward):
        raise AssertionError(f"{problem} {kind} {index}: the {precision} env differs beyond precision and ξ_β")
    task = dataclasses.replace(task, env=env)
    return task, tg.simulation_code_version(env)


def run_benchmark_task(
    problem: str, kind: str, index: int
) -> Callable[[str, str, str], tuple[dict[str, Stat], dict[str, float]]]:
    def run(precision: str, root: str, stored: str) -> tuple[dict[str, Stat], dict[str, float]]:
        import functools

        from dbsope import cache
        from dbsope.data import Trajectories
        from dbsope.experiments import ope_targets as tg

        task, version = _benchmark_task(problem, kind, index, precision, root, stored)
        art_kind = tg.BEHAVIOUR_DATA_KIND if kind == "data" else tg.GROUND_TRUTH_KIND
        produce = tg.produce_behaviour_data if kind == "data" else tg.produce_ground_truth
        store = cache.Cache(root)
        if precision == "float64":
            art = store.load(art_kind, task, version)
        else:
            art = store.get_or_compute(
                art_kind,
                task,
                _timed(functools.partial(produce, task, data_dir=stored, batch_size=BATCH_SIZE)),
                code_version=version,
            )
        if kind == "data":
            freqs = getattr(task.env, "freqs_hz", None)
            stats = behaviour_stats(Trajectories.load(art.file(tg.TRAJECTORIES_FILE)), freqs)
        else:
            a = art.arrays(tg.GROUND_TRUTH_FILE)
            stats = ground_truth_stats(a["rewards"], a["returns_discounted"])
        return stats, _producer(art.meta)

    return run


def _plan_task(name: str) -> Callable[[], Any]:
    def find() -> Any:
        import reproduce_cost as rc

        if name == "calibration":
            return rc.calibration_task()
        if name == "open_loop":
            return rc.notebook_tasks("paper")[0]
        problem, _, rest = name.partition("/")
        return next(t for t in rc.benchmark_tasks(problem, "paper") if t.name == f"ope_{problem}/{rest}")

    return find


STAGES: dict[str, Stage] = {
    "calibration": Stage("calibration", run_calibration, _plan_task("calibration")),
    "open_loop": Stage("open_loop", run_open_loop, _plan_task("open_loop")),
    "gt_frequency_0": Stage("gt_frequency_0", run_benchmark_task("frequency", "gt", 0), _plan_task("frequency/gt_0")),
    "gt_pattern_0": Stage("gt_pattern_0", run_benchmark_task("pattern", "gt", 0), _plan_task("pattern/gt_0")),
    "data_pattern_r0_b0": Stage(
        "data_pattern_r0_b0", run_benchmark_task("pattern", "data", 0), _plan_task("pattern/data_r0_b0")
    ),
    "data_frequency_r0_b0": Stage(
        "data_frequency_r0_b0", run_benchmark_task("frequency", "data", 0), _plan_task("frequency/data_r0_b0")
    ),
}
"""Every stage this benchmark can run, cheapest first: ξ_β, the Figs. 5-6 open-loop runs, the ground truth of the
first trained target of each problem (Figs. 9-10's truth), the first behaviour-data task of each problem."""


def run_stages(names: Sequence[str], scratch: str, stored: str | None = None) -> list[dict[str, Any]]:
    """Each stage at float32 into ``scratch`` (computed once), compared with its float64 artifact in ``stored``."""
    import os

    from dbsope import paths

    stored = str(paths.data_dir(stored))
    if Path(scratch).resolve() == Path(stored).resolve():
        raise ValueError(f"scratch must not be the stored data directory {stored!r}: float32 runs never write data/")
    unknown = [n for n in names if n not in STAGES]
    if unknown:
        raise ValueError(f"stages: unknown {unknown}; allowed: {list(STAGES)}")
    os.environ["DBSOPE_THREADS"] = "1"
    Path(scratch).mkdir(parents=True, exist_ok=True)
    rows = []
    for name in names:
        stage = STAGES[name]
        w0 = time.perf_counter()
        s32, p32 = stage.run("float32", scratch, stored)
        s64, p64 = stage.run("float64", stored, stored)
        stats = {k: compare(s32[k], s64[k]) for k in s64}
        task = stage.task()
        rows.append(
            {
                "stage": name,
                "task": task.name,
                "brain_s": task.brain_s,
                "float32_producer": p32,
                "float64_producer": p64,
                "stats": stats,
                "all_pass": all(v["pass"] for v in stats.values()),
                "elapsed_s": time.perf_counter() - w0,
            }
        )
        print(f"{name}: {_line(rows[-1])}", file=sys.stderr, flush=True)
    return rows


def _line(row: dict[str, Any]) -> str:
    worst = max(row["stats"].items(), key=lambda kv: abs(kv[1]["z"]))
    return (
        f"{len(row['stats'])} statistics, {'all within' if row['all_pass'] else 'NOT all within'} "
        f"{TOLERANCE_SE:g} SE (largest |z| {abs(worst[1]['z']):.2f}: {worst[0]}); float32 producer "
        f"{row['float32_producer']}"
    )


def report(rows: Sequence[dict[str, Any]]) -> str:
    lines = [
        f"| stage | statistic | n | float64 mean ± se | float32 mean ± se | z | within {TOLERANCE_SE:g} SE |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for k, v in r["stats"].items():
            a, b = v["float64"], v["float32"]
            lines.append(
                f"| {r['stage']} | {k} | {a['n']} | {a['mean']:.4g} ± {a['se']:.2g} | {b['mean']:.4g} ± "
                f"{b['se']:.2g} | {v['z']:+.2f} | {'yes' if v['pass'] else '**no**'} |"
            )
    n_stats = sum(len(r["stats"]) for r in rows)
    n_pass = sum(v["pass"] for r in rows for v in r["stats"].values())
    lines.append("")
    lines.append(f"{n_pass} of {n_stats} statistics within {TOLERANCE_SE:g} combined standard errors.")
    lines.append("")
    lines.append("| stage | brain-s | float32 CPU-s | float32 wall s | float64 wall s (stored producer) |")
    lines.append("|---|---|---|---|---|")
    for r in rows:
        p32, p64 = r["float32_producer"], r["float64_producer"]
        lines.append(
            f"| {r['stage']} | {r['brain_s']:,.0f} | {p32.get('cpu_s', float('nan')):.1f} | "
            f"{p32.get('wall_s', float('nan')):.1f} | {p64.get('wall_s', float('nan')):.1f} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stages", nargs="+", default=list(STAGES), help=f"from {list(STAGES)}")
    ap.add_argument("--scratch", default=DEFAULT_SCRATCH, help="data directory of the float32 artifacts")
    ap.add_argument("--data-dir", default=None, help="the stored float64 artifacts (default: dbsope.paths.data_dir)")
    ap.add_argument("--out", default="", help="also write the JSON here")
    args = ap.parse_args(argv)
    unknown = [n for n in args.stages if n not in STAGES]
    if unknown:
        ap.error(f"--stages: unknown {unknown}; allowed: {list(STAGES)}")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import torch

    torch.set_num_threads(1)
    rows = run_stages(args.stages, args.scratch, args.data_dir)
    print(report(rows))
    if args.out:
        doc = {"tolerance_se": TOLERANCE_SE, "batch_size": BATCH_SIZE, "stages": rows}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    return 0 if all(r["all_pass"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
