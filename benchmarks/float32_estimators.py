"""The Experiment 5.1 estimators on float32 behaviour data, against the stored float64 estimates (issue 21, item 1:
"the same statistical results" of the float32 path, Figs. 9-10's numbers).

Repetition 0's behaviour data of every behaviour policy run at paper size on the opt-in float32 kernel into a
scratch data directory (never ``data/``), built as ``float32_stages.py`` builds its behaviour-data task (the stored
float64 controllers, the same seeds, ξ_β from the float32 calibration). Every family of the paper profile then
estimates the 20 targets on the first k episodes per behaviour, with the stored cell's seed, settings and producer
(``ope_estimates.produce_estimates``). Float32 and float64 brains diverge chaotically, so float32 data are a
re-drawn data set of the same protocol: the yardstick is the spread between the stored float64 repetitions 1 and 2
and repetition 0, not zero.

Pass rule per (problem, family, method, k), fixed before any number was seen: with d_r = |V̂_64(rep r) − V̂_64(rep 0)|
and d_32 = |V̂_32(rep 0) − V̂_64(rep 0)| over the 20 targets, mean d_32 ≤ max_r mean d_r **and** max d_32 ≤ max_r max
d_r (r = 1, 2). The figures' metrics (RMSE, Spearman ρ, regret@1 against the stored float64 ground truth,
``dbsope.ope.metrics``) pass when |m_32 − m_64(rep 0)| ≤ max_r |m_64(rep r) − m_64(rep 0)|.

    python benchmarks/float32_estimators.py [--problems frequency pattern] [--ks 15 3 6 9 12]
        [--families is deis ...] [--seed-noise failures|all] [--float32-truth] [--scratch DIR] [--out results.json]

``benchmarks/results/float32_estimators.{json,txt}``: ``--seed-noise all --float32-truth --out ...`` (the whole grid;
one thread: ≈ 10 CPU-min of float32 behaviour data, ≈ 12 of float32 estimates, ≈ 12 of float64 seed refits, ≈ 16 of
float32 ground truth).

Each float32 data set and estimate is a cache artifact in the scratch directory (the estimate keyed by the family's
code version, ``estimator_code_version``: a changed estimator is recomputed, and compared with the stored float64
artifact of that version), so a rerun only compares. Cells are computed in the order of ``--ks``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import float32_estimators_report as rp  # noqa: E402
import float32_stages as fs  # noqa: E402

PROBLEMS: tuple[str, ...] = ("frequency", "pattern")
REPETITION = 0
YARDSTICK_REPETITIONS: tuple[int, ...] = (1, 2)
METRICS: tuple[str, ...] = ("rmse", "spearman", "regret_at_1")
"""The metrics Figs. 9-10 draw (``dbsope.ope.metrics``)."""
SEED_OFFSET = 10_000
"""A failing cell is refitted on float64 repetition 0 with the estimator seed + this: the estimator's own seed noise
on the same data (into the scratch directory), reported beside the failure."""
SEED_NOISE: tuple[str, ...] = ("failures", "all")


@dataclasses.dataclass(frozen=True)
class CellRun:
    """What ``run_cells`` measured: one row per (k, problem, family, method), and per problem the ``data_overlap``,
    the stored float64 truths and (``float32_truth=True`` only) the ``float32_truths``."""

    rows: list[dict[str, Any]]
    overlap: dict[str, dict[str, float]]
    truths: dict[str, list[float]]
    truths32: dict[str, list[float]]


# ---------------------------------------------------------------------------------------------------- comparison
def abs_diff(a: Sequence[float], b: Sequence[float]) -> dict[str, Any]:
    """Mean and max of |a − b| over the targets where both are finite; ``nonfinite_mismatch``: targets where exactly
    one of them is finite."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"estimates must be 1-D of equal length, got {x.shape} and {y.shape}")
    both = np.isfinite(x) & np.isfinite(y)
    d = np.abs(x[both] - y[both])
    return {
        "mean": float(d.mean()) if d.size else math.nan,
        "max": float(d.max()) if d.size else math.nan,
        "n": int(d.size),
        "nonfinite_mismatch": int((np.isfinite(x) != np.isfinite(y)).sum()),
    }


def _within(value: float, bounds: Sequence[float]) -> bool:
    finite = [b for b in bounds if math.isfinite(b)]
    return math.isfinite(value) and bool(finite) and value <= max(finite)


def compare_estimates(est32: Sequence[float], est64: Sequence[Sequence[float]]) -> dict[str, Any]:
    """The pass rule of the module docstring; ``est64[r]``: the stored float64 estimates of repetition r (r = 0
    first, then the yardstick repetitions)."""
    if len(est64) < 2:
        raise ValueError(f"est64 needs repetition 0 and at least one yardstick repetition, got {len(est64)}")
    d32 = abs_diff(est32, est64[0])
    spreads = [abs_diff(e, est64[0]) for e in est64[1:]]
    mean_ok = _within(d32["mean"], [s["mean"] for s in spreads])
    max_ok = _within(d32["max"], [s["max"] for s in spreads])
    return {
        "d32": d32,
        "rep_spread": spreads,
        "mean_ok": mean_ok,
        "max_ok": max_ok,
        "pass": bool(mean_ok and max_ok and d32["nonfinite_mismatch"] == 0),
    }


def cell_metrics(estimates: Sequence[float], truths: Sequence[float]) -> dict[str, float]:
    """RMSE, Spearman ρ and regret@1 of one cell (``dbsope.ope.metrics``); NaN when an estimate is not finite
    (as ``ope_benchmark.metric_tables`` leaves such a cell out)."""
    from dbsope.ope import metrics

    e = np.asarray(estimates, dtype=np.float64)
    if not np.isfinite(e).all():
        return dict.fromkeys(METRICS, math.nan)
    table = metrics.metric_table(e, np.asarray(truths, dtype=np.float64))
    return {m: float(table[m]) for m in METRICS}


def compare_metrics(
    est32: Sequence[float],
    est64: Sequence[Sequence[float]],
    truths: Sequence[float],
    truths32: Sequence[float] | None = None,
) -> dict[str, dict[str, Any]]:
    """Per metric: its float32 value, the float64 values of every repetition, and whether |m_32 − m_64(rep 0)| ≤
    max_r |m_64(rep r) − m_64(rep 0)| (two NaNs count as equal). The float32 estimates are scored against
    ``truths32`` when given (a float32 replicate's own ground truth), the float64 ones always against ``truths``."""
    m32 = cell_metrics(est32, truths if truths32 is None else truths32)
    m64 = [cell_metrics(e, truths) for e in est64]
    out = {}
    for name in METRICS:
        a, ref = m32[name], m64[0][name]
        same_nan = math.isnan(a) and math.isnan(ref)
        diff = 0.0 if same_nan else abs(a - ref)
        spreads = [abs(m[name] - ref) for m in m64[1:]]
        ok = same_nan or diff == 0.0 or _within(diff, spreads)
        out[name] = {"float32": a, "float64": [m[name] for m in m64], "diff": diff, "spreads": spreads, "pass": ok}
    return out


# ---------------------------------------------------------------------------------------------------- arguments
def paper_config(problem: str) -> Any:
    from dbsope.experiments import ope_benchmark as ob

    return ob.benchmark_config(problem, "paper")


def check_args(problems: Sequence[str], ks: Sequence[int], families: Sequence[str]) -> None:
    """``ValueError`` naming the parameter and its allowed values (the paper profile's)."""
    bad = [p for p in problems if p not in PROBLEMS]
    if not problems or bad:
        raise ValueError(f"--problems: unknown {bad or 'none given'}; allowed: {list(PROBLEMS)}")
    for p in problems:
        cfg = paper_config(p)
        bad_k = [k for k in ks if k not in cfg.data_sizes]
        if not ks or bad_k:
            raise ValueError(f"--ks: {bad_k or 'none given'} not a {p} data size; allowed: {list(cfg.data_sizes)}")
        bad_f = [f for f in families if f not in cfg.families]
        if not families or bad_f:
            raise ValueError(f"--families: unknown {bad_f or 'none given'}; allowed: {list(cfg.families)}")


# ---------------------------------------------------------------------------------------------------- artifacts
def float32_data_keys(problem: str, scratch: str, stored: str) -> tuple[str, ...]:
    """Keys of repetition 0's float32 behaviour data (one per behaviour) in ``scratch``, computed when missing."""
    from dbsope import cache
    from dbsope.experiments import ope_targets as tg

    n_b = len(_behaviours(problem, stored))
    keys = []
    for i in range(REPETITION * n_b, (REPETITION + 1) * n_b):
        fs.run_benchmark_task(problem, "data", i)("float32", scratch, stored)
        task, version = fs._benchmark_task(problem, "data", i, "float32", scratch, stored)
        keys.append(cache.Cache(scratch).key(tg.BEHAVIOUR_DATA_KIND, task, version))
    return tuple(keys)


def _behaviours(problem: str, stored: str) -> list[Any]:
    from dbsope.experiments import ope_benchmark as ob

    return ob.policy_specs(paper_config(problem), stored)[1]


def copy_controllers(problem: str, scratch: str, stored: str) -> list[str]:
    """Copy the stored float64 controllers of ``problem``'s policies (``rl_checkpoint``) and the float64 ξ_β
    calibration their loading resolves into ``scratch``, so that ``produce_estimates(data_dir=scratch)`` builds
    the same 20 targets as the stored cells; returns what was copied (the MANIFEST is rebuilt after a copy)."""
    from dbsope import cache
    from dbsope.agents import training as tr
    from dbsope.envs import calibration as cal
    from dbsope.experiments import ope_benchmark as ob

    targets, behaviours = ob.policy_specs(paper_config(problem), stored)
    specs = [*targets, *behaviours]
    wanted = {("rl_checkpoint", k) for s in specs for k in (s.target_key, s.behaviour_key)}
    for s in specs:
        ccfg = cal.CalibrationConfig.for_env(tr.env_config(s.problem, s.training))
        wanted.add((cal.ARTIFACT_KIND, cache.Cache(stored).key(cal.ARTIFACT_KIND, ccfg, cal.code_version(ccfg))))
    copied = []
    for kind, key in sorted(wanted):
        src, dst = Path(stored) / kind / key, Path(scratch) / kind / key
        if not src.is_dir():
            raise FileNotFoundError(f"stored artifact {src} missing: the float64 controllers must be stored")
        if not dst.is_dir():
            tmp = dst.with_name(dst.name + ".partial")
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(src, tmp)
            tmp.rename(dst)
            copied.append(f"{kind}/{key}")
    if copied:
        cache.Cache(scratch).rebuild_manifest()
    return copied


def float32_estimate_task(problem: str, k: int, family: str, scratch: str, stored: str, data_keys: Sequence[str]):
    """The stored float64 cell of repetition 0 (targets, seed, settings, horizon) on the float32 data: its env at
    float32 with ξ_β from the float32 calibration in ``scratch`` (everything else asserted equal) and its data keys
    those of the float32 behaviour data. (``ope_diagnosis.estimate_task(..., precision="float32")`` names the data of
    float32-*trained* controllers, which this check does not train.)"""
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_diagnosis as od

    t64 = od.estimate_task(problem, REPETITION, k, family, stored)
    env = ob.behaviour_env(ob.with_precision(paper_config(problem), "float32"), scratch)
    if env != dataclasses.replace(t64.env, precision="float32", reward=env.reward):
        raise AssertionError(f"{problem} k={k} {family}: the float32 env differs beyond precision and ξ_β")
    return dataclasses.replace(t64, env=env, data_keys=tuple(data_keys))


def float32_estimates(task: Any, scratch: str) -> tuple[dict[str, Any], dict[str, float]]:
    """(estimates document, producer stats) of ``task`` in ``scratch``, computed with ``produce_estimates`` when
    missing (keyed by the family's code version)."""
    from dbsope import cache
    from dbsope.experiments import ope_estimates as est

    art = cache.Cache(scratch).get_or_compute(
        est.ESTIMATES_KIND,
        task,
        fs._timed(functools.partial(est.produce_estimates, task, data_dir=scratch)),
        code_version=est.estimator_code_version(task.family),
    )
    return art.json(est.ESTIMATES_FILE), fs._producer(art.meta)


def float64_estimates(problem: str, k: int, family: str, stored: str) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """The stored float64 documents of repetitions 0, 1, 2 of the cell, and repetition 0's producer stats."""
    from dbsope import cache
    from dbsope.experiments import ope_diagnosis as od
    from dbsope.experiments import ope_estimates as est

    store, version = cache.Cache(stored), est.estimator_code_version(family)
    arts = [
        store.load(est.ESTIMATES_KIND, od.estimate_task(problem, r, k, family, stored), version)
        for r in (REPETITION, *YARDSTICK_REPETITIONS)
    ]
    return [a.json(est.ESTIMATES_FILE) for a in arts], fs._producer(arts[0].meta)


def float32_truths(problem: str, scratch: str, stored: str) -> list[float]:
    """The 20 targets' ground truth J(π) on the float32 kernel (``float32_stages``' ground-truth task, the same
    brains; ≈ 24 CPU-s each), computed into ``scratch`` when missing."""
    from dbsope import cache
    from dbsope.experiments import ope_targets as tg

    values = []
    for i in range(len(stored_truths(problem, stored))):
        fs.run_benchmark_task(problem, "gt", i)("float32", scratch, stored)
        task, version = fs._benchmark_task(problem, "gt", i, "float32", scratch, stored)
        art = cache.Cache(scratch).load(tg.GROUND_TRUTH_KIND, task, version)
        values.append(float(art.json("summary.json")["value"]))
    return values


def float64_seed_noise(problem: str, k: int, family: str, scratch: str, stored: str) -> dict[str, dict[str, Any]]:
    """Per method: ``abs_diff`` between the stored float64 repetition-0 estimates and a refit of the same cell with
    seed + ``SEED_OFFSET`` (stored data read, the refit stored in ``scratch``)."""
    from dbsope import cache
    from dbsope.experiments import ope_diagnosis as od
    from dbsope.experiments import ope_estimates as est

    t64 = od.estimate_task(problem, REPETITION, k, family, stored)
    task = dataclasses.replace(t64, seed=t64.seed + SEED_OFFSET)
    art = cache.Cache(scratch).get_or_compute(
        est.ESTIMATES_KIND,
        task,
        fs._timed(functools.partial(est.produce_estimates, task, data_dir=stored)),
        code_version=est.estimator_code_version(family),
    )
    ref = float64_estimates(problem, k, family, stored)[0][0]["values"]
    return {m: abs_diff(v, ref[m]) for m, v in art.json(est.ESTIMATES_FILE)["values"].items()}


def stored_truths(problem: str, stored: str) -> list[float]:
    """The 20 targets' float64 ground truth J(π) (``summary.json`` value, the figures' truth)."""
    from dbsope import cache
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_targets as tg

    cfg = paper_config(problem)
    targets, _ = ob.policy_specs(cfg, stored)
    store = cache.Cache(stored)
    tasks = ob.ground_truth_tasks(cfg, targets, stored)
    return [
        float(store.load(tg.GROUND_TRUTH_KIND, t, tg.simulation_code_version(t.env)).json("summary.json")["value"])
        for t in tasks
    ]


def data_overlap(problem: str, data_keys: Sequence[str], scratch: str, stored: str) -> dict[str, float]:
    """How alike the float32 data are to float64 repetition 0 (same seeds) and, for scale, repetition 1 to
    repetition 0: the share of windows with the same action, and mean |Δ reward| per window, over all behaviours."""
    from dbsope import cache
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_targets as tg

    cfg, store = paper_config(problem), cache.Cache(stored)
    tasks = ob.behaviour_data_tasks(cfg, _behaviours(problem, stored), stored)
    n_b = len(data_keys)

    def load(root: str, key: str) -> Any:
        return tg.load_behaviour_data(cache.Cache(root).load_key(tg.BEHAVIOUR_DATA_KIND, key))

    def key64(i: int) -> str:
        return store.key(tg.BEHAVIOUR_DATA_KIND, tasks[i], tg.simulation_code_version(tasks[i].env))

    out: dict[str, list[float]] = {}
    for i in range(n_b):
        ref = load(stored, key64(REPETITION * n_b + i))
        for name, other in (("float32", load(scratch, data_keys[i])), ("rep1", load(stored, key64(n_b + i)))):
            a, b = np.asarray(other.actions), np.asarray(ref.actions)
            same = (a == b).reshape(*a.shape[:2], -1).all(-1)
            out.setdefault(f"{name}_same_action", []).append(float(same.mean()))
            out.setdefault(f"{name}_abs_reward_diff", []).append(float(np.abs(other.rewards - ref.rewards).mean()))
    return {k: float(np.mean(v)) for k, v in out.items()}


# ---------------------------------------------------------------------------------------------------- run
def run_cells(
    problems: Sequence[str],
    ks: Sequence[int],
    families: Sequence[str],
    scratch: str,
    stored: str | None = None,
    seed_noise: str = "failures",
    float32_truth: bool = False,
) -> CellRun:
    """Every (k, problem, family) cell in that order: float32 estimate (computed once) against the stored float64
    repetitions; one row per method. ``seed_noise``: refit float64 repetition 0 with another seed
    (``float64_seed_noise``) for the cells with a failing method ("failures") or for every cell ("all").
    ``float32_truth``: also the metrics of the float32 estimates against the float32 ground truth
    (``float32_truths``), what a float32 replicate reports, beside the float64 repetitions' against theirs."""
    if seed_noise not in SEED_NOISE:
        raise ValueError(f"--seed-noise must be one of {list(SEED_NOISE)}, got {seed_noise!r}")
    import os

    from dbsope import paths

    stored = str(paths.data_dir(stored))
    if Path(scratch).resolve() == Path(stored).resolve():
        raise ValueError(f"scratch must not be the stored data directory {stored!r}: float32 runs never write data/")
    check_args(problems, ks, families)
    os.environ["DBSOPE_THREADS"] = "1"
    Path(scratch).mkdir(parents=True, exist_ok=True)
    keys: dict[str, tuple[str, ...]] = {}
    truths: dict[str, list[float]] = {}
    truths32: dict[str, list[float]] = {}
    overlaps: dict[str, dict[str, float]] = {}
    for p in problems:
        keys[p] = float32_data_keys(p, scratch, stored)
        copy_controllers(p, scratch, stored)
        truths[p] = stored_truths(p, stored)
        if float32_truth:
            truths32[p] = float32_truths(p, scratch, stored)
        overlaps[p] = data_overlap(p, keys[p], scratch, stored)
        print(f"{p} data, float32 vs float64 rep 0 (rep 1 vs rep 0): {overlaps[p]}", file=sys.stderr, flush=True)
    rows = []
    for k in ks:
        for p in problems:
            for f in families:
                w0 = time.perf_counter()
                task = float32_estimate_task(p, k, f, scratch, stored, keys[p])
                doc32, p32 = float32_estimates(task, scratch)
                docs64, p64 = float64_estimates(p, k, f, stored)
                for method, v32 in doc32["values"].items():
                    v64 = [d["values"][method] for d in docs64]
                    rows.append(
                        {
                            "problem": p,
                            "family": f,
                            "method": method,
                            "k": k,
                            "n_tuples": int(doc32["n_tuples"]),
                            "float32": v32,
                            "float64": v64,
                            "estimates": compare_estimates(v32, v64),
                            "metrics": compare_metrics(v32, v64, truths[p]),
                            **(
                                {"metrics_float32_truth": compare_metrics(v32, v64, truths[p], truths32[p])}
                                if p in truths32
                                else {}
                            ),
                            "float32_producer": p32,
                            "float64_producer": p64,
                        }
                    )
                cell = rows[-len(doc32["values"]) :]
                if seed_noise == "all" or not all(r["estimates"]["pass"] for r in cell):
                    noise = float64_seed_noise(p, k, f, scratch, stored)
                    for r in cell:
                        r["seed_noise"] = noise[r["method"]]
                print(
                    f"{p} k={k} {f}: {rp.line(cell)} ({time.perf_counter() - w0:.1f} s)",
                    file=sys.stderr,
                    flush=True,
                )
    return CellRun(rows, overlaps, truths, truths32)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS), help=f"from {list(PROBLEMS)}")
    ap.add_argument(
        "--ks", nargs="+", type=int, default=[15, 3, 6, 9, 12], help="episodes per behaviour (paper: 3..15)"
    )
    ap.add_argument("--families", nargs="+", default=None, help="estimator families (default: the paper profile's)")
    ap.add_argument("--scratch", default=fs.DEFAULT_SCRATCH, help="data directory of the float32 artifacts")
    ap.add_argument("--data-dir", default=None, help="the stored float64 artifacts (default: dbsope.paths.data_dir)")
    ap.add_argument("--seed-noise", default="failures", choices=SEED_NOISE, help="cells refitted with another seed")
    ap.add_argument("--float32-truth", action="store_true", help="also score against float32 ground truth")
    ap.add_argument("--out", default="", help="also write the JSON here")
    args = ap.parse_args(argv)
    families = args.families or list(paper_config(PROBLEMS[0]).families)
    try:
        check_args(args.problems, args.ks, families)
    except ValueError as e:
        ap.error(str(e))
    import torch

    torch.set_num_threads(1)
    run = run_cells(args.problems, args.ks, families, args.scratch, args.data_dir, args.seed_noise, args.float32_truth)
    rows = run.rows
    print(rp.report(rows, run.overlap, {p: (run.truths[p], t) for p, t in run.truths32.items()}))
    if args.out:
        doc = {"repetition": REPETITION, "yardstick_repetitions": list(YARDSTICK_REPETITIONS), "data": run.overlap}
        doc |= {"seed_offset": SEED_OFFSET, "float32_truths": run.truths32, "summary": rp.summary(rows), "cells": rows}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    return 0 if all(r["estimates"]["pass"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
