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
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np
import torch

from dbsope.ope import linear_gaussian as lg
from scipy.stats import spearmanr

from dbsope.ope.dlmdp import DLMDPConfig, RolloutConfig, evaluate_policies, fit_dlmdp, rollout
from dbsope.ope.feedforward import FeedForwardConfig, fit_feedforward

PAPER_STEPS = 80_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="gradient steps timed per configuration")
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--accuracy-steps", type=int, default=0, help="also report OPE accuracy (0: skip)")
    args = ap.parse_args()
    os.environ.setdefault("DBSOPE_QUIET", "1")

    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="scores", n_samples=20, action_dim=200, k=90))
    behaviour = [lg.pattern_policy(mdp, a, 0.5, sigma=0.3, seed=i) for i, a in enumerate([0.2, 0.4, 0.6, 0.8])]
    t0 = time.perf_counter()
    traj = lg.sample(mdp, behaviour, 15, 200, seed=0)
    print(f"data: {traj.n_transitions} tuples, state {traj.state_shape}, action {mdp.action_encoding} "
          f"({time.perf_counter() - t0:.1f} s to simulate)")
    targets = [lg.pattern_policy(mdp, a, g, seed=10 + i) for i, (a, g) in
               enumerate((a, g) for a in np.linspace(0, 1, 10) for g in (0.0, 1.0))]

    dl_cfg = DLMDPConfig(action=mdp.action_encoding, n_steps=args.steps, batch_size=args.batch_size,
                         eval_every=args.steps)
    ff_cfg = FeedForwardConfig(action=mdp.action_encoding, n_steps=args.steps, batch_size=args.batch_size,
                               eval_every=args.steps)
    print(f"\n{'threads':>7} {'DL-MDP steps/s':>15} {'80k steps':>10} {'steps/CPU-s':>12} {'FF steps/s':>11} "
          f"{'DL/FF':>6} {'rollout 20x50x15':>17} {'policy only':>12} {'ratio':>6}")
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
        print(f"{n_threads:>7} {dl_rate:>15.1f} {PAPER_STEPS / dl_rate / 60:>8.1f} m {dl_cpu_rate:>12.1f} {ff_rate:>11.1f} "
              f"{dl_rate / ff_rate:>6.2f} {t_roll:>15.3f} s {t_pol:>10.3f} s {t_roll / t_pol:>6.1f}")
    print(f"\n(rollout horizon T_gt = {horizon}; 80k-step time extrapolated from {args.steps} timed steps, "
          f"held-out evaluation excluded; steps/CPU-s counts the process's CPU time, which is robust to other "
          f"processes on the machine; os.getloadavg() = {tuple(round(x, 1) for x in os.getloadavg())})")
    if args.accuracy_steps > 0:
        torch.set_num_threads(1)
        for kind in ("scores", "discrete"):
            accuracy(kind, args.accuracy_steps, seed=0)


def accuracy(kind: str, n_steps: int, seed: int) -> None:
    """Paper §5.1 protocol on the synthetic MDP at paper sizes (see the module docstring)."""
    if kind == "scores":
        mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="scores", n_samples=20, action_dim=200, k=90))
        behaviour = [lg.pattern_policy(mdp, a, g, sigma=0.3, seed=1)
                     for a, g in [(0.1, 0.0), (0.3, 0.5), (0.5, -0.5), (0.7, 1.0)]]
        base = [lg.pattern_policy(mdp, a, g, seed=1) for a, g in [(0.2, 0.0), (0.5, 1.0), (0.8, 2.0), (1.0, 0.0)]]
    else:
        mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="discrete", n_samples=20, n_actions=13))
        behaviour = [lg.frequency_policy(mdp, o, g, width=0.4) for o, g in [(0.2, 0.5), (0.4, 0.0), (0.6, 0.5), (0.8, 1.0)]]
        base = [lg.frequency_policy(mdp, o, g) for o, g in [(0.0, 0.0), (0.5, 1.0), (0.9, 0.0), (0.7, 1.5)]]
    targets = list(base) + [lg.MixturePolicy(p, b, c) for p, b in zip(base, behaviour) for c in (0.2, 0.4, 0.6, 0.8)]
    truth, _, _ = lg.monte_carlo_values(mdp, targets, 4000, seed=100 + seed)
    traj = lg.sample(mdp, behaviour, 15, 200, seed=seed)
    print(f"\naccuracy, {kind} actions, {traj.n_transitions} tuples, 20 targets: true values in "
          f"[{truth.min():.2f}, {truth.max():.2f}] (std {truth.std():.2f})")
    common = dict(action=mdp.action_encoding, n_steps=n_steps, batch_size=256, eval_every=100, seed=seed)
    for name, fit in (("DL-MDP", lambda: fit_dlmdp(traj, DLMDPConfig(**common), progress=False)),
                      ("feed-forward", lambda: fit_feedforward(traj, FeedForwardConfig(**common), progress=False))):
        t0 = time.perf_counter()
        result = fit()
        t_fit = time.perf_counter() - t0
        est = np.array([e.value for e in evaluate_policies(result.model, targets, traj,
                                                              RolloutConfig(reward_bound=mdp.reward_bound, seed=seed))])
        print(f"  {name:>12}: RMSE {np.sqrt(np.mean((est - truth) ** 2)):.3f}, Spearman "
              f"{spearmanr(est, truth)[0]:.3f}, mean bias {np.mean(est - truth):+.3f}; selected step "
              f"{result.best_step}/{n_steps} ({t_fit:.0f} s)")


if __name__ == "__main__":
    main()
