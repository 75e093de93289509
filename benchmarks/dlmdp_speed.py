"""DL-MDP cost at the paper's sizes (§5.1): state 2×20 = 40, pattern action 200 slots (top-90), hidden (384, 128).

Prints, for 1 and 2 torch threads:
- training gradient steps per second (batch ``--batch-size``) and the extrapolated time of 80 000 steps (paper);
- the feed-forward ablation's steps per second as the baseline, and the DL-MDP/feed-forward ratio;
- the rollout cost of 20 targets × 50 episodes × T_gt (= 15) model steps, and its ratio to the policy calls alone.

Data: the synthetic linear-Gaussian MDP at those sizes, 4 behaviour policies × 15 episodes × T = 200 (12 000 tuples,
as the paper). Usage: ``python benchmarks/dlmdp_speed.py [--steps 300] [--batch-size 256] [--threads 1 2]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np
import torch

from dbsope.ope import linear_gaussian as lg
from dbsope.ope.dlmdp import DLMDPConfig, RolloutConfig, fit_dlmdp, rollout
from dbsope.ope.feedforward import FeedForwardConfig, fit_feedforward

PAPER_STEPS = 80_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="gradient steps timed per configuration")
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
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
    print(f"\n{'threads':>7} {'DL-MDP steps/s':>15} {'80k steps':>10} {'FF steps/s':>11} {'DL/FF':>6} "
          f"{'rollout 20x50x15':>17} {'policy only':>12} {'ratio':>6}")
    for n_threads in args.threads:
        torch.set_num_threads(n_threads)
        fit_dlmdp(traj, dataclasses.replace(dl_cfg, n_steps=20, eval_every=20), progress=False)  # warm-up
        t0 = time.perf_counter()
        fit = fit_dlmdp(traj, dl_cfg, progress=False)
        dl_rate = args.steps / (time.perf_counter() - t0)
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
        print(f"{n_threads:>7} {dl_rate:>15.1f} {PAPER_STEPS / dl_rate / 60:>8.1f} m {ff_rate:>11.1f} "
              f"{dl_rate / ff_rate:>6.2f} {t_roll:>15.3f} s {t_pol:>10.3f} s {t_roll / t_pol:>6.1f}")
    print(f"\n(rollout horizon T_gt = {horizon}; 80k-step time extrapolated from {args.steps} timed steps, "
          f"held-out evaluation excluded)")


if __name__ == "__main__":
    main()
