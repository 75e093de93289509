"""Simulator speed: CPU seconds per simulated brain-second, the kernel against a hand-vectorised C baseline (issue 21).

Every implementation runs single-threaded on the same PD brains with 130-Hz DBS in the same process, and the
runs are interleaved (kernel, baseline, before, kernel, ...; best of ``--repeats``), so a busy shared machine slows
them alike. The figure of merit is the ratio kernel / baseline on the same machine: the baseline
(``benchmarks/bgm_c_baseline/bgm_baseline.c``) is the literal model as a straightforward C loop, 10 cells per
nucleus as the ``omp simd`` loop, built with ``-O3 -march=native -ffast-math``; issue 21 asks for ≤ 0.6. With
``--before REV`` the kernel.c of git revision REV (built with the current flags) runs beside them. Times are
process CPU seconds (with one thread, time per core); ``kernel_wall_s_per_brain_s_b8`` gives wall-clock seconds.
Also printed: the 2-thread speed-up at B = 8, the numpy reference at B = 1, 8, 64, and a check that the baseline
simulates the same model (firing rates of 8 brains × 2 s, kernel vs baseline). ``--quick``: shorter spans.

    python benchmarks/bgm_speed.py --json --before main
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import time

import numpy as np
from bgm_c_baseline import build

from dbsope.bgm import BrainBatch, kernel

BATCH_SIZES = (1, 4, 8, 16, 64)
KERNEL_MS = {1: 2000.0, 4: 1000.0, 8: 1000.0, 16: 500.0, 64: 250.0}
REFERENCE_MS = {1: 20.0, 8: 20.0, 64: 10.0}
GOAL_RATIO = 0.6


Lib = tuple[ctypes.CDLL | None, str]
"""A library to time (None: the kernel itself) and the precision BrainBatch runs it with."""


def seconds_per_brain_second(
    impl: str, n_brains: int, duration_ms: float, n_threads: int, lib: Lib = (None, "float64"), clock: str = "cpu"
) -> float:
    """One timed run: process CPU seconds (``clock="cpu"``, all threads summed, so per core) or wall seconds ×
    threads (``clock="wall"``) per simulated brain-second, on ``lib`` or the numpy reference."""
    with build.use_library(lib[0]):
        sim = BrainBatch.from_seed("pd", seed=0, n_brains=n_brains, impl=impl, n_threads=n_threads, precision=lib[1])
        sim.run(5.0, dbs_hz=130.0)  # load the library, touch every array
        timer = time.process_time if clock == "cpu" else time.perf_counter
        t0 = timer()
        sim.run(duration_ms, dbs_hz=130.0)
        elapsed = timer() - t0
    scale = 1 if clock == "cpu" else n_threads
    return elapsed * scale / (n_brains * duration_ms / 1000.0)


def interleaved(
    libs: dict[str, Lib], n_brains: int, duration_ms: float, repeats: int, n_threads: int = 1, clock: str = "cpu"
) -> dict[str, float]:
    """Best of ``repeats`` per library, the libraries taking turns within each repeat."""
    best = dict.fromkeys(libs, float("inf"))
    for _ in range(repeats):
        for name, lib in libs.items():
            t = seconds_per_brain_second("kernel", n_brains, duration_ms, n_threads, lib, clock)
            best[name] = min(best[name], t)
    return best


def same_model(libs: dict[str, Lib], n_brains: int = 8, duration_ms: float = 2000.0) -> dict[str, object]:
    """Mean firing rate per nucleus (Hz, th/stn/gpe/gpi) and its standard error over ``n_brains`` PD brains ×
    ``duration_ms``, without and with 130-Hz DBS, on each library: the baseline (-ffast-math) and float32 agree
    with the kernel statistically, not bitwise."""
    out: dict[str, object] = {}
    for dbs in (0.0, 130.0):
        for name, (lib, precision) in libs.items():
            with build.use_library(lib):
                sim = BrainBatch.from_seed("pd", seed=1, n_brains=n_brains, precision=precision)
                rates = sim.run(duration_ms, dbs_hz=dbs).rates_hz()
            se = rates.std(axis=0, ddof=1) / np.sqrt(n_brains)
            out[f"{name}_rates_hz_dbs{dbs:g}"] = [round(float(r), 2) for r in rates.mean(axis=0)]
            out[f"{name}_rates_se_hz_dbs{dbs:g}"] = [round(float(v), 2) for v in se]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--quick", action="store_true", help="shorter simulated spans (noisier)")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats per batch size (best is kept)")
    parser.add_argument("--before", metavar="REV", help="also time the kernel.c of this git revision")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    scale = 0.25 if args.quick else 1.0
    baseline = build.baseline_path()
    libs: dict[str, Lib] = {
        "kernel": (None, "float64"),
        "kernel_float32": (None, "float32"),
        "baseline": (build.load(baseline), "float64"),
    }
    out: dict[str, object] = {"batch_sizes": list(BATCH_SIZES), "cpu_count": os.cpu_count()}
    out["kernel_exp"] = build.exp_symbols(kernel.build())
    out["kernel_float32_exp"] = build.exp_symbols(kernel.build(precision="float32"))
    out["baseline_exp"] = build.exp_symbols(baseline)
    if args.before:
        before = build.kernel_at(args.before)
        libs["before"] = (build.load(before), "float64")
        out["before_rev"], out["before_exp"] = args.before, build.exp_symbols(before)
    times = {B: interleaved(libs, B, KERNEL_MS[B] * scale, args.repeats) for B in BATCH_SIZES}
    for name in libs:
        out[f"{name}_s_per_brain_s_per_core"] = {str(B): round(t[name], 5) for B, t in times.items()}
    for name in libs:
        if name != "baseline":
            out[f"{name}_over_baseline"] = {str(B): round(t[name] / t["baseline"], 3) for B, t in times.items()}
    if args.before:
        out["kernel_speedup_over_before"] = {str(B): round(t["before"] / t["kernel"], 3) for B, t in times.items()}
    out["goal_kernel_over_baseline"] = GOAL_RATIO
    kern = {"kernel": libs["kernel"]}
    wall = interleaved(kern, 8, KERNEL_MS[8] * scale, args.repeats, clock="wall")["kernel"]
    two = interleaved(kern, 8, KERNEL_MS[8] * scale, args.repeats, n_threads=2, clock="wall")["kernel"]
    out["kernel_wall_s_per_brain_s_b8"] = round(wall, 5)
    out["kernel_2_threads_speedup_b8"] = round(2 * wall / two, 2)
    ref = {B: seconds_per_brain_second("reference", B, max(REFERENCE_MS[B] * scale, 5.0), 1) for B in REFERENCE_MS}
    out["reference_s_per_brain_s_per_core"] = {str(B): round(v, 4) for B, v in ref.items()}
    out["reference_over_kernel"] = {str(B): round(v / times[B]["kernel"], 1) for B, v in ref.items()}
    checked = {k: libs[k] for k in ("kernel", "kernel_float32", "baseline")}
    out.update(same_model(checked, duration_ms=2000.0 * scale))
    if args.json:
        print(json.dumps(out))
    else:
        for key, value in out.items():
            print(f"{key:34s} {value}")


if __name__ == "__main__":
    main()
