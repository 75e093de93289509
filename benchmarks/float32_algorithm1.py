"""Algorithm 1 (Fig. 11) on the float32 kernel against the stored float64 runs (issue 21: the "same statistical
results" of ``dbsope reproduce --precision float32`` for the ``ope_rl`` stage).

Each (method, seed) run is the paper-profile run of ``dbsope.experiments.ope_rl`` with ``precision="float32"``,
computed into a scratch data directory (never ``data/``; ξ_β from the float32 calibration there, computed if
missing), stored as its ``ope_rl_run`` artifact so a rerun only compares. Float32 and float64 brains diverge
chaotically, so a float32 run is another draw of the same run, not a copy: its statistics are compared with the
spread of the stored float64 runs over their 4 seeds. Per run, the statistics Fig. 11 uses:

- ``return``: the deployed policy's mean undiscounted return over the visits from ``claim_from_episode`` on;
- ``regret`` and ``rank_corr`` (OPE arm only): the mean over its selections of the regret of the chosen candidate
  and the Spearman correlation of the estimates with the held-out truth.

A float32 statistic x agrees when |x − m| ≤ ``TOLERANCE`` · s · √(1 + 1/n), m and s the mean and std (ddof 1) of
the n float64 seeds: a prediction interval for one more run of the same distribution (with n = 4 the 3-s interval
covers a t₃ draw with probability ≈ 0.94, so about one statistic in 17 fails by chance).

    python benchmarks/float32_algorithm1.py [--runs random:0 ope:0] [--scratch DIR] [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

TOLERANCE = 3.0
"""A float32 statistic agrees within this many prediction-interval standard deviations of the float64 seeds."""
DEFAULT_SCRATCH = "/tmp/dbsope_float32_stages"


def run_statistics(arrays: dict[str, np.ndarray], claim_from_episode: int) -> dict[str, float]:
    """Fig. 11's statistics of one run (module docstring); NaN-free means, ``regret`` / ``rank_corr`` only where
    the run made OPE selections."""
    episodes = np.asarray(arrays["visit_episode"])
    returns = np.asarray(arrays["return_undiscounted"], dtype=np.float64)
    late = episodes >= claim_from_episode
    if not late.any():
        raise ValueError(f"no visit at or after claim_from_episode={claim_from_episode}")
    stats = {"return": float(returns[late].mean())}
    for name in ("regret", "rank_corr"):
        values = np.asarray(arrays.get(name, []), dtype=np.float64)
        values = values[np.isfinite(values)]
        if values.size:
            stats[name] = float(values.mean())
    return stats


def agrees(x: float, reference: np.ndarray, tolerance: float = TOLERANCE) -> dict[str, Any]:
    """Whether ``x`` lies in the ``tolerance`` prediction interval of ``reference`` (module docstring)."""
    ref = np.asarray(reference, dtype=np.float64)
    if ref.size < 2:
        raise ValueError(f"reference needs at least 2 runs, got {ref.size}")
    m, s = float(ref.mean()), float(ref.std(ddof=1))
    half = s * math.sqrt(1 + 1 / ref.size)
    z = (x - m) / half if half > 0 else (0.0 if x == m else math.inf)
    return {"float32": x, "float64_mean": m, "float64_std": s, "n": int(ref.size), "z": z, "ok": abs(z) <= tolerance}


def parse_runs(specs: list[str], methods: tuple[str, ...], seeds: tuple[int, ...]) -> list[tuple[str, int]]:
    """``METHOD:SEED`` strings → (method, seed), each checked against the paper profile's methods and seeds."""
    runs = []
    for spec in specs:
        method, _, seed = spec.partition(":")
        if method not in methods or not seed.isdigit() or int(seed) not in seeds:
            raise ValueError(
                f"--runs: {spec!r} must be METHOD:SEED with METHOD in {list(methods)} and SEED in {list(seeds)}"
            )
        runs.append((method, int(seed)))
    return runs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", default=["random:0", "ope:0"], help="METHOD:SEED runs to make in float32")
    ap.add_argument("--scratch", default=DEFAULT_SCRATCH, help="float32 data directory (never data/)")
    ap.add_argument("--out", help="write the comparison as JSON here")
    args = ap.parse_args(argv)

    import torch

    from dbsope import cache, paths
    from dbsope.experiments import ope_rl
    from dbsope.experiments.ope_rl import ARTIFACT_KIND
    from dbsope.experiments.ope_rl_cache import RunTask, load_run, run_key_config, run_task

    torch.set_num_threads(1)
    stored = str(paths.data_dir(None))
    if Path(args.scratch).resolve() == Path(stored).resolve():
        ap.error(f"--scratch must not be the stored data directory {stored!r}")
    cfg64 = ope_rl.experiment_config("paper")
    cfg32 = ope_rl.experiment_config("paper", precision="float32")
    try:
        runs = parse_runs(args.runs, cfg64.methods, cfg64.seeds)
    except ValueError as e:
        ap.error(str(e))
    store64 = cache.Cache(stored)
    version64 = ope_rl.code_version(cfg64)
    reference: dict[str, dict[str, list[float]]] = {}
    for method in cfg64.methods:
        for seed in cfg64.seeds:
            key = store64.key(ARTIFACT_KIND, run_key_config(cfg64, method, seed, stored), version64)
            stats = run_statistics(load_run(store64.load_key(ARTIFACT_KIND, key)).arrays, cfg64.claim_from_episode)
            for name, value in stats.items():
                reference.setdefault(method, {}).setdefault(name, []).append(value)
    results = []
    for method, seed in runs:
        c0, t0 = time.process_time(), time.perf_counter()
        key = run_task(RunTask(cfg32, method, seed, str(Path(args.scratch).resolve())))
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        arrays = load_run(cache.Cache(args.scratch).load_key(ARTIFACT_KIND, key)).arrays
        for name, value in run_statistics(arrays, cfg32.claim_from_episode).items():
            row = {"method": method, "seed": seed, "statistic": name, **agrees(value, reference[method][name])}
            row["float64_same_seed"] = reference[method][name][cfg64.seeds.index(seed)]
            results.append(row)
        print(f"{method}:{seed} float32 run: {cpu:.0f} CPU-s this call ({wall:.0f} s wall; 0 if it was stored)")
    print(
        f"| run | statistic | float32 | float64 same seed | float64 mean ± std (n) | z | agrees (|z| ≤ {TOLERANCE:g}) |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in results:
        print(
            f"| {r['method']}:{r['seed']} | {r['statistic']} | {r['float32']:.3f} | {r['float64_same_seed']:.3f} | "
            f"{r['float64_mean']:.3f} ± {r['float64_std']:.3f} ({r['n']}) | {r['z']:+.2f} | "
            f"{'yes' if r['ok'] else 'no'} |"
        )
    n_ok = sum(r["ok"] for r in results)
    print(f"{n_ok} of {len(results)} statistics agree")
    if args.out:
        Path(args.out).write_text(json.dumps({"tolerance": TOLERANCE, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
