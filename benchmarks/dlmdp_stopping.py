"""The DL-MDP / feed-forward stopping rule, measured on stored paper-profile Experiment 5.1 cells (issue 21 item 3;
docs/performance.md §6).

Each fit (family, problem, repetition, data size, training-seed offset) runs ONCE with a held-out evaluation every
100 steps and a patience of 100 such evaluations (10 000 steps past the best on the 100-step grid). That covers any
candidate rule (eval every 100 or 500; patience 1–20) and the stored rule (eval every 500, patience 20) up to its
last interval of 500 steps when its best on the 500-step grid comes later (flagged ``truncated``; its steps run are
then under-counted by at most 500, which only lowers the speed-ups): held-out evaluations
use fixed noise and no training RNG, so the training trajectory does not depend on the evaluation grid, and every
candidate rule's run is a prefix of this one. From the recorded held-out objective (eq. 21) the benchmark derives,
per candidate rule, the selected step, its held-out objective and the steps run; the model at every evaluation is
kept in memory, and the 20 targets' estimates are rolled out (50 episodes, the cell's rollout seed) at each distinct
selected step. The seed offset is added to the training seed only (split, init, minibatches); the rollout seed stays
the cell's, so the seed-to-seed spread is the optimisation noise. Costs: the CPU seconds of one training step and of
one held-out pass are measured per fit. Nothing here reads ground truth.

The criterion (behaviour data only, fixed before any estimate was looked at): σ̂ of a family × problem is the seed
noise of the held-out objective the current rule selects (mean over the measured cells of |seed 0 − seed 1|, × √π/2,
the standard deviation of one fit for two Gaussian draws). A rule is acceptable if in every measured fit its selected
held-out objective is at most σ̂ below the current rule's. Among the acceptable rules with ≥ 3× fewer CPU seconds
than the current rule over all measured fits, one on the current grid (eval every 500: a cell whose best comes early
keeps its stored model bit for bit) is preferred, then the largest speed-up; one rule for both families (they share
``EstimatorSettings``). Only then are the estimates compared (new rule against current, against the seed spread).

One JSON per fit in ``--out`` (skipped when present: resumable). ``--analyse`` prints the summary of what is there.
Usage: ``python benchmarks/dlmdp_stopping.py --fits dlmdp:pattern:0:3:0 ... [--out DIR]`` then ``--analyse``.
``--side-by-side dlmdp:frequency:0:12 ...``: the old rule and the current defaults on the same cells in one process
(CPU seconds of the whole estimate, estimate change). ``--recompute dlmdp feedforward``: the paper-profile estimate
artifacts of those families with the current defaults (resumable). ``--against REV``: those artifacts against the
old rule's as committed at git revision REV.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

RECORD_EVERY = 100
RECORD_PATIENCE = 100
EVAL_GRID = (100, 500)
"""Candidate evaluation intervals: multiples of ``RECORD_EVERY``, so every candidate is read off the one curve."""
PATIENCES = tuple(range(1, 21))
CURRENT = (500, 20)


def select(steps: np.ndarray, objective: np.ndarray, eval_every: int, patience: int) -> dict[str, Any]:
    """The selected step, its held-out objective and the steps run of the rule (``eval_every``, ``patience``) on a
    curve recorded every ``RECORD_EVERY`` steps (``dbsope.ope.learned_model.training.train_model``'s loop)."""
    by_step = dict(zip(steps.tolist(), objective.tolist(), strict=True))
    best_step, best = 0, by_step[0]
    step = eval_every
    while step in by_step:
        if by_step[step] > best:
            best_step, best = step, by_step[step]
        if step - best_step >= patience * eval_every:
            return {"best_step": best_step, "objective": best, "steps_run": step, "truncated": False}
        step += eval_every
    return {"best_step": best_step, "objective": best, "steps_run": step - eval_every, "truncated": True}


def run_fit(spec: str, out_dir: Path) -> None:
    from dbsope import paths
    from dbsope.experiments import ope_diagnosis as od
    from dbsope.experiments import ope_estimates as est
    from dbsope.experiments.ope_targets import build_policy
    from dbsope.ope import learned_model as lm
    from dbsope.ope.dlmdp import DLMDP, DLMDPConfig
    from dbsope.ope.feedforward import FeedForwardConfig, FeedForwardMDP

    path = out_dir / f"{spec.replace(':', '_')}.json"
    if path.exists():
        return
    family, problem, rep, eps, offset = spec.split(":")
    data = str(paths.repo_root() / "data")
    task = od.estimate_task(problem, int(rep), int(eps), family, data)
    traj = est.task_data(task, data)
    targets = [build_policy(s, data) for s in task.targets]
    p = task.params
    seed = task.seed + int(offset)
    cls, cfg_cls = (DLMDP, DLMDPConfig) if family == "dlmdp" else (FeedForwardMDP, FeedForwardConfig)
    cfg = cfg_cls(
        action=est.action_encoding(task.env),
        n_steps=p["dlmdp_steps"],
        batch_size=p["dlmdp_batch_size"],
        eval_every=RECORD_EVERY,
        seed=seed,
        patience=RECORD_PATIENCE,
    )
    streams = lm.seeded_streams(seed, 4)
    model = cls(cfg, traj.state_shape, lm.torch_generator(streams[1]))
    states: dict[int, dict[str, torch.Tensor]] = {}

    def on_eval(step: int, m: lm.LearnedMDP) -> None:
        states[step] = copy.deepcopy(m.state_dict())

    c0 = time.process_time()
    fit = lm.train_model(model, traj, streams, progress=False, on_eval=on_eval)
    fit_cpu = time.process_time() - c0
    steps, objective = fit.history.step, fit.history.heldout_objective
    n_run = int(steps[-1])

    _, held = lm.split_episodes(traj.n_episodes, cfg.heldout_fraction, streams[0])
    s, u, y = lm.transitions(traj.select(held), cfg.action)
    with torch.no_grad():
        S, U, Y = (
            model.state_norm(torch.as_tensor(s)),
            model.action_norm(torch.as_tensor(u)),
            model.target_norm(torch.as_tensor(y)),
        )
        noise = torch.zeros(len(S), model.noise_dim)
        c0 = time.process_time()
        for _ in range(10):
            model.loss_terms(S, U, Y, noise)
        eval_cpu = (time.process_time() - c0) / 10
    c0 = time.process_time()
    for _ in range(10):
        copy.deepcopy(model.state_dict())
    copy_cpu = (time.process_time() - c0) / 10
    n_evals = len(steps) - 1
    step_cpu = (fit_cpu - n_evals * (eval_cpu + copy_cpu)) / n_run

    rules = {f"{e}:{k}": select(steps, objective, e, k) for e in EVAL_GRID for k in PATIENCES}
    rollout = lm.RolloutConfig(n_episodes=p["model_rollouts"], horizon=task.horizon, seed=task.seed)
    estimates: dict[str, list[float]] = {}
    for b in sorted({r["best_step"] for r in rules.values()}):
        if b == 0:
            fresh = cls(cfg, traj.state_shape, lm.torch_generator(lm.seeded_streams(seed, 4)[1]))
            buffers = dict(model.named_buffers())
            fresh.load_state_dict({**fresh.state_dict(), **buffers})
            m = fresh
        else:
            model.load_state_dict(states[b])
            m = model
        m.eval()
        estimates[str(b)] = [e.value for e in lm.evaluate_policies(m, targets, traj, rollout)]
    doc = {
        "spec": spec,
        "seed": seed,
        "n_tuples": int(traj.n_transitions),
        "n_heldout": len(S),
        "steps": steps.tolist(),
        "heldout_objective": objective.tolist(),
        "fit_cpu_s": fit_cpu,
        "step_cpu_s": step_cpu,
        "eval_cpu_s": eval_cpu,
        "copy_cpu_s": copy_cpu,
        "rules": rules,
        "estimates": estimates,
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc))
    os.replace(tmp, path)
    print(f"{spec}: {n_run} steps, fit {fit_cpu:.0f} CPU-s, best(500,20) {rules['500:20']['best_step']}", flush=True)


def rule_cpu(doc: dict[str, Any], rule: str) -> float:
    """CPU seconds of a fit under ``rule`` (training steps + held-out passes + copies of the best model)."""
    r, e = doc["rules"][rule], int(rule.split(":")[0])
    return r["steps_run"] * doc["step_cpu_s"] + (r["steps_run"] // e) * (doc["eval_cpu_s"] + doc["copy_cpu_s"])


def analyse(out_dir: Path) -> None:
    docs = {d["spec"]: d for d in (json.loads(p.read_text()) for p in sorted(out_dir.glob("*.json")))}
    for d in docs.values():
        steps, objective = np.asarray(d["steps"]), np.asarray(d["heldout_objective"])
        d["rules"] = {f"{e}:{k}": select(steps, objective, e, k) for e in EVAL_GRID for k in PATIENCES}
    cells = sorted({s.rsplit(":", 1)[0] for s in docs})
    cur = f"{CURRENT[0]}:{CURRENT[1]}"
    print("per fit: current rule (500, 20) — steps run, best step, held-out objective; ms per step, per held-out pass")
    for s, d in docs.items():
        r = d["rules"][cur]
        print(
            f"  {s:<26} run {r['steps_run']:>6} best {r['best_step']:>6} obj {r['objective']:+.4f}  "
            f"step {1e3 * d['step_cpu_s']:.2f} ms  eval {1e3 * d['eval_cpu_s']:.2f} ms  ({d['n_heldout']} held-out)"
        )
    noise: dict[str, float] = {}
    for group in sorted({c.rsplit(":", 2)[0] for c in cells}):
        diffs = [
            abs(docs[f"{c}:0"]["rules"][cur]["objective"] - docs[f"{c}:1"]["rules"][cur]["objective"])
            for c in cells
            if c.startswith(group + ":") and f"{c}:0" in docs and f"{c}:1" in docs
        ]
        if diffs:
            noise[group] = float(np.mean(diffs) * np.sqrt(np.pi) / 2)
            print(f"held-out objective seed noise σ̂ {group}: {noise[group]:.4f} (from {len(diffs)} cells)")
    print("\nrules: worst (current − rule) held-out objective / σ̂, CPU of all fits vs current, acceptable")
    table = []
    for rule in (f"{e}:{k}" for e in EVAL_GRID for k in PATIENCES):
        worst, cpu, cpu_cur, trunc = -np.inf, 0.0, 0.0, False
        for s, d in docs.items():
            group = s.rsplit(":", 3)[0]
            if group not in noise:
                continue
            gap = (d["rules"][cur]["objective"] - d["rules"][rule]["objective"]) / noise[group]
            worst = max(worst, gap)
            cpu += rule_cpu(d, rule)
            cpu_cur += rule_cpu(d, cur)
            trunc |= d["rules"][rule]["truncated"]
        table.append((rule, worst, cpu_cur / cpu, worst <= 1.0 and not trunc))
        print(f"  {rule:>7} worst gap {worst:6.2f} σ̂  speed-up {cpu_cur / cpu:5.2f}×  {'ok' if worst <= 1 else ''}")
    ok = [t for t in table if t[3]]
    fast = [t for t in ok if t[2] >= 3.0]
    on_grid = [t for t in fast if t[0].startswith(f"{CURRENT[0]}:")]
    if ok:
        best = max(on_grid or fast or ok, key=lambda t: t[2])
        print(f"\nchosen rule (criterion in the module docstring): {best[0]} ({best[2]:.2f}× fewer CPU-s than {cur})")
        estimate_changes(docs, cells, best[0])


def estimate_changes(docs: dict[str, Any], cells: list[str], rule: str) -> None:
    cur = f"{CURRENT[0]}:{CURRENT[1]}"
    print(f"\nestimates (20 targets): rule {rule} vs current; seed spread = current rule seed 0 vs seed 1")
    for c in cells:
        line = f"  {c:<24}"
        for off in ("0", "1"):
            d = docs.get(f"{c}:{off}")
            if d is None:
                continue
            old = np.asarray(d["estimates"][str(d["rules"][cur]["best_step"])])
            new = np.asarray(d["estimates"][str(d["rules"][rule]["best_step"])])
            line += f" seed+{off}: best {d['rules'][cur]['best_step']:>5}→{d['rules'][rule]['best_step']:>5}"
            line += f" mean|Δ| {np.abs(new - old).mean():.4f} max {np.abs(new - old).max():.4f};"
        if f"{c}:0" in docs and f"{c}:1" in docs:
            a, b = (docs[f"{c}:{o}"] for o in "01")
            va = np.asarray(a["estimates"][str(a["rules"][cur]["best_step"])])
            vb = np.asarray(b["estimates"][str(b["rules"][cur]["best_step"])])
            line += f" seed spread mean {np.abs(va - vb).mean():.4f} max {np.abs(va - vb).max():.4f}"
        print(line)


def paper_tasks(problem: str, families: tuple[str, ...], settings: Any = None) -> list[Any]:
    """The paper-profile Experiment 5.1 estimate tasks of ``families`` for ``problem`` (``settings``: an
    ``EstimatorSettings`` instead of the profile's)."""
    import dataclasses

    from dbsope import cache, paths
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_targets as tg

    root = str(paths.repo_root() / "data")
    store = cache.Cache(root)
    cfg = ob.benchmark_config(problem, "paper")
    if settings is not None:
        cfg = dataclasses.replace(cfg, estimators=settings)
    targets, behaviours = ob.policy_specs(cfg, root)
    data_tasks = ob.behaviour_data_tasks(cfg, behaviours, root)
    keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, tg.simulation_code_version(t.env)) for t in data_tasks]
    n_b = len(behaviours)
    tasks = ob.estimate_tasks(cfg, targets, [keys[r * n_b : (r + 1) * n_b] for r in range(cfg.n_repetitions)], root)
    return [t for t in tasks if t.family in families]


def recompute(families: tuple[str, ...]) -> None:
    """Every paper-profile estimate artifact of ``families`` (both problems) with the current defaults, in this
    process on one thread; stored ones are loaded, so an interrupted run resumes."""
    import functools

    from dbsope import parallel, paths
    from dbsope.experiments import ope_estimates as est

    root = str(paths.repo_root() / "data")
    ex = parallel.make_executor("inprocess", n_threads=1)
    try:
        for family in families:
            for problem in ("frequency", "pattern"):
                tasks = paper_tasks(problem, (family,))
                parallel.map_cached(
                    ex,
                    est.ESTIMATES_KIND,
                    functools.partial(est.produce_estimates, data_dir=root),
                    tasks,
                    data_dir=root,
                    code_version=est.estimator_code_version(family),
                    desc=f"{problem} {family}",
                )
                print(f"{problem} {family}: {len(tasks)} artifacts", flush=True)
    finally:
        ex.close()


def side_by_side(cells: list[str]) -> None:
    """Old rule (eval every 500, patience 20) against the current defaults on the same cells, alternating, in this
    process: CPU seconds of the whole estimate (``produce_estimates``) and the estimates' change."""
    import dataclasses
    import tempfile

    from dbsope import paths
    from dbsope.experiments import ope_estimates as est

    root = str(paths.repo_root() / "data")
    new = est.EstimatorSettings()
    old = dataclasses.replace(new, dlmdp_eval_every=CURRENT[0], dlmdp_patience=CURRENT[1])
    print(f"old rule {CURRENT}, new rule ({new.dlmdp_eval_every}, {new.dlmdp_patience}); CPU s of produce_estimates")
    for cell in cells:
        family, problem, rep, eps = cell.split(":")
        out = {}
        for name, settings in (("old", old), ("new", new)):
            task = next(
                t
                for t in paper_tasks(problem, (family,), settings)
                if t.repetition == int(rep) and t.episodes_per_behaviour == int(eps)
            )
            with tempfile.TemporaryDirectory() as tmp:
                c0 = time.process_time()
                est.produce_estimates(task, Path(tmp), data_dir=root)
                cpu = time.process_time() - c0
                doc = json.loads((Path(tmp) / est.ESTIMATES_FILE).read_text())
            out[name] = (cpu, doc)
        (c_old, d_old), (c_new, d_new) = out["old"], out["new"]
        diff = np.abs(np.asarray(d_new["values"][family]) - np.asarray(d_old["values"][family]))
        print(
            f"  {cell:<24} steps {d_old['diagnostics']['steps_run']:>6} → {d_new['diagnostics']['steps_run']:>5}  "
            f"best {d_old['diagnostics']['best_step']:>5} → {d_new['diagnostics']['best_step']:>5}  CPU {c_old:6.1f} → "
            f"{c_new:5.1f} s ({c_old / c_new:.2f}×)  |Δ estimate| mean {diff.mean():.4f} max {diff.max():.4f}",
            flush=True,
        )


def against(rev: str) -> None:
    """The stored paper-profile artifacts of the current defaults against those of the old rule as committed at git
    revision ``rev`` (before the orphans were deleted): steps, fit seconds, estimate changes, per family × problem."""
    import dataclasses
    import subprocess

    from dbsope import cache, paths
    from dbsope.experiments import ope_estimates as est

    root = paths.repo_root()
    store = cache.Cache(root / "data")
    new_settings = est.EstimatorSettings()
    old_settings = dataclasses.replace(new_settings, dlmdp_eval_every=CURRENT[0], dlmdp_patience=CURRENT[1])
    print(f"{'':<22} {'steps old':>9} {'new':>7} {'fit s old':>9} {'new':>6} {'ratio':>6}  same best  |Δ| mean  max")
    for family in ("dlmdp", "feedforward"):
        version = est.estimator_code_version(family)
        for problem in ("frequency", "pattern"):
            olds = paper_tasks(problem, (family,), old_settings)
            news = paper_tasks(problem, (family,), new_settings)
            steps, fit_s, diffs, same = np.zeros(2), np.zeros(2), [], 0
            for o, n in zip(olds, news, strict=True):
                key = store.key(est.ESTIMATES_KIND, o, version)
                show = ["git", "show", f"{rev}:data/{est.ESTIMATES_KIND}/{key}/{est.ESTIMATES_FILE}"]
                d_old = json.loads(subprocess.run(show, cwd=root, capture_output=True, check=True, text=True).stdout)
                d_new = store.load(est.ESTIMATES_KIND, n, version).json(est.ESTIMATES_FILE)
                g_old, g_new = d_old["diagnostics"], d_new["diagnostics"]
                steps += [g_old["steps_run"], g_new["steps_run"]]
                fit_s += [g_old["fit_s"], g_new["fit_s"]]
                same += g_old["best_step"] == g_new["best_step"]
                diffs.append(np.abs(np.asarray(d_new["values"][family]) - np.asarray(d_old["values"][family])))
            dd = np.concatenate(diffs)
            print(
                f"{family + ' ' + problem:<22} {steps[0]:>9.0f} {steps[1]:>7.0f} {fit_s[0]:>9.0f} {fit_s[1]:>6.0f} "
                f"{fit_s[0] / fit_s[1]:>6.2f}  {same:>4}/{len(olds)}  {dd.mean():.4f}  {dd.max():.4f}"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fits", nargs="*", default=[], help="family:problem:repetition:episodes:seed_offset")
    ap.add_argument("--out", default="benchmarks/dlmdp_stopping_fits")
    ap.add_argument("--analyse", action="store_true")
    ap.add_argument("--recompute", nargs="*", default=[], help="families whose paper artifacts to (re)compute")
    ap.add_argument("--side-by-side", nargs="*", default=[], help="family:problem:repetition:episodes")
    ap.add_argument("--against", help="git revision holding the old rule's artifacts: compare the stored ones")
    args = ap.parse_args()
    os.environ.setdefault("DBSOPE_QUIET", "1")
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for spec in args.fits:
        run_fit(spec, out)
    if args.analyse:
        analyse(out)
    if args.recompute:
        recompute(tuple(args.recompute))
    if args.side_by_side:
        side_by_side(args.side_by_side)
    if args.against:
        against(args.against)


if __name__ == "__main__":
    main()
