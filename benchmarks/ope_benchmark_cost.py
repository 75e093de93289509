"""Cost of each stage of Experiment 5.1 (``dbsope.experiments.ope_benchmark``), measured on the real BGM at a
micro size and extrapolated to the paper profile (mdp.md §8).

Runs the whole pipeline in a temporary data directory for each problem with: training 4 configs × 2 episodes ×
3 steps, behaviours = the 1-episode checkpoints, 1 repetition × 4 behaviours × 2 episodes × 5 steps, ground truth
2 episodes per policy truncated at ``--gt-steps``-ish (tolerance 0.05 → 6 steps), estimators with the paper's
batch sizes, 50 model rollouts of 15 steps, and a few gradient steps. Prints, per stage, simulated brain-seconds,
producer wall time and seconds per brain-second (the simulation stages), or seconds per gradient step (the learned
estimators), then the paper-profile extrapolation: brain-seconds × measured s/brain-s, and gradient steps ×
measured s/step (minibatch cost does not grow with the data set; the per-iteration passes over all the data of FQE
and the final DEIS/IS passes do, so those are lower bounds), and the artifact bytes per stage.

    python benchmarks/ope_benchmark_cost.py [--problem pattern] [--steps 200]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch

from dbsope import cache
from dbsope.experiments import ope_benchmark as ob
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg
from dbsope.problems import PROBLEM_NAMES


def micro_config(problem: str, steps: int) -> ob.OPEBenchmarkConfig:
    return ob.benchmark_config(
        problem,
        "smoke",
        training={"n_episodes": 2, "horizon": 3, "simulator": "bgm"},
        behaviour_episode=1,
        n_repetitions=1,
        n_behaviour_episodes=2,
        behaviour_horizon=5,
        data_sizes=(2,),
        n_gt_episodes=2,
        gt_tolerance=0.05,
        n_bootstrap=20,
        estimators={
            "dlmdp_steps": steps,
            "dlmdp_batch_size": 256,
            "dlmdp_eval_every": steps,
            "model_rollouts": 50,
            "deis_steps": max(1, steps // 4),
            "deis_batch_size": 256,
            "fqe_iterations": 2,
            "fqe_steps_per_iteration": max(1, steps // 8),
            "fqe_batch_size": 256,
            "fqe_action_samples": 8,
        },
    )


def kind_bytes(data: Path, kind: str) -> tuple[int, int]:
    """(artifacts, bytes) of one artifact kind in ``data``."""
    d = data / kind
    if not d.is_dir():
        return 0, 0
    files = [f for f in d.rglob("*") if f.is_file()]
    return len(list(d.iterdir())), sum(f.stat().st_size for f in files)


def paper_brain_seconds(problem: str) -> dict[str, float]:
    cfg = ob.benchmark_config(problem, "paper")
    targets, behaviours = ob.policy_specs(cfg)
    env = ob.behaviour_env(cfg, None)
    train = 4 * tg.brain_seconds(env, cfg.training.n_episodes, cfg.training.horizon)
    data = sum(t.brain_seconds for t in ob.behaviour_data_tasks(cfg, behaviours, None))
    gt = sum(t.brain_seconds for t in ob.ground_truth_tasks(cfg, [*targets, *behaviours], None))
    return {"training": train, "behaviour_data": data, "ground_truth": gt}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", choices=[*PROBLEM_NAMES, "both"], default="both")
    ap.add_argument("--steps", type=int, default=200, help="DL-MDP gradient steps timed (DEIS: /4, FQE: /8 per it.)")
    args = ap.parse_args()
    os.environ.setdefault("DBSOPE_QUIET", "1")
    torch.set_num_threads(1)
    problems = PROBLEM_NAMES if args.problem == "both" else (args.problem,)
    for problem in problems:
        with tempfile.TemporaryDirectory() as tmp:
            data = Path(tmp)
            cfg = micro_config(problem, args.steps)
            t0, c0 = time.perf_counter(), time.process_time()
            res = ob.run_benchmark(cfg, data_dir=data)
            total, cpu = time.perf_counter() - t0, time.process_time() - c0
            c = res.costs
            load = cpu / total
            print(
                f"\n== {problem}: micro run on the BGM, {total:.1f} s wall, {cpu:.1f} s CPU in all: the core share "
                f"this process got ({load:.2f}) converts the wall times below to CPU time (cpu-h column)"
            )
            print(f"{'stage':16s} {'brain-s':>9s} {'wall s':>8s} {'s/brain-s':>10s}")
            rates = {}
            for stage in ("training", "behaviour_data", "ground_truth"):
                bs, wall = c[stage]["brain_seconds"], c[stage]["wall_s"]
                rates[stage] = wall / bs if wall else float("nan")
                print(f"{stage:16s} {bs:9.0f} {wall or float('nan'):8.2f} {rates[stage]:10.4f}")
            store = cache.Cache(data)
            fam_rate: dict[str, float] = {}
            per_task_fixed: dict[str, float] = {}
            for key in res.keys["estimates"]:
                art = store.load_key(est.ESTIMATES_KIND, key)
                doc = art.json(est.ESTIMATES_FILE)
                fam, wall = doc["family"], float(art.meta["stats"]["wall_s"])
                p = cfg.estimators
                if fam in ("dlmdp", "feedforward"):
                    d = doc["diagnostics"]
                    fam_rate[fam] = d["fit_s"] / p.dlmdp_steps
                    per_task_fixed[fam] = wall - d["fit_s"]
                elif fam == "deis":
                    fam_rate[fam] = wall / (20 * p.deis_steps)
                elif fam == "fqe":
                    fam_rate[fam] = wall / (20 * p.fqe_iterations * p.fqe_steps_per_iteration)
                else:
                    fam_rate[fam] = wall / res.n_tuples[0]
                print(f"estimates {fam:12s} wall {wall:7.2f} s")
            paper = ob.benchmark_config(problem, "paper")
            pe, n_tasks = paper.estimators, paper.n_repetitions * len(paper.data_sizes)
            print(f"-- extrapolated to the paper profile ({problem}; one core per task):")
            pbs = paper_brain_seconds(problem)
            for stage, bs in pbs.items():
                print(
                    f"{stage:16s} {bs:9.0f} brain-s  ~{bs * rates[stage] / 3600:6.2f} h wall here, "
                    f"~{bs * rates[stage] * load / 3600:6.2f} cpu-h"
                )
            ext = {
                "dlmdp": n_tasks * (pe.dlmdp_steps * fam_rate["dlmdp"] + per_task_fixed["dlmdp"]),
                "feedforward": n_tasks * (pe.dlmdp_steps * fam_rate["feedforward"] + per_task_fixed["feedforward"]),
                "deis": n_tasks * 20 * pe.deis_steps * fam_rate["deis"],
                "fqe": n_tasks * 20 * pe.fqe_iterations * pe.fqe_steps_per_iteration * fam_rate["fqe"],
                "is": sum(fam_rate["is"] * 4 * k * paper.behaviour_horizon for k in paper.data_sizes)
                * paper.n_repetitions,
            }
            for fam, s in ext.items():
                print(
                    f"estimates {fam:12s} ~{s / 3600:6.2f} h wall here, ~{s * load / 3600:6.2f} cpu-h ({n_tasks} tasks)"
                )
            print("-- artifact bytes at this micro size (kind: artifacts, bytes):")
            for kind in (tg.BEHAVIOUR_DATA_KIND, tg.GROUND_TRUTH_KIND, est.ESTIMATES_KIND, ob.METRICS_KIND):
                n, b = kind_bytes(data, kind)
                print(f"  {kind:20s} {n:4d} {b:10d}")
            n, b = kind_bytes(data, tg.BEHAVIOUR_DATA_KIND)
            tuples = cfg.n_repetitions * 4 * cfg.n_behaviour_episodes * cfg.behaviour_horizon
            paper_tuples = paper.n_repetitions * 4 * paper.n_behaviour_episodes * paper.behaviour_horizon
            print(
                f"  behaviour data ~{b / tuples:.0f} B/tuple -> paper {b / tuples * paper_tuples / 1e6:.1f} MB "
                f"({paper_tuples} tuples)"
            )


if __name__ == "__main__":
    main()
