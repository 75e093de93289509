"""Simulator speed: wall seconds per simulated brain-second per core, kernel vs numpy reference (issue 2, must-show 3).

Both implementations run single-threaded on the same PD brains with 130-Hz DBS in the same process; the ratio
reference/kernel is the machine-independent figure. Times are process CPU seconds (robust to other processes on a
shared machine; with one thread that is time per core); ``kernel_wall_*`` gives wall-clock seconds beside them. The goal is ≈ 0.05 s per brain-second per core for the kernel
(a hand-written vectorised C loop of this model on these machines), 0.1 s the floor. Also printed: the 2-thread
speed-up at B = 8 (parallel over brains). Use ``--quick`` for a shorter run.

    python benchmarks/bgm_speed.py --json
"""

from __future__ import annotations

import argparse
import json
import os
import time

from dbsope.bgm import BrainBatch


def seconds_per_brain_second(impl: str, n_brains: int, duration_ms: float, n_threads: int, repeats: int,
                             clock: str = "cpu") -> float:  # fmt: skip
    """Best of ``repeats``: process CPU seconds (``clock="cpu"``, all threads summed, so per core) or wall seconds
    × threads (``clock="wall"``) per simulated brain-second."""
    sim = BrainBatch.from_seed("pd", seed=0, n_brains=n_brains, impl=impl, n_threads=n_threads)
    sim.run(5.0, dbs_hz=130.0)  # load the library, touch every array
    timer = time.process_time if clock == "cpu" else time.perf_counter
    best = float("inf")
    for _ in range(repeats):
        t0 = timer()
        sim.run(duration_ms, dbs_hz=130.0)
        best = min(best, timer() - t0)
    scale = 1 if clock == "cpu" else n_threads
    return best * scale / (n_brains * duration_ms / 1000.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--quick", action="store_true", help="shorter simulated spans (noisier)")
    args = parser.parse_args()
    scale = 0.25 if args.quick else 1.0
    kernel_ms = {1: 2000.0, 8: 1000.0, 64: 250.0}
    reference_ms = {1: 20.0, 8: 20.0, 64: 10.0}
    out: dict[str, object] = {"batch_sizes": [1, 8, 64], "cpu_count": os.cpu_count()}
    kern, ref = {}, {}
    for B in (1, 8, 64):
        kern[B] = seconds_per_brain_second("kernel", B, kernel_ms[B] * scale, 1, 3)
        ref[B] = seconds_per_brain_second("reference", B, max(reference_ms[B] * scale, 5.0), 1, 1)
    out["kernel_s_per_brain_s_per_core"] = {str(b): round(v, 5) for b, v in kern.items()}
    wall = seconds_per_brain_second("kernel", 8, kernel_ms[8] * scale, 1, 3, clock="wall")
    out["kernel_wall_s_per_brain_s_b8"] = round(wall, 5)
    out["reference_s_per_brain_s_per_core"] = {str(b): round(v, 4) for b, v in ref.items()}
    out["reference_over_kernel"] = {str(b): round(ref[b] / kern[b], 1) for b in kern}
    two = seconds_per_brain_second("kernel", 8, 1000.0 * scale, 2, 3, clock="wall")
    out["kernel_2_threads_speedup_b8"] = round(2 * wall / two, 2)
    out["goal_s_per_brain_s_per_core"] = 0.05
    out["kernel_over_goal"] = {str(b): round(v / 0.05, 2) for b, v in kern.items()}
    if args.json:
        print(json.dumps(out))
    else:
        for key, value in out.items():
            print(f"{key:34s} {value}")


if __name__ == "__main__":
    main()
