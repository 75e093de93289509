"""``python -m dbsope.agents.training``: train the RL controllers (resumable), print the final controllers'
evaluation table (Must-show 2) and optionally prune the intermediate checkpoints."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from dbsope.agents.checkpoints import prune_checkpoints
from dbsope.agents.controller_eval import evaluate_controllers
from dbsope.agents.train_loop import train_controllers
from dbsope.agents.training_setup import PROBLEMS, PROFILES


def train_command(problem: str, profile: str) -> str:
    """The shell command that trains (resuming) a problem's four controllers at a profile."""
    return f"python -m dbsope.agents.training --profile {profile} --problem {problem}"


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m dbsope.agents.training --profile paper [--problem frequency] [--config dqn_aq1e-4]``: train
    (resuming), then print the final controllers' evaluation table (Must-show 2)."""
    import argparse

    ap = argparse.ArgumentParser(description="Train the RL controllers (resumable) and evaluate the final ones.")
    ap.add_argument("--profile", default="smoke", choices=sorted(PROFILES))
    ap.add_argument("--problem", action="append", choices=list(PROBLEMS), help="default: both")
    ap.add_argument("--config", action="append", help="config name(s); default: the problem's four")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-threads", type=int, default=None, help="simulator threads")
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("--no-eval", action="store_true")
    ap.add_argument(
        "--prune",
        action="store_true",
        help="after training, delete the per-episode checkpoints except episode 10 and the last",
    )
    args = ap.parse_args(argv)
    for problem in args.problem or list(PROBLEMS):
        t0 = time.perf_counter()
        runs = train_controllers(
            problem,
            args.config,
            args.profile,
            args.seed,
            data_dir=args.data_dir,
            n_threads=args.n_threads,
            progress=True,
        )
        print(f"{problem}: trained in {time.perf_counter() - t0:.0f} s")
        for name, run in runs.items():
            print(f"  {name}: returns per episode {np.round(run.curve['return_discounted'], 2).tolist()}")
        if not args.no_eval and args.config is None:
            table = evaluate_controllers(problem, args.profile, args.seed, data_dir=args.data_dir)
            for name, row in table["rows"].items():
                print(
                    f"  {name:18s} return {row['return_discounted']:6.2f}  pulses {row['pulse_hz_mean']:6.1f} Hz  "
                    f"ē {row['e_bar_mean']:.3f}  β̄ {row['beta_bar_mean_mv2']:.2f} mV²"
                )
        if args.prune and args.config is None:
            removed = prune_checkpoints(problem, args.profile, args.seed, data_dir=args.data_dir)
            print(f"{problem}: pruned {len(removed)} intermediate checkpoints")
