"""DL-MDP cost at the paper's sizes (§5.1): state 2×20 = 40, pattern action 200 slots (top-90), hidden (384, 128).

Prints, for 1 and 2 torch threads:
- training gradient steps per second (batch ``--batch-size``) and the extrapolated time of 80 000 steps (paper),
  and steps per CPU-second of the process (wall-clock rates depend on what else runs on the machine);
- the feed-forward ablation's steps per second as the baseline, and the DL-MDP/feed-forward ratio;
- the rollout cost of 20 targets × 50 episodes × T_gt (= 15) model steps, and its ratio to the policy calls alone.

Data: the synthetic linear-Gaussian MDP at those sizes, 4 behaviour policies × 15 episodes × T = 200 (12 000 tuples,
as the paper). Usage: ``python benchmarks/dlmdp_speed.py [--steps 300] [--batch-size 256] [--threads 1 2]``.

``--accuracy-steps N`` (N > 0) also reports the OPE accuracy at these sizes, the protocol of paper §5.1 on the
synthetic MDP: 4 behaviour policies, 4 base targets + 16 eq.-26 mixtures = 20 targets, true values from 4 000
Monte-Carlo episodes each, DL-MDP and feed-forward trained N steps (batch 256, held-out selection), 50 rollouts per
target; RMSE, Spearman and mean bias, for pattern (top-90 of 200) and frequency (one-hot of 13) actions.

``--baseline-src DIR`` (issue 21): before/after in one run. DIR is another source tree (e.g. ``git archive main |
tar -x -C DIR``); each measurement runs in a fresh 1-thread subprocess importing ``dbsope`` from DIR ("before") and
from this tree ("after"), alternating, and reports the subprocess's CPU seconds (process_time):
- gradient steps per CPU-second of each model in ``--models`` at the paper sizes above (``--steps`` steps, one
  evaluation), and whether the trained parameters are bit-identical;
- with ``--cells problem:repetition:episodes ...`` (stored paper-profile Experiment 5.1 cells), the whole estimate
  (fit with the paper's early stopping + 20 targets' rollouts, through ``produce_estimates``): CPU seconds before and
  after, whether the 20 estimates agree bit for bit, and whether they equal the stored artifact in ``data/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from dbsope.ope import linear_gaussian as lg
from dbsope.ope.dlmdp import DLMDPConfig, RolloutConfig, evaluate_policies, fit_dlmdp, rollout
from dbsope.ope.feedforward import FeedForwardConfig, fit_feedforward

PAPER_STEPS = 80_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="gradient steps timed per configuration")
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--accuracy-steps", type=int, default=0, help="also report OPE accuracy (0: skip)")
    ap.add_argument("--baseline-src", help="source tree of the 'before' code: compare it with this tree")
    ap.add_argument(
        "--models",
        nargs="+",
        default=["dlmdp", "feedforward", "dlmdp_plus"],
        choices=["dlmdp", "feedforward", "dlmdp_plus"],
    )
    ap.add_argument("--cells", nargs="*", default=[], help="stored cells problem:repetition:episodes_per_behaviour")
    ap.add_argument("--repeats", type=int, default=3, help="timed fits per worker and per side (the fastest counts)")
    ap.add_argument("--worker", choices=["steps", "cell"], help=argparse.SUPPRESS)
    ap.add_argument("--model", default="dlmdp", help=argparse.SUPPRESS)
    ap.add_argument("--family", default="dlmdp", help=argparse.SUPPRESS)
    ap.add_argument("--problem", default="pattern", help=argparse.SUPPRESS)
    ap.add_argument("--repetition", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--episodes", type=int, default=3, help=argparse.SUPPRESS)
    ap.add_argument("--data-dir", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    os.environ.setdefault("DBSOPE_QUIET", "1")
    if args.worker:
        return worker(args)
    if args.baseline_src:
        return compare(args)

    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="scores", n_samples=20, action_dim=200, k=90))
    behaviour = [lg.pattern_policy(mdp, a, 0.5, sigma=0.3, seed=i) for i, a in enumerate([0.2, 0.4, 0.6, 0.8])]
    t0 = time.perf_counter()
    traj = lg.sample(mdp, behaviour, 15, 200, seed=0)
    print(
        f"data: {traj.n_transitions} tuples, state {traj.state_shape}, action {mdp.action_encoding} "
        f"({time.perf_counter() - t0:.1f} s to simulate)"
    )
    targets = [
        lg.pattern_policy(mdp, a, g, seed=10 + i)
        for i, (a, g) in enumerate((a, g) for a in np.linspace(0, 1, 10) for g in (0.0, 1.0))
    ]

    dl_cfg = DLMDPConfig(
        action=mdp.action_encoding, n_steps=args.steps, batch_size=args.batch_size, eval_every=args.steps
    )
    ff_cfg = FeedForwardConfig(
        action=mdp.action_encoding, n_steps=args.steps, batch_size=args.batch_size, eval_every=args.steps
    )
    print(
        f"\n{'threads':>7} {'DL-MDP steps/s':>15} {'80k steps':>10} {'steps/CPU-s':>12} {'FF steps/s':>11} "
        f"{'DL/FF':>6} {'rollout 20x50x15':>17} {'policy only':>12} {'ratio':>6}"
    )
    for n_threads in args.threads:
        torch.set_num_threads(n_threads)
        fit_dlmdp(traj, dataclasses.replace(dl_cfg, n_steps=20, eval_every=20), progress=False)  # warm-up
        t0, c0 = time.perf_counter(), time.process_time()
        fit = fit_dlmdp(traj, dl_cfg, progress=False)
        dl_rate = args.steps / (time.perf_counter() - t0)
        dl_cpu_rate = args.steps / (time.process_time() - c0)
        t0 = time.perf_counter()
        fit_feedforward(traj, ff_cfg, progress=False)
        ff_rate = args.steps / (time.perf_counter() - t0)

        ro = RolloutConfig(n_episodes=50, reward_bound=mdp.reward_bound)
        t0 = time.perf_counter()
        out = rollout(fit.model, targets, traj.states[:, 0], traj.gamma, ro)
        t_roll = time.perf_counter() - t0
        horizon = out.rewards.shape[-1]
        rng = np.random.default_rng(0)
        s = traj.states[:50, 0]
        t0 = time.perf_counter()
        for _ in range(horizon):
            for pi in targets:
                pi.act(s, rng)
        t_pol = time.perf_counter() - t0
        print(
            f"{n_threads:>7} {dl_rate:>15.1f} {PAPER_STEPS / dl_rate / 60:>8.1f} m {dl_cpu_rate:>12.1f} "
            f"{ff_rate:>11.1f} {dl_rate / ff_rate:>6.2f} {t_roll:>15.3f} s {t_pol:>10.3f} s {t_roll / t_pol:>6.1f}"
        )
    print(
        f"\n(rollout horizon T_gt = {horizon}; 80k-step time extrapolated from {args.steps} timed steps, "
        f"held-out evaluation excluded; steps/CPU-s counts the process's CPU time, which is robust to other "
        f"processes on the machine; os.getloadavg() = {tuple(round(x, 1) for x in os.getloadavg())})"
    )
    if args.accuracy_steps > 0:
        torch.set_num_threads(1)
        for kind in ("scores", "discrete"):
            accuracy(kind, args.accuracy_steps, seed=0)


def accuracy(kind: str, n_steps: int, seed: int) -> None:
    """Paper §5.1 protocol on the synthetic MDP at paper sizes (see the module docstring)."""
    if kind == "scores":
        mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="scores", n_samples=20, action_dim=200, k=90))
        behaviour = [
            lg.pattern_policy(mdp, a, g, sigma=0.3, seed=1)
            for a, g in [(0.1, 0.0), (0.3, 0.5), (0.5, -0.5), (0.7, 1.0)]
        ]
        base = [lg.pattern_policy(mdp, a, g, seed=1) for a, g in [(0.2, 0.0), (0.5, 1.0), (0.8, 2.0), (1.0, 0.0)]]
    else:
        mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="discrete", n_samples=20, n_actions=13))
        behaviour = [
            lg.frequency_policy(mdp, o, g, width=0.4) for o, g in [(0.2, 0.5), (0.4, 0.0), (0.6, 0.5), (0.8, 1.0)]
        ]
        base = [lg.frequency_policy(mdp, o, g) for o, g in [(0.0, 0.0), (0.5, 1.0), (0.9, 0.0), (0.7, 1.5)]]
    targets = list(base) + [
        lg.MixturePolicy(p, b, c) for p, b in zip(base, behaviour, strict=True) for c in (0.2, 0.4, 0.6, 0.8)
    ]
    truth, _, _ = lg.monte_carlo_values(mdp, targets, 4000, seed=100 + seed)
    traj = lg.sample(mdp, behaviour, 15, 200, seed=seed)
    print(
        f"\naccuracy, {kind} actions, {traj.n_transitions} tuples, 20 targets: true values in "
        f"[{truth.min():.2f}, {truth.max():.2f}] (std {truth.std():.2f})"
    )
    common = dict(action=mdp.action_encoding, n_steps=n_steps, batch_size=256, eval_every=100, seed=seed)
    for name, fit in (
        ("DL-MDP", lambda: fit_dlmdp(traj, DLMDPConfig(**common), progress=False)),
        ("feed-forward", lambda: fit_feedforward(traj, FeedForwardConfig(**common), progress=False)),
    ):
        t0 = time.perf_counter()
        result = fit()
        t_fit = time.perf_counter() - t0
        est = np.array(
            [
                e.value
                for e in evaluate_policies(
                    result.model, targets, traj, RolloutConfig(reward_bound=mdp.reward_bound, seed=seed)
                )
            ]
        )
        print(
            f"  {name:>12}: RMSE {np.sqrt(np.mean((est - truth) ** 2)):.3f}, Spearman "
            f"{spearmanr(est, truth)[0]:.3f}, mean bias {np.mean(est - truth):+.3f}; selected step "
            f"{result.best_step}/{n_steps} ({t_fit:.0f} s)"
        )


# ============================================================================================ before/after (issue 21)
def worker(args: argparse.Namespace) -> None:
    """One measurement in this process (run by ``compare`` under either source tree); prints one JSON line."""
    torch.set_num_threads(1)
    if args.worker == "steps":
        from dbsope.ope.dlmdp_plus import DLMDPPlusConfig, fit_dlmdp_plus

        mdp, traj = paper_data()
        n = args.steps
        if args.model == "dlmdp_plus":
            cfg = DLMDPPlusConfig(
                action=mdp.action_encoding,
                n_steps=n,
                eval_every=n,
                patience=None,
                selection_horizon=15,
                gamma=traj.gamma,
            )
            fit_dlmdp_plus(traj, dataclasses.replace(cfg, n_steps=10, eval_every=10))

            def fit_once() -> torch.nn.Module:
                return fit_dlmdp_plus(traj, cfg).model
        else:
            cls, fit = (DLMDPConfig, fit_dlmdp) if args.model == "dlmdp" else (FeedForwardConfig, fit_feedforward)
            cfg = cls(action=mdp.action_encoding, n_steps=n, batch_size=256, eval_every=n)
            fit(traj, dataclasses.replace(cfg, n_steps=10, eval_every=10), progress=False)

            def fit_once() -> torch.nn.Module:
                return fit(traj, cfg, progress=False).model

        cpus = []
        for _ in range(args.repeats):
            c0 = time.process_time()
            model = fit_once()
            cpus.append(time.process_time() - c0)
        out = {"cpu_s": cpus, "digest": params_digest(model)}
    else:
        import json as _json
        import tempfile

        from dbsope import paths
        from dbsope.experiments import ope_diagnosis as od
        from dbsope.experiments import ope_estimates as est

        data = str(paths.repo_root() / "data") if args.data_dir is None else args.data_dir
        task = od.estimate_task(args.problem, args.repetition, args.episodes, args.family, data)
        with tempfile.TemporaryDirectory() as tmp:
            c0 = time.process_time()
            est.produce_estimates(task, Path(tmp), data_dir=data)
            cpu = time.process_time() - c0
            doc = _json.loads((Path(tmp) / est.ESTIMATES_FILE).read_text())
        out = {
            "cpu_s": cpu,
            "values": doc["values"][args.family],
            "diagnostics": {k: doc["diagnostics"][k] for k in ("best_step", "steps_run", "fit_s", "rollout_s")},
        }
    import dbsope

    out["source"] = str(Path(dbsope.__file__).parent)
    print("RESULT " + json.dumps(out))


def paper_data() -> tuple[lg.LinearGaussianMDP, object]:
    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="scores", n_samples=20, action_dim=200, k=90))
    behaviour = [lg.pattern_policy(mdp, a, 0.5, sigma=0.3, seed=i) for i, a in enumerate([0.2, 0.4, 0.6, 0.8])]
    return mdp, lg.sample(mdp, behaviour, 15, 200, seed=0)


def params_digest(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        h.update(name.encode() + tensor.detach().numpy().tobytes())
    return h.hexdigest()[:16]


def run_worker(src: str, argv: list[str]) -> dict:
    """``worker`` in a fresh 1-thread process importing ``dbsope`` from ``src``."""
    env = {**os.environ, "PYTHONPATH": src, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "DBSOPE_QUIET": "1"}
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), *argv],
        env=env,
        cwd=src,
        capture_output=True,
        text=True,
        check=False,
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        raise RuntimeError(f"worker {argv} under {src} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    out = json.loads(lines[-1][len("RESULT ") :])
    if Path(out["source"]).resolve() != (Path(src) / "dbsope").resolve():
        raise RuntimeError(f"worker under {src} imported dbsope from {out['source']}")
    return out


def compare(args: argparse.Namespace) -> None:
    """Baseline (``--baseline-src``, e.g. ``git archive main``) against this tree, alternating, in one run."""
    here = str(Path(__file__).resolve().parents[1])
    print(f"before: {args.baseline_src}; after: {here}; 1 thread each; CPU s = the worker's process_time")
    print(
        f"\n{'model':>12} {'steps':>6} {'before steps/CPU-s':>19} {'after':>7} {'ratio':>6}  same parameters  "
        f"(fastest of {2 * args.repeats} fits per side, two workers per side, alternating)"
    )
    for model in args.models:
        argv = ["--worker", "steps", "--model", model, "--steps", str(args.steps), "--repeats", str(args.repeats)]
        runs = [(run_worker(args.baseline_src, argv), run_worker(here, argv)) for _ in range(2)]
        before = args.steps / min(c for b, _ in runs for c in b["cpu_s"])
        after = args.steps / min(c for _, a in runs for c in a["cpu_s"])
        same = len({r["digest"] for pair in runs for r in pair}) == 1
        print(f"{model:>12} {args.steps:>6} {before:>19.1f} {after:>7.1f} {after / before:>6.2f}  {same}")
    if not args.cells:
        return
    print(
        f"\n{'family':>12} {'cell':>16} {'steps run':>9} {'before CPU s':>12} {'after':>7} {'ratio':>6}  "
        f"same 20 estimates  stored equal"
    )
    for family in args.models:
        for cell in args.cells:
            problem, rep, eps = cell.split(":")
            argv = [
                "--worker",
                "cell",
                "--family",
                family,
                "--problem",
                problem,
                "--repetition",
                rep,
                "--episodes",
                eps,
                "--data-dir",
                str(Path(here) / "data"),
            ]
            b, a = run_worker(args.baseline_src, argv), run_worker(here, argv)
            stored = stored_values(family, problem, int(rep), int(eps))
            print(
                f"{family:>12} {cell:>16} {a['diagnostics']['steps_run']:>9} {b['cpu_s']:>12.1f} "
                f"{a['cpu_s']:>7.1f} {b['cpu_s'] / a['cpu_s']:>6.2f}  {a['values'] == b['values']!s:>17}  "
                f"{a['values'] == stored}"
            )
            if a["values"] != b["values"]:
                diff = np.abs(np.asarray(a["values"]) - np.asarray(b["values"]))
                print(f"{'':>12} max |after − before| = {diff.max():.3g}")


def stored_values(family: str, problem: str, repetition: int, episodes: int) -> list[float] | None:
    from dbsope import cache, paths
    from dbsope.experiments import ope_diagnosis as od
    from dbsope.experiments import ope_estimates as est

    data = paths.repo_root() / "data"
    task = od.estimate_task(problem, repetition, episodes, family, data)
    store, version = cache.Cache(data), est.estimator_code_version(family)
    if not store.exists(est.ESTIMATES_KIND, task, version):
        return None
    return store.load(est.ESTIMATES_KIND, task, version).json(est.ESTIMATES_FILE)["values"][family]


if __name__ == "__main__":
    main()
