"""``python -m dbsope.experiments.ope_benchmark``: Experiment 5.1 for one or both problems from a shell."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from typing import Any

from dbsope import cache, parallel
from dbsope.agents import training as tr
from dbsope.experiments.ope_benchmark.config import PROFILES, benchmark_config, with_precision
from dbsope.experiments.ope_benchmark.run import run_benchmark
from dbsope.experiments.ope_benchmark.tables import verdict
from dbsope.versions import PRECISIONS

PROG = "python -m dbsope.experiments.ope_benchmark"


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dbsope.experiments.ope_benchmark``: run Experiment 5.1 for one or both problems."""
    ap = argparse.ArgumentParser(prog=PROG, description="Experiment 5.1 (Figs. 9-10): OPE of 20 target controllers")
    ap.add_argument("--problem", choices=[*tr.PROBLEMS, "both"], default="both")
    ap.add_argument("--profile", choices=sorted(PROFILES), default="paper")
    ap.add_argument("--train-if-missing", action="store_true", help="train the controllers when not stored")
    ap.add_argument("--backend", choices=list(parallel.BACKENDS), default="inprocess")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler", default=None, help="Dask scheduler address (backend dask)")
    ap.add_argument("--n-threads", type=int, default=1, help="threads per task")
    ap.add_argument("--batch-size", type=int, default=8, help="brains per simulator call")
    ap.add_argument("--data-dir", default=None)
    ap.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="float64",
        help="simulator arithmetic of every stage: float64 (default, the stored data) or the opt-in float32 kernel",
    )
    ap.add_argument(
        "-p",
        "--set",
        action="append",
        default=[],
        metavar="FIELD=JSON",
        help='override a config field, e.g. -p behaviour_episode=5 -p \'families=["is","dlmdp"]\'',
    )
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
    if args.batch_size < 1:
        ap.error(f"--batch-size must be >= 1 (brains per simulator call), got {args.batch_size}")
    try:
        return _run_main(args, problems, overrides)
    except (ValueError, TypeError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except (cache.CacheMiss, cache.CacheError, OSError) as e:  # ConnectionError is an OSError
        print(f"{PROG}: {type(e).__name__}: {e.args[0] if e.args else e}", file=sys.stderr)
        return 1


def _run_main(args: argparse.Namespace, problems: Sequence[str], overrides: dict[str, Any]) -> int:
    with parallel.make_executor(args.backend, args.workers, args.scheduler, n_threads=args.n_threads) as ex:
        for p in problems:
            t0 = time.perf_counter()
            cfg = benchmark_config(p, args.profile, **{"train_if_missing": args.train_if_missing or None, **overrides})
            cfg = with_precision(cfg, args.precision)
            res = run_benchmark(cfg, args.data_dir, ex, batch_size=args.batch_size)
            gt = res.ground_truth_summary["targets"]
            print(
                f"{p}: ground truth mean {gt['mean']:.3f} (max {gt['max']:.3f}, min {gt['min']:.3f}, std "
                f"{gt['std']:.3f}); {time.perf_counter() - t0:.0f} s"
            )
            for c in res.claims:
                print(f"  {c['claim']}: {verdict(c['holds'])}")
            print(f"  targets span a wide range (std >= range / 3): {res.ground_truth_summary['wide_range']}")
    return 0
