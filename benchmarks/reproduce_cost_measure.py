"""The cost model's measured rates and its validation on real stages (``benchmarks/reproduce_cost.py``, issue 21,
item 4): the kernel's CPU per brain-s at each batch size and precision, each stage's overhead from a
``stage_throughput`` JSON, agent updates and Alg. 1 DL-MDP steps measured now, estimator fits from
``reproduce_cost_fits``; ``validate`` runs real paper-size stage tasks and compares their CPU with the prediction."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import reproduce_cost_fits as fits
from reproduce_cost import Rates
from reproduce_cost_plan import benchmark_tasks, calibration_task, notebook_tasks


def measured_rates(
    throughput: Mapping[str, Any] | None, quick: bool = True, precision: str = "float64", fit_cpu: str = "stored"
) -> Rates:
    """Kernel and overhead rates from a ``stage_throughput`` JSON (or measured now), updates and DL-MDP steps
    measured now, estimator fits from ``fit_cpu`` (``reproduce_cost_fits.load_fit_cpu``). At float32 the kernel's
    rates are measured now on the float32 kernel; each stage's overhead beyond the kernel (CPU s per brain-s,
    measured on float64 stages) is kept: it is Python, policies and I/O, which the kernel's precision does not
    change (``--validate --precision float32`` checks it on real stages)."""
    import stage_throughput as st

    if throughput is None:
        throughput = _run_throughput(quick)
    kernel = {int(b): float(v) for b, v in throughput["kernel_cpu_per_brain_s_by_batch"].items()}
    if precision == "float32":
        kernel = {b: kernel_cpu_per_brain_s(b, "float32") for b in sorted({*kernel, *KERNEL_BATCHES})}
    for b in KERNEL_BATCHES:
        kernel.setdefault(b, st.kernel_cpu_per_brain_s(b))
    s = throughput["stages"]

    def over(*names: str) -> float:
        rows = [s[n] for n in names if n in s]
        if not rows:
            return 0.0
        cpu = sum(r["cpu_s"] * (1 - r["cpu_split_share"]["agent_learn"] - r["cpu_split_share"]["setup"]) for r in rows)
        return max(0.0, (cpu - sum(r["kernel_cpu_s"] for r in rows)) / sum(r["brain_s"] for r in rows))

    def setup(*names: str) -> float:
        rows = [s[n] for n in names if n in s]
        return max((r["cpu_s"] * r["cpu_split_share"]["setup"] for r in rows), default=0.0)

    overhead = {
        "training": over("training_pattern", "training_frequency"),
        "behaviour": over("behaviour_pattern", "behaviour_frequency"),
        "gt": over("gt_pattern", "gt_frequency"),
        "evaluation": over("gt_pattern", "gt_frequency"),
        "alg1_visit": over("alg1"),
        "alg1_truth": over("alg1"),
        "calibration": over("calibration"),
        "openloop": over("openloop_figs"),
        "pattern_search": over("pattern_search"),
    }
    setups = {"behaviour": setup("behaviour_pattern", "behaviour_frequency"), "gt": setup("gt_pattern", "gt_frequency")}
    return Rates(kernel, overhead, setups, measure_update_cpu(), measure_dlmdp_step_cpu(), fits.load_fit_cpu(fit_cpu))


KERNEL_BATCHES = (1, 2, 3, 4, 7, 8, 10)
"""The batch sizes the paper plan simulates at."""


def kernel_cpu_per_brain_s(n_brains: int, precision: str, n_windows: int = 2, repeats: int = 2) -> float:
    """CPU s per simulated brain-s of ``BrainBatch.run`` at ``precision`` (1 thread), best of ``repeats`` runs of
    ``n_windows`` 2-s windows after a warm-up window (PD, 130-Hz DBS): ``stage_throughput``'s reference."""
    import time

    from dbsope.bgm import BrainBatch

    sim = BrainBatch("pd", list(range(1000, 1000 + n_brains)), impl="kernel", n_threads=1, precision=precision)
    sim.run(2000.0, dbs_hz=130.0)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(n_windows):
            sim.run(2000.0, dbs_hz=130.0)
        best = min(best, time.process_time() - t0)
    return best / (n_brains * n_windows * 2.0)


def _run_throughput(quick: bool) -> dict[str, Any]:
    import os
    import tempfile

    import stage_throughput as st
    import torch

    os.environ["DBSOPE_THREADS"] = "1"
    torch.set_num_threads(1)
    st.warm_imports()
    sh = (
        st.Shortening(
            train_horizon=80, data_horizon=10, gt_episodes=10, alg1_horizon=80, openloop_windows=1, search_patterns=2
        )
        if quick
        else st.Shortening()
    )
    with tempfile.TemporaryDirectory(prefix="reproduce_cost_") as tmp:
        stages = {n: st.measure_stage(n, sh, Path(tmp)) for n in st.STAGES}
    kern = st.median_reference(stages.values())
    return {"stages": stages, "kernel_cpu_per_brain_s_by_batch": kern}


def measure_update_cpu(n: int = 30) -> dict[str, float]:
    """CPU s of one gradient update of each agent type at its paper config (buffer filled past learning_starts)."""
    import time

    import numpy as np

    from dbsope.agents import training as tr

    out = {}
    for problem, agent in (("pattern", "actor_critic"), ("frequency", "dqn")):
        name = tr.config_names(problem)[0]
        env = tr.env_config(problem, tr.training_config("paper"))
        ag = tr.new_agent(problem, name, 0, (1.0, 10.0), env_gamma=env.gamma)
        rng = np.random.default_rng(0)
        shape = env.state_shape
        for _ in range(ag.cfg.learning_starts + 1):
            s = rng.random((1, *shape)).astype(np.float32)
            a, _ = ag.act(s, rng)
            ag.observe(s, a, np.zeros(1), s)
        ag.update()
        t0 = time.process_time()
        for _ in range(n):
            ag.update()
        out[agent] = (time.process_time() - t0) / n
    return out


def measure_dlmdp_step_cpu(n_steps: int = 100) -> float:
    """CPU s per step of an Alg. 1 DL-MDP refit (paper sizes: batch 256, latent 16) on 1 000 synthetic tuples."""
    import time

    import numpy as np

    from dbsope.data import Trajectories
    from dbsope.experiments import ope_rl
    from dbsope.ope import dlmdp

    cfg = ope_rl.experiment_config("paper")
    rng = np.random.default_rng(0)
    n, T = 50, cfg.dlmdp_chunk_steps
    s = rng.random((n, T + 1, 2, 20)).astype(np.float32)
    traj = Trajectories(
        states=s[:, :-1],
        actions=rng.integers(0, 13, (n, T)),
        rewards=rng.random((n, T)),
        next_states=s[:, 1:],
        behavior_logp=np.zeros((n, T)),
        policy_ids=np.zeros(n, dtype=np.int64),
        seeds=np.arange(n),
        gamma=0.5,
        kind="discrete",
    )
    dcfg = dlmdp.DLMDPConfig(
        action=dlmdp.ActionEncoding.one_hot(13),
        latent_dim=cfg.dlmdp_latent_dim,
        n_steps=n_steps,
        batch_size=cfg.dlmdp_batch_size,
        eval_every=n_steps,
        seed=0,
    )
    dlmdp.fit_dlmdp(traj, dataclasses.replace(dcfg, n_steps=5, eval_every=5), progress=False)
    t0 = time.process_time()
    dlmdp.fit_dlmdp(traj, dcfg, progress=False)
    return (time.process_time() - t0) / n_steps


# ---------------------------------------------------------------------------------------------------- validation
def validate(rates: Rates, precision: str = "float64", scratch: str | None = None) -> list[dict[str, Any]]:
    """Real paper-profile stages end to end (1 thread), predicted vs measured CPU s. float64: into a temporary data
    directory, the controllers read from the shipped data: the ξ_β calibration, Figs. 5-6's open-loop runs, the
    first pattern behaviour-data task and a frequency ground-truth task (a synthetic target). float32: the tasks of
    ``float32_stages.py`` (computed once into ``scratch``, their producer CPU in the artifacts), each also checked
    against the stored float64 artifact's statistics."""
    if precision == "float32":
        return _validate_float32(rates, scratch)
    import functools
    import os
    import tempfile
    import time

    from dbsope import paths
    from dbsope.envs import calibration as cal
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_targets as tg
    from dbsope.experiments import open_loop_runs as ol

    os.environ["DBSOPE_THREADS"] = "1"
    stored = str(paths.data_dir(None))

    def one_task(problem: str, kind: str, index: int) -> None:
        cfg = ob.benchmark_config(problem, "paper")
        targets, behaviours = ob.policy_specs(cfg, stored)
        if kind == "data":
            task, produce = ob.behaviour_data_tasks(cfg, behaviours, stored)[index], tg.produce_behaviour_data
        else:
            task, produce = ob.ground_truth_tasks(cfg, [*targets, *behaviours], stored)[index], tg.produce_ground_truth
        out = Path(tmp) / f"{kind}_{problem}_{index}"
        out.mkdir()
        functools.partial(produce, data_dir=stored, batch_size=8)(task, out)

    pattern, frequency = benchmark_tasks("pattern", "paper"), benchmark_tasks("frequency", "paper")
    runs = [
        ("calibration", calibration_task(), lambda: cal.load_or_calibrate(cal.CalibrationConfig(), tmp)),
        (
            "open_loop_figs_5_6",
            notebook_tasks("paper")[0],
            lambda: ol.open_loop_figure_runs(ol.OpenLoopFigConfig(**ol.FIG_PROFILES["paper"]), tmp),
        ),
        (
            "ground_truth_frequency_4",
            next(t for t in frequency if t.name.endswith("/gt_4")),
            lambda: one_task("frequency", "gt", 4),
        ),
        ("behaviour_data_pattern_r0_b0", pattern[0], lambda: one_task("pattern", "data", 0)),
    ]
    rows = []
    with tempfile.TemporaryDirectory(prefix="reproduce_cost_validate_") as tmp:
        for name, task, fn in runs:
            c0, w0 = time.process_time(), time.perf_counter()
            fn()
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            rows.append(
                {
                    "stage": name,
                    "brain_s": task.brain_s,
                    "predicted_cpu_s": sum(rates.task_cpu(task).values()),
                    "measured_cpu_s": cpu,
                    "measured_wall_s": wall,
                }
            )
            print(f"validation {name}: {rows[-1]}", file=sys.stderr, flush=True)
    return rows


def _validate_float32(rates: Rates, scratch: str | None) -> list[dict[str, Any]]:
    import float32_stages as f32

    rows = []
    for r in f32.run_stages(list(f32.STAGES), scratch or f32.DEFAULT_SCRATCH):
        task = f32.STAGES[r["stage"]].task()
        p = r["float32_producer"]
        rows.append(
            {
                "stage": f"{r['stage']} (float32)",
                "brain_s": task.brain_s,
                "predicted_cpu_s": sum(rates.task_cpu(task).values()),
                "measured_cpu_s": p["cpu_s"],
                "measured_wall_s": p["wall_s"],
                "statistics_within_tolerance": r["all_pass"],
            }
        )
    return rows
