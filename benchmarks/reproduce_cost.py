"""Cost model of ``dbsope reproduce --profile paper`` from an empty data directory (issue 21, item 4).

Work: every task of the run, derived from the paper-profile configs (never hard-coded): simulated brain-s per
batch size, agent gradient updates, DL-MDP steps, estimator fits; the DAG as ``dbsope reproduce`` runs it
(``--schedule barrier``: stages in order, each ``executor.map`` a barrier, then the notebooks one after the other
in the main process) or only its data dependencies (``--schedule dag``: the lower bound a task-level scheduler
could reach).

Rates (CPU s, one thread), measured in this run unless given (``reproduce_cost_measure``): the kernel's CPU s per
brain-s at each batch size and ``--precision`` (float32: measured now on the float32 kernel), each simulating stage's
overhead CPU per brain-s beyond the kernel and its per-task setup (from ``benchmarks/stage_throughput.py --out
FILE``, passed as ``--throughput FILE``, else a quick measurement here), one agent gradient update per agent type,
one Alg. 1 DL-MDP step; the estimator fits from ``--fit-cpu`` (``reproduce_cost_fits``: by default the shipped
baseline, the stored artifacts' producer wall seconds scaled to CPU seconds by cells re-run on today's code; or
``stored``), divided by ``--estimator-speedup`` (a family, ``problem/family``, ``alg1_dlmdp``, or a JSON file).

Prediction: list scheduling of the tasks, in submission order, on N single-thread workers (N = 2, 8, 64), the
critical path (infinitely many workers), the per-stage table, and whether 2 workers meet issue 21's 3 h::

    python benchmarks/reproduce_cost.py [--throughput st.json] [--precision float32] [--kernel-speedup 1.5]
        [--estimator-speedup fqe=3 pattern/deis=6.2 dlmdp=3 feedforward=3 | speedups.json] [--json]
    python benchmarks/reproduce_cost.py --rates earlier.json --estimator-speedup ...   # no measuring
    python benchmarks/reproduce_cost.py --validate [--precision float32]   # real paper-size stages, predicted vs
                                                                          # measured CPU
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reproduce_cost_fits as fits  # noqa: E402
from reproduce_cost_fits import parse_speedups, stored_fit_cpu  # noqa: E402, F401
from reproduce_cost_plan import (  # noqa: E402, F401
    WINDOW_KEYS,
    Task,
    alg1_tasks,
    batches,
    benchmark_tasks,
    calibration_task,
    notebook_tasks,
    paper_plan,
    rollout_sim,
    training_tasks,
    updates_after_start,
)

GOAL_WALL_S = 3 * 3600.0
"""Issue 21's goal: the paper profile in 3 h wall on this 2-core machine."""


# ---------------------------------------------------------------------------------------------------- rates
@dataclass
class Rates:
    """CPU seconds (one thread) per unit of work."""

    kernel_cpu_per_brain_s: dict[int, float]
    overhead_cpu_per_brain_s: dict[str, float]
    setup_cpu_per_task: dict[str, float] = field(default_factory=dict)
    update_cpu: dict[str, float] = field(default_factory=dict)
    dlmdp_step_cpu: float = 0.0
    fit_cpu: dict[tuple[str, str, int], float] = field(default_factory=dict)
    kernel_speedup: float = 1.0
    estimator_speedup: dict[str, float] = field(default_factory=dict)
    agent_speedup: float = 1.0
    overhead_scale: float = 1.0

    def kernel(self, batch: int) -> float:
        known = sorted(self.kernel_cpu_per_brain_s)
        if batch in self.kernel_cpu_per_brain_s:
            return self.kernel_cpu_per_brain_s[batch]
        nearest = min(known, key=lambda b: (abs(b - batch), b))
        return self.kernel_cpu_per_brain_s[nearest]

    def task_cpu(self, t: Task) -> dict[str, float]:
        """The task's CPU seconds by part: kernel, sim overhead, setup, agent updates, DL-MDP, estimator fit."""
        kern = sum(bs * self.kernel(b) for _, b, bs in t.sim) / self.kernel_speedup
        over = sum(bs * self.overhead_cpu_per_brain_s.get(_base(k), 0.0) for k, _, bs in t.sim) * self.overhead_scale
        setup = max((self.setup_cpu_per_task.get(_base(k), 0.0) for k, _, _ in t.sim), default=0.0)
        upd = sum(n * self.update_cpu.get(a, 0.0) for a, n in t.updates) / self.agent_speedup
        dl = t.dlmdp_steps * self.dlmdp_step_cpu / self.estimator_speedup.get("alg1_dlmdp", 1.0)
        fit = 0.0
        if t.fit is not None:
            fit = self.fit_cpu.get(t.fit, 0.0) / fits.speedup_of(self.estimator_speedup, t.fit[0], t.fit[1])
        return {
            "kernel": kern,
            "sim_overhead": over,
            "setup": setup,
            "agent_updates": upd,
            "dlmdp": dl,
            "estimator": fit,
        }


def _base(kind: str) -> str:
    return "pattern_search" if kind.startswith("pattern_search") else kind


# ---------------------------------------------------------------------------------------------------- scheduling
def list_schedule(
    durations: Sequence[float], preds: Sequence[Sequence[int]], n_workers: int
) -> tuple[float, list[float]]:
    """List scheduling on ``n_workers`` identical workers: whenever a worker is free, it starts the lowest-index
    task whose predecessors have all finished (a task-level executor with submission order as priority; with the
    barrier predecessors this is the code's sequence of ``executor.map`` calls). Returns (makespan, start times)."""
    if n_workers < 1:
        raise ValueError(f"n_workers must be >= 1, got {n_workers}")
    n = len(durations)
    waiting = [len(set(ps)) for ps in preds]
    succs: list[list[int]] = [[] for _ in range(n)]
    for i, ps in enumerate(preds):
        if any(not 0 <= p < i for p in ps):
            raise ValueError(f"task {i}: predecessors must be earlier tasks, got {list(ps)}")
        for p in set(ps):
            succs[p].append(i)
    ready = [i for i in range(n) if waiting[i] == 0]
    heapq.heapify(ready)
    running: list[tuple[float, int]] = []
    starts = [0.0] * n
    now, idle, done = 0.0, n_workers, 0
    while done < n:
        while idle and ready:
            i = heapq.heappop(ready)
            starts[i] = now
            heapq.heappush(running, (now + durations[i], i))
            idle -= 1
        now, i = heapq.heappop(running)
        idle += 1
        done += 1
        for j in succs[i]:
            waiting[j] -= 1
            if waiting[j] == 0:
                heapq.heappush(ready, j)
    return max((s + d for s, d in zip(starts, durations, strict=True)), default=0.0), starts


def critical_path(durations: Sequence[float], preds: Sequence[Sequence[int]]) -> tuple[float, list[int]]:
    """The longest chain of the DAG (its length and task indices)."""
    best: list[float] = []
    back: list[int] = []
    for i, d in enumerate(durations):
        p = max(preds[i], key=lambda j: best[j], default=-1)
        best.append(d + (best[p] if p >= 0 else 0.0))
        back.append(p)
    if not best:
        return 0.0, []
    i = max(range(len(best)), key=best.__getitem__)
    path = []
    while i >= 0:
        path.append(i)
        i = back[i]
    return best[path[0]], path[::-1]


def predecessors(tasks: Sequence[Task], schedule: str) -> list[list[int]]:
    """``barrier``: every task waits for every task of the groups before it (the code's sequential maps; the
    notebooks run one after the other); ``dag``: only for the groups named in ``needs`` (and a stage's name
    stands for all its groups)."""
    if schedule not in ("barrier", "dag"):
        raise ValueError(f"schedule must be 'barrier' or 'dag', got {schedule!r}")
    order: list[str] = []
    for t in tasks:
        if t.group not in order:
            order.append(t.group)
    members: dict[str, list[int]] = {}
    for i, t in enumerate(tasks):
        members.setdefault(t.group, []).append(i)
        if t.stage != t.group:
            members.setdefault(t.stage, []).append(i)
    out: list[list[int]] = []
    for i, t in enumerate(tasks):
        if schedule == "barrier":
            g = order.index(t.group)
            ps = [j for j in range(i) if order.index(tasks[j].group) < g]
            if t.group == "notebooks":
                ps += [j for j in range(i) if tasks[j].group == "notebooks"]
        else:
            ps = sorted({j for n in t.needs for j in members.get(n, []) if j < i})
        out.append(sorted(set(ps)))
    return out


def predict(tasks: Sequence[Task], rates: Rates, workers: Sequence[int] = (2, 8, 64)) -> dict[str, Any]:
    """Per-stage CPU table, predicted wall time on each N (both schedules) and the critical paths."""
    parts = [rates.task_cpu(t) for t in tasks]
    durations = [sum(p.values()) for p in parts]
    stages: dict[str, dict[str, float]] = {}
    for t, p, d in zip(tasks, parts, durations, strict=True):
        row = stages.setdefault(t.stage, {"tasks": 0, "brain_s": 0.0, "cpu_s": 0.0, **{k: 0.0 for k in p}})
        row["tasks"] += 1
        row["brain_s"] += t.brain_s
        row["cpu_s"] += d
        for k, v in p.items():
            row[k] += v
    out: dict[str, Any] = {
        "stages": stages,
        "total_cpu_s": sum(durations),
        "total_brain_s": sum(t.brain_s for t in tasks),
        "wall_s": {},
        "critical_path": {},
    }
    for schedule in ("barrier", "dag"):
        preds = predecessors(tasks, schedule)
        out["wall_s"][schedule] = {str(n): list_schedule(durations, preds, n)[0] for n in workers}
        length, path = critical_path(durations, preds)
        out["critical_path"][schedule] = {"s": length, "tasks": [tasks[i].name for i in path]}
    out["task_cpu_s"] = {t.name: d for t, d in zip(tasks, durations, strict=True)}
    return out


# ---------------------------------------------------------------------------------------------------- output
def goal_line(pred: Mapping[str, Any], n_workers: str = "2") -> str:
    """Whether the prediction on ``n_workers`` meets issue 21's 3-h goal, on the code's schedule and the DAG's."""
    b, d = pred["wall_s"]["barrier"].get(n_workers), pred["wall_s"]["dag"].get(n_workers)
    if b is None:
        return f"3-h goal: no prediction for {n_workers} workers (pass --workers {n_workers})"
    verdict = "MEETS" if b <= GOAL_WALL_S else "misses"
    return (
        f"3-h goal on {n_workers} workers: {b / 3600:.2f} h on the code's schedule ({verdict} the goal"
        f"{'' if b <= GOAL_WALL_S else f' by {(b - GOAL_WALL_S) / 60:.0f} min'}), {d / 3600:.2f} h with data "
        "dependencies only"
    )


def report(pred: dict[str, Any], rates: Rates) -> str:
    lines = [
        "| stage | tasks | brain-s | kernel CPU-s | sim overhead | setup | agent updates | DL-MDP | estimators "
        "| CPU-s total |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in pred["stages"].items():
        lines.append(
            f"| {name} | {r['tasks']} | {r['brain_s']:,.0f} | {r['kernel']:,.0f} | {r['sim_overhead']:,.0f} "
            f"| {r['setup']:,.0f} | {r['agent_updates']:,.0f} | {r['dlmdp']:,.0f} | {r['estimator']:,.0f} "
            f"| {r['cpu_s']:,.0f} |"
        )
    lines.append(
        f"| total | {sum(r['tasks'] for r in pred['stages'].values())} | {pred['total_brain_s']:,.0f} | | | "
        f"| | | | {pred['total_cpu_s']:,.0f} ({pred['total_cpu_s'] / 3600:.2f} core-h) |"
    )
    lines.append("")
    lines.append("| workers N | wall, code's schedule (barriers) | wall, data dependencies only |")
    lines.append("|---|---|---|")
    for n in pred["wall_s"]["barrier"]:
        b, d = pred["wall_s"]["barrier"][n], pred["wall_s"]["dag"][n]
        lines.append(f"| {n} | {b / 3600:.2f} h ({b:,.0f} s) | {d / 3600:.2f} h ({d:,.0f} s) |")
    for schedule, cp in pred["critical_path"].items():
        lines.append(
            f"critical path ({schedule}): {cp['s']:,.0f} s = {cp['s'] / 3600:.2f} h through "
            f"{len(cp['tasks'])} tasks, longest: {max(cp['tasks'], key=pred['task_cpu_s'].get)}"
        )
    lines.append(goal_line(pred))
    lines.append(
        f"rates: kernel CPU s/brain-s {_fmt(rates.kernel_cpu_per_brain_s)} / {rates.kernel_speedup:g}; "
        f"overhead CPU s/brain-s {_fmt(rates.overhead_cpu_per_brain_s)}; update CPU s "
        f"{_fmt(rates.update_cpu)}; DL-MDP step {rates.dlmdp_step_cpu * 1e3:.2f} ms; estimator speed-ups "
        f"{rates.estimator_speedup or 'none'}"
    )
    return "\n".join(lines)


def _fmt(d: Mapping[Any, float]) -> str:
    return "{" + ", ".join(f"{k}: {v:.4f}" for k, v in d.items()) + "}"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--throughput", default="", help="JSON of benchmarks/stage_throughput.py --out (else measured)")
    ap.add_argument("--kernel-speedup", type=float, default=1.0)
    ap.add_argument("--agent-speedup", type=float, default=1.0, help="speed-up of the RL agents' updates")
    ap.add_argument("--overhead-scale", type=float, default=1.0, help="multiplies every stage's overhead")
    ap.add_argument(
        "--estimator-speedup",
        nargs="*",
        default=[],
        metavar="FAMILY=X",
        help='e.g. fqe=3 pattern/deis=6.2 dlmdp=3 feedforward=3 alg1_dlmdp=1, or a JSON file {"estimator_speedup": '
        "{...}}; applied to the --fit-cpu baseline (alg1_dlmdp: Alg. 1's fixed-step DL-MDP refits)",
    )
    ap.add_argument(
        "--fit-cpu",
        default=str(fits.DEFAULT_BASELINE) if fits.DEFAULT_BASELINE.is_file() else "stored",
        help="estimator fit costs: a baseline JSON of reproduce_cost_fits.py (default: the shipped one) or 'stored' "
        "(the artifacts' producer wall seconds)",
    )
    ap.add_argument(
        "--rates",
        default="",
        help="the measured rates of an earlier --json output (no measuring; --throughput, --precision and "
        "--fit-cpu are then those of that run, the speed-up factors apply anew)",
    )
    ap.add_argument("--precision", choices=("float64", "float32"), default="float64", help="the kernel's")
    ap.add_argument("--scratch", default=None, help="--validate --precision float32: the float32 data directory")
    ap.add_argument("--workers", type=int, nargs="+", default=[2, 8, 64])
    ap.add_argument("--split-training", action="store_true", help="the proposed one training task per controller")
    ap.add_argument("--profile", default="paper")
    ap.add_argument(
        "--validate",
        action="store_true",
        help="run real paper-profile stages (float64 ≈ 8 CPU-min, float32 ≈ 5 CPU-min) and compare",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    for name in ("kernel_speedup", "agent_speedup", "overhead_scale"):
        if not getattr(args, name) > 0:
            ap.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if any(n < 1 for n in args.workers):
        ap.error(f"--workers must be >= 1, got {args.workers}")
    from dbsope.agents.training import PROBLEMS
    from dbsope.experiments.ope_estimates import FAMILIES

    try:
        speedups = parse_speedups(args.estimator_speedup)
        fits.check_speedup_keys(speedups, list(FAMILIES), list(PROBLEMS))
        fits.load_fit_cpu(args.fit_cpu)
    except ValueError as e:
        ap.error(str(e))
    from reproduce_cost_measure import measured_rates, validate

    if args.rates:
        rates = rates_from_json(json.loads(Path(args.rates).read_text())["rates"])
    else:
        throughput = json.loads(Path(args.throughput).read_text()) if args.throughput else None
        rates = measured_rates(throughput, precision=args.precision, fit_cpu=args.fit_cpu)
    rates.kernel_speedup, rates.agent_speedup, rates.overhead_scale = (
        args.kernel_speedup,
        args.agent_speedup,
        args.overhead_scale,
    )
    rates.estimator_speedup = speedups
    tasks = paper_plan(args.profile, args.split_training)
    pred = predict(tasks, rates, args.workers)
    if args.validate:
        pred["validation"] = validate(rates, args.precision, args.scratch)
    pred["goal"] = {"wall_s": GOAL_WALL_S, "line": goal_line(pred)}
    pred["inputs"] = {"precision": args.precision, "fit_cpu": args.fit_cpu, "throughput": args.throughput}
    drift = fits.version_drift(args.fit_cpu) if not args.rates else []
    if drift:
        pred["inputs"]["fit_cpu_version_drift"] = drift
        print(
            f"note: data/ holds estimate artifacts of other code versions than the --fit-cpu baseline for {drift}: "
            "their --estimator-speedup must be measured against the baseline's code",
            file=sys.stderr,
        )
    if args.json:
        print(json.dumps({**pred, "rates": _jsonable(dataclasses.asdict(rates))}, indent=1))
    else:
        print(report(pred, rates))
        for row in pred.get("validation", []):
            print(
                f"validation {row['stage']}: predicted {row['predicted_cpu_s']:.1f} CPU-s, measured "
                f"{row['measured_cpu_s']:.1f} CPU-s ({row['measured_cpu_s'] / row['predicted_cpu_s'] - 1:+.1%}), "
                f"wall {row['measured_wall_s']:.1f} s"
            )
    return 0


def rates_from_json(d: Mapping[str, Any]) -> Rates:
    """The ``Rates`` of an earlier ``--json`` output (its measured rates; the speed-up factors are reset to 1)."""
    return Rates(
        kernel_cpu_per_brain_s={int(b): float(v) for b, v in d["kernel_cpu_per_brain_s"].items()},
        overhead_cpu_per_brain_s=dict(d["overhead_cpu_per_brain_s"]),
        setup_cpu_per_task=dict(d["setup_cpu_per_task"]),
        update_cpu=dict(d["update_cpu"]),
        dlmdp_step_cpu=float(d["dlmdp_step_cpu"]),
        fit_cpu={fits.parse_cell(k): float(v) for k, v in d["fit_cpu"].items()},
    )


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {
            (k if isinstance(k, str) else "/".join(map(str, k)) if isinstance(k, tuple) else str(k)): _jsonable(v)
            for k, v in x.items()
        }
    return x


if __name__ == "__main__":
    sys.exit(main())
