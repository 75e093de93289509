"""Throughput of every simulating stage of ``dbsope reproduce --profile paper`` as a share of the kernel's own
(issue 21, item 2: goal >= 90 %).

Each stage runs shortened (the paper profile's configs, policies, batch sizes and thread count; fewer episodes or
steps) in one process, one thread (kernel ``n_threads=1``, torch 1 intra-op thread), and is timed in process CPU
seconds. Its throughput (simulated brain-s per CPU-s) is divided by the kernel's own, measured in the same run on
``BrainBatch.run`` at every batch size the stage used (PD brains, 130-Hz DBS, one 2-s window per call; the
``bgm_speed.py`` convention), weighted by the brain-s simulated at each batch size::

    share = sum_B brain_s(B) * kernel_cpu_per_brain_s(B) / stage_cpu_s

The rest of the stage's CPU time is split, by timers around the calls, into: ``kernel_stimulus`` (the C kernel
call inside the stage beyond its standalone time after the stage: machine-load noise, since the stimulation itself
changes the kernel's cost by <= 1 %), ``sim_wrapper`` (the Python of ``BrainBatch.run`` beyond its standalone share),
``env`` (``DBSEnv.reset``/``step`` beyond the simulator: biomarkers, state, reward), ``policy`` (``act`` of every
policy / agent, outermost call only), ``agent_learn`` (``observe`` + ``update`` of learning agents), ``other``
(logging, saving, deep copies, loading). ``--threads default`` runs with the in-process defaults of
``dbsope reproduce`` without ``--workers`` (kernel and torch on every core) to show oversubscription;
``--cprofile STAGE`` prints that stage's top functions.

The reference measured once after a stage sees another moment's machine load than the stage did. So the paired
reference (``--pair-every N``, default 3; ``_stage_meters``) also runs the same standalone case at the stage's batch
size right after every N-th simulator call of the stage, on brains of its own, its CPU left out of the stage:
``share_of_kernel_paired`` is the stage's throughput over the kernel's at the same moments. The kernel's cost per
brain-s does not depend on the stimulation (0-180 Hz, patterns, healthy or PD; ``docs/performance.md`` §1), so 130 Hz
stands in for every stage's own stimuli.

    python benchmarks/stage_throughput.py [--quick] [--json] [--stages gt_pattern,alg1] [--cprofile gt_pattern]
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import functools
import io
import json
import os
import pstats
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from _stage_meters import Meter, instrumented  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

WINDOW_MS = 2000.0
CATEGORIES = ("kernel", "kernel_stimulus", "sim_wrapper", "env", "policy", "agent_learn", "setup", "other")


# ---------------------------------------------------------------------------------------------------- the kernel
def kernel_cpu_per_brain_s(n_brains: int) -> float:
    """CPU s per simulated brain-s of ``BrainBatch.run`` (kernel, 1 thread) at batch size ``n_brains``."""
    return _kernel_rates(n_brains)[0]


def kernel_call_cpu_per_brain_s(n_brains: int) -> float:
    """The part of ``kernel_cpu_per_brain_s`` spent in the C call (``dbsope.bgm.kernel.run``)."""
    return _kernel_rates(n_brains)[1]


@functools.cache
def _kernel_rates(n_brains: int, n_windows: int = 2, repeats: int = 2) -> tuple[float, float]:
    """(BrainBatch.run, kernel.run) CPU s per brain-s: best of ``repeats`` runs of ``n_windows`` 2-s windows after
    a warm-up window (PD, 130-Hz DBS)."""
    from dbsope.bgm import BrainBatch
    from dbsope.bgm import kernel as kernel_module

    sim = BrainBatch("pd", list(range(1000, 1000 + n_brains)), impl="kernel", n_threads=1)
    sim.run(WINDOW_MS, dbs_hz=130.0)
    real = kernel_module.run
    spent = [0.0]

    def timed(**kwargs: Any) -> Any:
        t = time.process_time()
        try:
            return real(**kwargs)
        finally:
            spent[0] += time.process_time() - t

    best, best_call = float("inf"), float("inf")
    kernel_module.run = timed
    try:
        for _ in range(repeats):
            spent[0] = 0.0
            t0 = time.process_time()
            for _ in range(n_windows):
                sim.run(WINDOW_MS, dbs_hz=130.0)
            elapsed = time.process_time() - t0
            if elapsed < best:
                best, best_call = elapsed, spent[0]
    finally:
        kernel_module.run = real
    scale = n_brains * n_windows * WINDOW_MS / 1000.0
    return best / scale, best_call / scale


# ---------------------------------------------------------------------------------------------------- stages
@dataclasses.dataclass(frozen=True)
class Shortening:
    """How much shorter than the paper profile each stage runs (``--quick`` halves the steps)."""

    train_horizon: int = 100
    data_horizon: int = 20
    gt_episodes: int = 10
    alg1_horizon: int = 100
    openloop_windows: int = 2
    search_patterns: int = 4


def _stored_data() -> str:
    from dbsope import paths

    return str(paths.data_dir(None))


def _xi_beta(problem: str) -> float:
    from dbsope.agents import training as tr
    from dbsope.envs.calibration import resolved_reward

    env = tr.env_config(problem, tr.training_config("paper"))
    return resolved_reward(env, _stored_data()).xi_beta_mv2


def stage_training(problem: str, sh: Shortening, tmp: Path) -> str:
    """``train_problem``: the 4 controllers of one problem on one batch of 4 brains (paper: 50 episodes x 200
    steps); here 1 episode of ``train_horizon`` steps (updates start at step 64), ξ_β = the stored calibration."""
    from dbsope.agents import training as tr

    training = tr.training_config("paper", n_episodes=1, horizon=sh.train_horizon, xi_beta_mv2=_xi_beta(problem))
    tr.train_controllers(problem, training=training, data_dir=str(tmp / f"train_{problem}"))
    return f"1 episode x {sh.train_horizon} steps, B = 4 (one brain per controller)"


def _benchmark_cfg(problem: str) -> Any:
    from dbsope.experiments import ope_benchmark as ob

    return ob.benchmark_config(problem, "paper")


def stage_behaviour(problem: str, sh: Shortening, tmp: Path) -> str:
    """One behaviour-data task (paper: 15 episodes x 200 steps, batch 8); here 15 episodes x ``data_horizon``."""
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_targets as tg

    cfg, root = _benchmark_cfg(problem), _stored_data()
    _, behaviours = ob.policy_specs(cfg, root)
    task = ob.behaviour_data_tasks(cfg, behaviours, root)[0]
    task = dataclasses.replace(task, env=dataclasses.replace(task.env, horizon=sh.data_horizon))
    out = tmp / f"data_{problem}"
    out.mkdir()
    tg.produce_behaviour_data(task, out, data_dir=root, batch_size=8)
    return f"{task.n_episodes} episodes x {sh.data_horizon} steps of {task.policy.name}, batch 8"


def stage_ground_truth(problem: str, sh: Shortening, tmp: Path) -> str:
    """One ground-truth task of a synthetic target (paper: 50 episodes x T_gt = 15, batch 8 → 6 x 8 + 2); here
    ``gt_episodes`` episodes (8 + 2)."""
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_targets as tg

    cfg, root = _benchmark_cfg(problem), _stored_data()
    targets, behaviours = ob.policy_specs(cfg, root)
    task = ob.ground_truth_tasks(cfg, [*targets, *behaviours], root)[4]
    task = dataclasses.replace(task, n_episodes=sh.gt_episodes)
    out = tmp / f"gt_{problem}"
    out.mkdir()
    tg.produce_ground_truth(task, out, data_dir=root, batch_size=8)
    return f"{task.n_episodes} episodes x {task.n_steps} steps of {task.policy.name}, batch 8"


def stage_alg1(sh: Shortening, tmp: Path, meter: Meter) -> str:
    """Algorithm 1, the simulating part: a visit (1 brain, DQN learning online) and the held-out truth of the 4
    candidates (3 brains x T_gt); the offline updates between them are timed apart (``offline_updates``)."""
    from dbsope.experiments import ope_rl, ope_rl_algorithm

    cfg = ope_rl.experiment_config(
        "paper",
        n_episodes=2,
        f_patient=2,
        horizon=sh.alg1_horizon,
        truth_for_random=True,
        xi_beta_mv2=_xi_beta("frequency"),
    )
    real = ope_rl_algorithm._offline_episode

    def offline(*args: Any) -> None:
        with meter.timing("offline_updates"):
            real(*args)

    ope_rl_algorithm._offline_episode = offline
    try:
        ope_rl.run_algorithm1(cfg, "random", 0, n_threads=meter_threads(), torch_threads=torch_threads())
    finally:
        ope_rl_algorithm._offline_episode = real
    return f"1 visit of {sh.alg1_horizon} steps (B = 1) + truth 4 x 3 brains x {cfg.truth_steps} steps (B = 3)"


def stage_calibration(sh: Shortening, tmp: Path) -> str:
    """The ξ_β calibration (paper size: 2 groups x 10 brains x (1 + 3) windows, B = 10), not stored."""
    from dbsope.envs.calibration import CalibrationConfig, calibrate

    calibrate(CalibrationConfig(), progress=False)
    return "full size: 2 x 10 brains x 4 windows, B = 10"


def stage_openloop(sh: Shortening, tmp: Path) -> str:
    """Figs. 5-6's six open-loop runs (paper: 8 brains x (1 + 10) windows each, B = 8); here ``openloop_windows``."""
    from dbsope.experiments import open_loop_runs as ol

    cfg = ol.OpenLoopFigConfig(**{**ol.FIG_PROFILES["paper"], "n_windows": sh.openloop_windows})
    env = ol.EnvConfig(window_ms=cfg.window_ms, state_period_ms=cfg.state_period_ms, impl=cfg.impl)
    for _, cond, f in ol.RUNS:
        ol.run_open_loop(env, cond, f, cfg.n_brains, cfg.n_windows, cfg.seed)
    return f"6 runs x 8 brains x (1 + {sh.openloop_windows}) windows, B = 8"


def stage_pattern_search(sh: Shortening, tmp: Path) -> str:
    """The Fig. 5 pattern search's objective (paper: CEM populations on 4 training brains, 4 windows, B = 4)."""
    from dbsope.experiments import pattern_search_plan as psp
    from dbsope.experiments.pattern_search import BrainObjective

    cfg = psp.PatternSearchConfig()
    obj = BrainObjective(cfg.objective(cfg.train_seeds, cfg.grids_ms[0], xi_beta_mv2=_xi_beta("pattern")))
    cem = psp.cem_config(cfg, cfg.grids_ms[0], cfg.n_pulses)
    patterns = np.zeros((sh.search_patterns, cem.n_slots), dtype=np.int8)
    for i, slots in enumerate(cem.injected[: sh.search_patterns]):
        patterns[i, list(slots)] = 1
    obj(patterns)
    return f"{sh.search_patterns} patterns x 4 brains x 4 windows (+ 1 warm-up window), B = 4"


def meter_threads() -> int | None:
    return None if os.environ.get("DBSOPE_THREADS") == "" else int(os.environ.get("DBSOPE_THREADS", "1"))


def torch_threads() -> int | None:
    import torch

    return torch.get_num_threads()


STAGES: dict[str, Callable[[Shortening, Path, Meter], str]] = {
    "training_pattern": lambda sh, tmp, m: stage_training("pattern", sh, tmp),
    "training_frequency": lambda sh, tmp, m: stage_training("frequency", sh, tmp),
    "behaviour_pattern": lambda sh, tmp, m: stage_behaviour("pattern", sh, tmp),
    "behaviour_frequency": lambda sh, tmp, m: stage_behaviour("frequency", sh, tmp),
    "gt_pattern": lambda sh, tmp, m: stage_ground_truth("pattern", sh, tmp),
    "gt_frequency": lambda sh, tmp, m: stage_ground_truth("frequency", sh, tmp),
    "alg1": stage_alg1,
    "calibration": lambda sh, tmp, m: stage_calibration(sh, tmp),
    "openloop_figs": lambda sh, tmp, m: stage_openloop(sh, tmp),
    "pattern_search": lambda sh, tmp, m: stage_pattern_search(sh, tmp),
}


def measure_stage(name: str, sh: Shortening, tmp: Path, profile: bool = False, pair_every: int = 0) -> dict[str, Any]:
    """Run one stage under the meters; its CPU split into ``CATEGORIES`` and its share of the kernel's speed
    (``pair_every`` > 0: also against the paired reference, ``_stage_meters.Meter.paired_reference``)."""
    meter = Meter(pair_every)
    _kernel_rates.cache_clear()  # the reference is measured right after each stage, under the same machine load
    prof = cProfile.Profile() if profile else None
    with instrumented(meter):
        t0, w0 = time.process_time(), time.perf_counter()
        if prof:
            prof.enable()
        what = STAGES[name](sh, tmp, meter)
        if prof:
            prof.disable()
        cpu, wall = time.process_time() - t0, time.perf_counter() - w0
    cpu, wall = cpu - meter.excluded["total"], wall - meter.excluded_wall

    def spent(category: str) -> float:
        return meter.cpu.get(category, 0.0) - meter.excluded.get(category, 0.0)

    kernel = sum(bs * kernel_cpu_per_brain_s(B) for B, bs in meter.brain_s.items())
    kernel_call = sum(bs * kernel_call_cpu_per_brain_s(B) for B, bs in meter.brain_s.items())
    sim = sum(meter.sim_cpu_by_b.values())
    offline = spent("offline_updates")
    learn = spent("agent_learn")
    in_stage_kernel = spent("kernel_call")
    split = {
        "kernel": kernel,
        "kernel_stimulus": in_stage_kernel - kernel_call,
        "sim_wrapper": (sim - in_stage_kernel) - (kernel - kernel_call),
        "env": spent("env") - sim if spent("env") else 0.0,
        "policy": spent("policy"),
        "agent_learn": learn - offline,
        "setup": spent("setup"),
        "other": 0.0,
    }
    split["other"] = cpu - offline - sum(v for k, v in split.items() if k != "other")
    stage_cpu = cpu - offline
    brain_s = float(sum(meter.brain_s.values()))
    out: dict[str, Any] = {
        "what": what,
        "brain_s": brain_s,
        "brain_s_by_batch": {str(b): v for b, v in sorted(meter.brain_s.items())},
        "cpu_s": stage_cpu,
        "wall_s": wall - offline,
        "kernel_cpu_s": kernel,
        "in_stage_kernel_cpu_s": in_stage_kernel,
        "share_of_in_stage_kernel": in_stage_kernel / stage_cpu,
        "throughput_brain_s_per_cpu_s": brain_s / stage_cpu,
        "kernel_throughput_brain_s_per_cpu_s": brain_s / kernel if kernel else None,
        "share_of_kernel": kernel / stage_cpu,
        "cpu_split_share": {k: split[k] / stage_cpu for k in CATEGORIES},
        "kernel_ref_cpu_per_brain_s_by_batch": {str(b): kernel_cpu_per_brain_s(b) for b in sorted(meter.brain_s)},
        "policy_calls": meter.calls["policy"],
        "policy_cpu_ms_per_call": 1e3 * spent("policy") / max(meter.calls["policy"], 1),
    }
    paired = meter.paired_cpu_per_brain_s()
    if paired and set(paired) == set(meter.brain_s):
        paired_kernel = sum(bs * paired[B] for B, bs in meter.brain_s.items())
        out["paired_kernel_cpu_per_brain_s_by_batch"] = {str(b): v for b, v in paired.items()}
        out["paired_kernel_cpu_s"] = paired_kernel
        out["share_of_kernel_paired"] = paired_kernel / stage_cpu
        out["paired_reference_cpu_s"] = meter.excluded["total"]
        out["paired_reference_brain_s"] = float(sum(meter.ref_brain_s_by_b.values()))
    if offline:
        out["offline_updates_cpu_s"] = offline
    if learn:
        out["agent_learn_calls"] = meter.calls["agent_learn"]
    if prof:
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(18)
        out["cprofile_top"] = buf.getvalue()
    return out


# ---------------------------------------------------------------------------------------------------- main
def warm_imports() -> None:
    """Import what every stage imports (a once-per-worker-process cost, reported apart as
    ``import_cpu_s_per_process``) and load the kernel library, so no stage is charged for them."""
    import scipy.stats  # noqa: F401
    import torch

    from dbsope.agents import training  # noqa: F401
    from dbsope.experiments import ope_benchmark, ope_rl, pattern_search_plan  # noqa: F401

    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # the first optimiser imports torch._dynamo (~1.4 CPU-s)
    _kernel_rates(1, n_windows=1, repeats=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated, from {list(STAGES)}")
    ap.add_argument("--quick", action="store_true", help="half the steps (noisier)")
    ap.add_argument(
        "--threads",
        choices=("one", "default"),
        default="one",
        help="one: kernel and torch 1 thread (--workers runs); default: in-process defaults",
    )
    ap.add_argument("--cprofile", default="", help="print this stage's top functions (cProfile, tottime)")
    ap.add_argument(
        "--pair-every",
        type=int,
        default=3,
        help="run the paired kernel reference after every N-th simulator call per batch size (0: off)",
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out", default="", help="also write the JSON here")
    args = ap.parse_args(argv)
    names = [s for s in args.stages.split(",") if s]
    bad = [s for s in names if s not in STAGES]
    if bad:
        ap.error(f"--stages: unknown {bad}; stages: {list(STAGES)}")
    if args.pair_every < 0:
        ap.error(f"--pair-every must be >= 0 (0: no paired reference), got {args.pair_every}")
    if args.cprofile and args.cprofile not in names:
        ap.error(f"--cprofile must name one of the stages run, got {args.cprofile!r}")
    import torch

    if args.threads == "one":
        os.environ["DBSOPE_THREADS"] = "1"
        torch.set_num_threads(1)
    else:
        os.environ.pop("DBSOPE_THREADS", None)
    os.environ.setdefault("DBSOPE_QUIET", "1")
    t_import = time.process_time()
    warm_imports()
    results_import = time.process_time() - t_import
    sh = Shortening()
    if args.quick:
        sh = Shortening(
            train_horizon=80, data_horizon=10, gt_episodes=10, alg1_horizon=80, openloop_windows=1, search_patterns=2
        )
    results: dict[str, Any] = {
        "threads": args.threads,
        "torch_threads": torch.get_num_threads(),
        "kernel_threads": os.environ.get("DBSOPE_THREADS", "default (all cores)"),
        "cpu_count": os.cpu_count(),
        "shortening": dataclasses.asdict(sh),
        "import_cpu_s_per_process": results_import,
        "stages": {},
    }
    with tempfile.TemporaryDirectory(prefix="stage_throughput_") as tmp:
        for name in names:
            results["stages"][name] = measure_stage(
                name, sh, Path(tmp), profile=name == args.cprofile, pair_every=args.pair_every
            )
            if not args.json:
                _print_row(name, results["stages"][name])
    results["kernel_cpu_per_brain_s_by_batch"] = median_reference(results["stages"].values())
    if args.pair_every:
        results["paired_kernel_cpu_per_brain_s_by_batch"] = median_reference(
            results["stages"].values(), "paired_kernel_cpu_per_brain_s_by_batch"
        )
    text = json.dumps(results, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    if args.json:
        print(text)
    else:
        print(
            "kernel CPU s per brain-s by batch size (same run):",
            {b: round(v, 4) for b, v in results["kernel_cpu_per_brain_s_by_batch"].items()},
        )
        if args.pair_every:
            print(
                "paired reference, CPU s per brain-s by batch size (median over stages):",
                {b: round(v, 4) for b, v in results["paired_kernel_cpu_per_brain_s_by_batch"].items()},
            )
        for r in results["stages"].values():
            if "cprofile_top" in r:
                print(r["cprofile_top"])
    return 0


def median_reference(stages: Any, field: str = "kernel_ref_cpu_per_brain_s_by_batch") -> dict[str, float]:
    """Per batch size, the median of the kernel references measured after each stage (or of ``field``)."""
    by_b: dict[str, list[float]] = defaultdict(list)
    for r in stages:
        for b, v in r.get(field, {}).items():
            by_b[b].append(v)
    return {b: float(np.median(v)) for b, v in sorted(by_b.items(), key=lambda kv: int(kv[0]))}


def _print_row(name: str, r: dict[str, Any]) -> None:
    split = " ".join(f"{k} {v:5.1%}" for k, v in r["cpu_split_share"].items())
    paired = f" (paired {r['share_of_kernel_paired']:6.1%})" if "share_of_kernel_paired" in r else ""
    print(
        f"{name:20s} {r['brain_s']:7.0f} brain-s {r['cpu_s']:7.1f} CPU-s  share of kernel {r['share_of_kernel']:6.1%}"
        f"{paired}  | {split} | {r['what']}",
        flush=True,
    )


if __name__ == "__main__":
    sys.exit(main())
