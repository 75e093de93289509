"""Strong scaling of a ground-truth-like stage through ``dbsope.parallel`` (issue 9, must-show 2).

The stage: ``--episodes`` episodes (default 8) of the 135-Hz open-loop policy on the frequency MDP with 2-s windows,
1 warm-up window + ``--steps`` steps (default 3), cut into ``--chunks`` chunk tasks (default 4, so 1 and 2 workers
are both balanced). It runs on 1 and on 2 workers of one thread each (``DBSOPE_THREADS=1``) for every backend in
``--backends``, after an in-process single-thread baseline, all in this one run. Both pools of a backend are started
and warmed (every worker imports dbsope and loads the kernel) before the timed maps, which alternate between them so
a change of machine load hits both alike; start-up is printed separately. Every run's
Trajectories must equal the in-process baseline bit for bit (checked).

Printed per configuration: best-of-``--repeats`` wall seconds, the speed-up t(1 worker) / t(2 workers), and the
utilisation Σ task CPU seconds / (wall × workers): below 1 means the workers waited for a core (a shared machine).
With Linux autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled`` = 1, printed) the CPU is shared
between sessions, not processes: while other sessions keep the cores busy, the two workers split this session's
share and the speed-up stays near 1 whatever the executor does. The target (≥ 1.8 on 2 cores) needs an idle machine.

    python benchmarks/parallel_scaling.py            # processes and dask, 8 episodes × (1 + 3) windows of 2 s
    python benchmarks/parallel_scaling.py --json --backends processes --repeats 3
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from dataclasses import dataclass

import numpy as np

from dbsope.data import Trajectories
from dbsope.envs import FrequencyEnvConfig, RewardConfig
from dbsope.experiments.parallel_rollout import OpenLoopSpec, RolloutChunk, rollout_chunks, run_rollout_chunk
from dbsope.parallel import Executor, make_executor

FIELDS = ("states", "actions", "rewards", "next_states", "behavior_logp", "seeds")


@dataclass(frozen=True)
class Timed:
    data: Trajectories
    cpu_s: float
    pid: int


def timed_chunk(chunk: RolloutChunk) -> Timed:
    """One chunk task, with the worker's CPU seconds for it."""
    t0 = time.process_time()
    data = run_rollout_chunk(chunk)
    return Timed(data, time.process_time() - t0, os.getpid())


def warm_up(seconds: float) -> int:
    """Import the stack and load the kernel in a worker; the sleep keeps it busy so every worker gets one."""
    env = FrequencyEnvConfig(window_ms=100.0, horizon=1, reward=RewardConfig(xi_beta_mv2=9.9))
    run_rollout_chunk(RolloutChunk(env, OpenLoopSpec("frequency", 135.0), 0, 0, 1))
    time.sleep(seconds)
    return os.getpid()


def run_stage(ex: Executor, chunks: list[RolloutChunk]) -> tuple[float, float, Trajectories, int]:
    """Wall seconds of one map, its summed task CPU seconds, the data and the number of distinct worker pids."""
    t0 = time.perf_counter()
    out = ex.map(timed_chunk, chunks)
    wall = time.perf_counter() - t0
    return wall, sum(o.cpu_s for o in out), Trajectories.concatenate([o.data for o in out]), len({o.pid for o in out})


def check_same(a: Trajectories, b: Trajectories, what: str) -> None:
    for name in FIELDS:
        if not np.array_equal(getattr(a, name), getattr(b, name)):
            raise AssertionError(f"{what}: {name} differs from the in-process baseline")


def spin(seconds: float) -> int:
    """Pure-Python CPU work for ``seconds``: the iterations one core delivers."""
    t_end, n = time.perf_counter() + seconds, 0
    while time.perf_counter() < t_end:
        n += 1
    return n


def core_ceiling(seconds: float = 2.0, repeats: int = 3) -> float:
    """What 2 cores deliver here against 1: two processes spinning at once vs one alone (1 is the ideal 2.0 / 2).

    On a VM whose two vCPUs share a physical core, or with a busy neighbour, this is well below 2, and no executor
    can beat it; the speed-ups below are to be read against it."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(2) as pool:
        pool.map(spin, [0.2, 0.2])  # start both workers
        alone, both = 0, 0
        for _ in range(repeats):  # alternate, best of each: load changes hit both alike
            alone = max(alone, spin(seconds))
            both = max(both, sum(pool.map(spin, [seconds, seconds])))
    return both / alone


def _autogroup() -> str:
    try:
        with open("/proc/sys/kernel/sched_autogroup_enabled") as f:
            return f.read().strip()
    except OSError:
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=3, help="MDP steps of 2 s after the 2-s warm-up window")
    parser.add_argument("--chunks", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--backends", nargs="+", default=["processes", "dask"], choices=["processes", "dask"])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    os.environ["DBSOPE_THREADS"] = "1"  # the in-process baseline: one thread, like each worker
    os.environ.setdefault("DBSOPE_QUIET", "1")

    env = FrequencyEnvConfig(window_ms=2000.0, horizon=args.steps, reward=RewardConfig(xi_beta_mv2=9.9))
    chunk_size = -(-args.episodes // args.chunks)
    chunks = rollout_chunks(env, OpenLoopSpec("frequency", 135.0), args.episodes, seed=0, chunk_size=chunk_size)
    brain_s = sum(c.brain_seconds for c in chunks)
    out: dict[str, object] = {
        "stage": f"{args.episodes} episodes x (1 warm-up + {args.steps}) windows of 2 s, {len(chunks)} chunk tasks",
        "brain_seconds": brain_s,
        "cores_available": len(os.sched_getaffinity(0)),
        "load_avg_before": [round(x, 2) for x in os.getloadavg()],
        "sched_autogroup_enabled": _autogroup(),
    }

    out["machine_2core_ceiling"] = round(core_ceiling(), 2)

    with make_executor("inprocess", n_threads=1) as ex:
        warm_up(0.0)
        runs = [run_stage(ex, chunks) for _ in range(args.repeats)]
    baseline = runs[0][2]
    out["inprocess_wall_s"] = round(min(r[0] for r in runs), 3)
    out["inprocess_s_per_brain_s"] = round(min(r[0] for r in runs) / brain_s, 4)

    for backend in args.backends:
        with contextlib.ExitStack() as stack:
            executors = {}
            for workers in (1, 2):
                t0 = time.perf_counter()
                ex = stack.enter_context(make_executor(backend, workers=workers, n_threads=1))
                out[f"{backend}_{workers}w_workers_warmed"] = len(set(ex.map(warm_up, [0.5] * workers)))
                out[f"{backend}_{workers}w_startup_s"] = round(time.perf_counter() - t0, 2)
                executors[workers] = ex
            best: dict[int, tuple[float, float, Trajectories, int]] = {}
            for _ in range(args.repeats):  # alternate 1 and 2 workers: load changes hit both alike
                for workers, ex in executors.items():
                    run = run_stage(ex, chunks)
                    check_same(baseline, run[2], f"{backend} with {workers} workers")
                    if workers not in best or run[0] < best[workers][0]:
                        best[workers] = run
        for workers, (wall, cpu, _, used) in best.items():
            out[f"{backend}_{workers}w_wall_s"] = round(wall, 3)
            out[f"{backend}_{workers}w_utilisation"] = round(cpu / (wall * workers), 2)
            out[f"{backend}_{workers}w_workers_used"] = used
        out[f"{backend}_speedup_2w_over_1w"] = round(best[1][0] / best[2][0], 2)
        out[f"{backend}_speedup_over_machine_ceiling"] = round(
            best[1][0] / best[2][0] / out["machine_2core_ceiling"], 2
        )  # type: ignore[operator]
        out[f"{backend}_1w_over_inprocess"] = round(best[1][0] / out["inprocess_wall_s"], 2)  # type: ignore[operator]
    out["load_avg_after"] = [round(x, 2) for x in os.getloadavg()]
    starved = sorted(k for k, v in out.items() if k.endswith("_utilisation") and float(v) < 0.9)  # type: ignore
    if starved:
        out["note"] = (
            f"utilisation < 0.9 in {starved}: workers waited for a core (other sessions on the machine; "
            "with autogroup they split this session's share); these speed-ups understate idle-machine "
            "scaling"
        )
    out["bit_identical"] = True
    if args.json:
        print(json.dumps(out))
    else:
        for key, value in out.items():
            print(f"{key:34s} {value}")


if __name__ == "__main__":
    main()
