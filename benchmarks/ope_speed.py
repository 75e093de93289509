"""Time every OPE estimator at the paper's size (mdp.md §6): 12 000 logged transitions (4 behaviours × 15 episodes ×
T = 200), states of 40 numbers (shape (2, 20)), 20 targets (4 base policies + 16 synthetic mixtures, eq. 26).

    python benchmarks/ope_speed.py [--kind discrete|scores] [--targets 20] [--threads 1]
    python benchmarks/ope_speed.py --baseline DIR [--families fqe deis] [--stored-cell PROBLEM:REP:K] [--seed-offset 0]

``discrete``: 13 actions (frequency control), ε-greedy-like softmax behaviours. ``scores``: 200-slot Gaussian score
vectors (σ = 0.1, top-90 executed; pattern control), DEIS with log_ratio_clip = 5 (score-vector log ratios exceed the
float32 range otherwise). The data are synthetic (a linear-Gaussian system), since only shapes and sizes matter here.
Prints wall and CPU seconds (CPU time is robust to other load on the machine) for all targets per estimator and the
ratio to PDWIS over the same targets, measured in this run,
then RMSE / Spearman / regret@1 against on-policy Monte-Carlo ground truth (``--truth-episodes`` per target).

``--baseline DIR``: before/after in one run. DIR holds an older ``dbsope`` package (e.g.
``git archive main dbsope | tar -x -C DIR``); each family in ``--families`` runs through the estimator registry
(``registry.family(f).make(params, context).fit(traj).estimate(targets)``, the API both trees share) once in a
subprocess importing DIR's ``dbsope`` and once importing this tree's, and the table prints CPU seconds
(``process_time``, robust to other load) of each, their ratio, and the largest difference of the estimates. The data
are the synthetic set above, or with ``--stored-cell PROBLEM:REP:K`` a stored paper-profile Experiment 5.1 cell
(problem, repetition, episodes per behaviour) read from ``data/``, run with that cell's settings and seed (plus
``--seed-offset``) and also compared with its stored estimates (those of the code version the tree names, if stored).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dbsope.data import Trajectories
from dbsope.policy import project_scores

N_BEHAVIORS, EPISODES, T, STATE_SHAPE, N_ACTIONS, SLOTS, K_ON = 4, 15, 200, (2, 20), 13, 200, 90


@dataclass(frozen=True)
class LinearSoftmax:
    """π(a|s) = c·softmax(W s / τ) + (1 − c)·base(a|s) (base None ⇒ c = 1)."""

    W: np.ndarray
    temperature: float
    base: LinearSoftmax | None = None
    c: float = 1.0
    kind: str = "discrete"
    n_actions: int = N_ACTIONS

    def probs(self, states: np.ndarray) -> np.ndarray:
        z = states.reshape(len(states), -1) @ self.W / self.temperature
        p = np.exp(z - z.max(1, keepdims=True))
        p /= p.sum(1, keepdims=True)
        return p if self.base is None else self.c * p + (1 - self.c) * self.base.probs(states)

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return np.log(self.probs(states)[np.arange(len(states)), actions])

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        p = self.probs(states)
        a = (p.cumsum(1) < rng.random((len(p), 1))).sum(1).clip(0, N_ACTIONS - 1)
        return a, np.log(p[np.arange(len(p)), a])


@dataclass(frozen=True)
class GaussianScores:
    """Scores N(sigmoid(W s), σ² I) on 200 slots; mixtures of eq. (26) as c·π + (1 − c)·base densities."""

    W: np.ndarray
    sigma: float = 0.1
    base: GaussianScores | None = None
    c: float = 1.0
    kind: str = "scores"

    def _lp_own(self, states: np.ndarray, a: np.ndarray) -> np.ndarray:
        m = self._mean(states)
        return -0.5 * (((a - m) / self.sigma) ** 2).sum(1) - SLOTS * np.log(self.sigma * np.sqrt(2 * np.pi))

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        own = self._lp_own(states, actions)
        if self.base is None:
            return own
        return np.logaddexp(np.log(self.c) + own, np.log1p(-self.c) + self.base.log_prob(states, actions))

    def _mean(self, states: np.ndarray) -> np.ndarray:
        return 1 / (1 + np.exp(-states.reshape(len(states), -1) @ self.W))

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        m = self._mean(states)
        if self.base is not None:  # per row: π's own mean with probability c, else the base policy's
            m = np.where(rng.random((len(m), 1)) < self.c, m, self.base._mean(states))
        a = m + self.sigma * rng.standard_normal(m.shape)
        return a, self.log_prob(states, a)


def make_policies(kind: str, rng: np.random.Generator) -> tuple[list, list, np.ndarray]:
    """Behaviours, the 20 targets (4 bases + eq. 26 mixtures with c ∈ {.2, .4, .6, .8}) and the action effects."""
    D = int(np.prod(STATE_SHAPE))
    n_act = N_ACTIONS if kind == "discrete" else SLOTS
    if kind == "discrete":
        behaviors = [LinearSoftmax(rng.normal(size=(D, n_act)) * 0.3, 2.0) for _ in range(N_BEHAVIORS)]
        bases = [LinearSoftmax(rng.normal(size=(D, n_act)) * 0.3, 1.0) for _ in range(N_BEHAVIORS)]
        mix = lambda b, mu, c: LinearSoftmax(b.W, b.temperature, mu, c)  # noqa: E731
    else:
        behaviors = [GaussianScores(rng.normal(size=(D, n_act)) * 0.05) for _ in range(N_BEHAVIORS)]
        bases = [GaussianScores(b.W + rng.normal(size=(D, n_act)) * 0.01) for b in behaviors]
        mix = lambda b, mu, c: GaussianScores(b.W, b.sigma, mu, c)  # noqa: E731
    targets = bases + [mix(b, mu, c) for b, mu in zip(bases, behaviors) for c in (0.2, 0.4, 0.6, 0.8)]
    return behaviors, targets, rng.normal(size=(n_act, D)) * 0.3


def rollout(
    kind: str, policies: list, pid: np.ndarray, horizon: int, effect: np.ndarray, rng: np.random.Generator
) -> Trajectories:
    """Episodes of s' = 0.9 s + 0.1 tanh(u E) + 0.1 ε, r = −mean(s'²); episode i follows policies[pid[i]]."""
    D, n = int(np.prod(STATE_SHAPE)), len(pid)
    n_act = effect.shape[0]
    s = np.zeros((n, horizon + 1, D))
    s[:, 0] = rng.normal(size=(n, D))
    acts = np.zeros((n, horizon), np.int64) if kind == "discrete" else np.zeros((n, horizon, SLOTS), np.float32)
    env = None if kind == "discrete" else np.zeros((n, horizon, SLOTS), np.int8)
    logp = np.zeros((n, horizon))
    for t in range(horizon):
        for b in np.unique(pid):
            rows = pid == b
            acts[rows, t], logp[rows, t] = policies[b].act(s[rows, t], rng)
        u = np.eye(n_act)[acts[:, t]] if kind == "discrete" else project_scores(acts[:, t], K_ON)
        if env is not None:
            env[:, t] = u
        s[:, t + 1] = 0.9 * s[:, t] + 0.1 * np.tanh(u @ effect) + 0.1 * rng.normal(size=(n, D))
    states = s.reshape(n, horizon + 1, *STATE_SHAPE).astype(np.float32)
    return Trajectories(
        states=states[:, :horizon],
        actions=acts,
        rewards=-np.mean(s[:, 1:] ** 2, axis=2),
        next_states=states[:, 1:],
        behavior_logp=logp,
        policy_ids=pid.astype(np.int64),
        seeds=np.arange(n),
        gamma=0.5,
        kind=kind,
        env_actions=env,
    )


BENCH_PARAMS = {
    "deis_steps": 1500,
    "deis_batch_size": 256,
    "fqe_iterations": 25,
    "fqe_steps_per_iteration": 100,
    "fqe_batch_size": 256,
    "fqe_action_samples": 8,
}
"""The paper-profile settings of the two learned families (``EstimatorSettings``' defaults)."""


def worker(args: argparse.Namespace) -> None:
    """One family on one data set with whichever ``dbsope`` is importable; prints a JSON line."""
    from dbsope.ope import registry
    from dbsope.ope.base import EstimatorContext

    torch.set_num_threads(args.threads)
    stored: dict | None = None
    if args.stored_cell:
        from dbsope import cache
        from dbsope.experiments import ope_diagnosis as od
        from dbsope.experiments import ope_estimates as est
        from dbsope.experiments.ope_targets import build_policy

        problem, rep, k = args.stored_cell.split(":")
        data = str(Path(__file__).resolve().parents[1] / "data")
        task = od.estimate_task(problem, int(rep), int(k), args.worker, data)
        store = cache.Cache(data)
        version = est.estimator_code_version(args.worker)
        if store.exists(est.ESTIMATES_KIND, task, version):
            stored = store.load(est.ESTIMATES_KIND, task, version).json(est.ESTIMATES_FILE)["values"]
        traj = est.task_data(task, data)
        targets = [build_policy(spec, data) for spec in task.targets]
        params = dict(task.params)
        ctx = EstimatorContext(horizon=task.horizon, seed=task.seed + args.seed_offset)
    else:
        rng = np.random.default_rng(0)
        behaviors, targets, effect = make_policies(args.kind, rng)
        targets = targets[: args.targets]
        traj = rollout(args.kind, behaviors, np.repeat(np.arange(N_BEHAVIORS), EPISODES), T, effect, rng)
        params = {k: v for k, v in BENCH_PARAMS.items() if k.startswith(args.worker)}
        ctx = EstimatorContext(horizon=20, seed=args.seed_offset)
    c0, t0 = time.process_time(), time.perf_counter()
    res = registry.family(args.worker).make(params, ctx).fit(traj).estimate(targets)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    values = {m: [float(v) for v in res.values(m)] for m in res.estimates}
    doc = {"cpu_s": cpu, "wall_s": wall, "values": values, "stored": stored, "n_transitions": traj.n_transitions}
    print(json.dumps(doc))


def compare(args: argparse.Namespace) -> None:
    """Baseline tree vs this tree, family by family, in subprocesses (module docstring)."""
    here = str(Path(__file__).resolve().parents[1])
    trees = {"baseline": str(Path(args.baseline).resolve()), "new": here}
    if not (Path(trees["baseline"]) / "dbsope" / "__init__.py").exists():
        raise SystemExit(f"--baseline: {trees['baseline']} holds no dbsope package")
    if "deis" in args.families and args.kind == "scores" and not args.stored_cell:
        raise SystemExit(
            "--families deis needs --kind discrete or --stored-cell: the registry's DEIS has no "
            "log_ratio_clip, and the synthetic score-vector log ratios overflow float32 without one"
        )
    flags = ["--threads", str(args.threads), "--kind", args.kind, "--targets", str(args.targets)]
    flags += ["--seed-offset", str(args.seed_offset)] + (
        ["--stored-cell", args.stored_cell] if args.stored_cell else []
    )
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    data = args.stored_cell or f"synthetic {args.kind}, {args.targets} targets"
    print(f"before/after on {data}, seed offset {args.seed_offset}, torch threads {args.threads}")
    print(
        f"{'family':<8}{'method':<8}{'CPU s baseline':>16}{'CPU s new':>11}{'ratio':>8}"
        f"{'max|new-base|':>15}{'max|base-stored|':>18}{'max|new-stored|':>17}"
    )
    for family in args.families:
        out = {}
        for name, tree in trees.items():
            cmd = [sys.executable, __file__, "--worker", family, *flags]
            run = subprocess.run(cmd, env={**env, "PYTHONPATH": tree}, capture_output=True, text=True, check=False)
            if run.returncode != 0:
                raise SystemExit(f"{name} {family} failed:\n{run.stderr[-3000:]}")
            out[name] = json.loads(run.stdout.strip().splitlines()[-1])
        b, n = out["baseline"], out["new"]
        for m in n["values"]:
            vb, vn = np.array(b["values"][m]), np.array(n["values"][m])
            d_st = f"{'-':>18}{'-':>17}"
            if b["stored"]:
                st = np.array(b["stored"][m])
                d_st = f"{np.abs(vb - st).max():>18.3g}{np.abs(vn - st).max():>17.3g}"
            print(
                f"{family:<8}{m:<8}{b['cpu_s']:>16.1f}{n['cpu_s']:>11.1f}{b['cpu_s'] / n['cpu_s']:>8.2f}"
                f"{np.abs(vn - vb).max():>15.3g}{d_st}"
            )
        if args.json:
            Path(args.json).with_suffix(f".{family}.json").write_text(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kind", choices=("discrete", "scores"), default="discrete")
    ap.add_argument("--targets", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--truth-episodes", type=int, default=300)
    ap.add_argument("--baseline", help="directory holding the baseline dbsope package (before/after mode)")
    ap.add_argument("--families", nargs="+", choices=("fqe", "deis"), default=["fqe", "deis"])
    ap.add_argument("--stored-cell", help="PROBLEM:REP:K, a stored paper-profile cell (before/after mode)")
    ap.add_argument("--seed-offset", type=int, default=0)
    ap.add_argument("--json", help="also write each family's raw before/after numbers to JSON.<family>.json")
    ap.add_argument("--worker", choices=("fqe", "deis"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    if args.baseline:
        return compare(args)
    full_table(args)


def full_table(args: argparse.Namespace) -> None:
    """Every estimator of this tree on the synthetic data, with accuracy against on-policy ground truth."""
    from dbsope.ope import importance as imp
    from dbsope.ope.deis import DEISConfig, deis_many
    from dbsope.ope.dr import dr, wdr
    from dbsope.ope.fqe import FQEConfig, fqe_many
    from dbsope.ope.metrics import metric_table

    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    behaviors, targets, effect = make_policies(args.kind, rng)
    targets = targets[: args.targets]
    traj = rollout(args.kind, behaviors, np.repeat(np.arange(N_BEHAVIORS), EPISODES), T, effect, rng)
    # ground truth: on-policy Monte Carlo, truncated at T_gt = 20 (γ^20 · max|r| / (1 − γ) < 1e-4 here)
    truth = np.array(
        [
            rollout(args.kind, [pi], np.zeros(args.truth_episodes, np.int64), 20, effect, rng).episode_returns().mean()
            for pi in targets
        ]
    )
    print(
        f"data: {traj.n_transitions} transitions, state {traj.state_shape}, kind {traj.kind}, "
        f"{len(targets)} targets, torch threads {args.threads}"
    )
    deis_cfg = DEISConfig(log_ratio_clip=5.0) if args.kind == "scores" else DEISConfig()
    times: dict[str, float] = {}
    cpu: dict[str, float] = {}
    values: dict[str, list[float]] = {}

    def run(name: str, fn, joint: bool = False) -> list:
        """fn(k, π) per target, or with ``joint`` fn(None, targets) once for all (the batched estimators)."""
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(None, targets) if joint else [fn(k, pi) for k, pi in enumerate(targets)]
        times[name], cpu[name] = time.perf_counter() - t0, time.process_time() - c0
        return out

    tlps = run("target log-probs", lambda k, pi: imp.target_logp(traj, pi))
    for m in imp.IS_METHODS:
        values[m] = run(
            m,
            lambda k, pi, m=m: (
                imp.importance_sampling(
                    traj.rewards, traj.behavior_logp, tlps[k], traj.gamma, m, log_density=traj.kind == "scores"
                ).value
            ),
        )
    seeds = list(range(len(targets)))
    fits = run("fqe", lambda _, pis: fqe_many(traj, pis, FQEConfig(), seeds=seeds), joint=True)
    values["fqe"] = [f.value for f in fits]
    values["dr (given fqe)"] = [r.value for r in run("dr (given fqe)", lambda k, pi: dr(traj, pi, fqe_result=fits[k]))]
    values["wdr (given fqe)"] = [
        r.value for r in run("wdr (given fqe)", lambda k, pi: wdr(traj, pi, fqe_result=fits[k]))
    ]
    values["deis"] = [r.value for r in run("deis", lambda _, pis: deis_many(traj, pis, deis_cfg, seed=0), joint=True)]
    base = times["pdwis"]
    print(f"{'estimator':<18}{'wall s (all targets)':>21}{'CPU s':>10}{'wall/target':>13}{'ratio to pdwis':>16}")
    for name, sec in times.items():
        print(f"{name:<18}{sec:>21.3f}{cpu[name]:>10.3f}{sec / len(targets):>13.3f}{sec / base:>16.0f}")
    ess = [
        imp.importance_sampling(
            traj.rewards, traj.behavior_logp, lp, traj.gamma, log_density=traj.kind == "scores"
        ).ess_per_step
        for lp in tlps
    ]
    print(
        f"IS diagnostics: mean ESS over targets at t = 0, 1, 5: {np.mean([e[[0, 1, 5]] for e in ess], 0).round(1)}"
        f" of {traj.n_episodes} episodes (synthetic data: accuracy numbers below are a sanity check only)"
    )
    print(
        f"ground truth ({args.truth_episodes} on-policy episodes each): mean {truth.mean():+.4f}, "
        f"range [{truth.min():+.4f}, {truth.max():+.4f}]"
    )
    print(f"{'estimator':<18}{'RMSE':>10}{'Spearman':>10}{'regret@1':>10}")
    for name, v in values.items():
        t = metric_table(np.array(v), truth)
        print(f"{name:<18}{t['rmse']:>10.4f}{t['spearman']:>10.3f}{t['regret_at_1']:>10.3f}")


if __name__ == "__main__":
    main()
