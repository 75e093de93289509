"""What the environment adds to the simulator's own time per window (issue target: <= 5%).

Runs both MDPs on B brains for a few 2-s windows and times, in the same run, the simulator call inside each
``step`` (``BrainBatch.run``) and the whole ``step`` (simulation + biomarkers + state + reward + validation), and
the rollout loop around it (policy calls, logging). Prints the ratios.

    python benchmarks/env_overhead.py --n-brains 8 --n-windows 3
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _timing import TimedSim  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from dbsope.agents import FixedPattern, PeriodicFrequency, evenly_spaced_pattern
from dbsope.envs import FrequencyEnv, FrequencyEnvConfig, PatternEnv, PatternEnvConfig, RewardConfig, core, rollout


def measure(env, policy, n_brains: int, n_windows: int) -> dict[str, float]:
    """Seconds in the simulator and in total, for bare ``step`` calls and for a whole ``rollout``."""
    sims: list[TimedSim] = []
    real = core.make_simulator

    def timed_make(*args, **kwargs):
        sims.append(TimedSim(real(*args, **kwargs)))
        return sims[-1]

    core.make_simulator = timed_make
    try:
        states = env.reset(np.arange(n_brains) + 100)
        warm = sims[-1].seconds
        rng = np.random.default_rng(0)
        t_step = 0.0
        for _ in range(n_windows):
            a, _ = policy.act(states, rng)
            executed = env.execute(a)
            t0 = time.perf_counter()
            states = env.step(executed).states
            t_step += time.perf_counter() - t0
        sim_step = sims[-1].seconds - warm
        t0 = time.perf_counter()
        rollout(env, policy, n_brains, seed=0, batch_size=n_brains, n_steps=n_windows)
        t_roll = time.perf_counter() - t0
    finally:
        core.make_simulator = real
    return {"sim_s": sim_step, "step_s": t_step, "rollout_s": t_roll, "rollout_sim_s": sims[-1].seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-brains", type=int, default=8)
    ap.add_argument("--n-windows", type=int, default=3)
    ap.add_argument("--n-threads", type=int, default=1)
    args = ap.parse_args()
    reward = RewardConfig(xi_beta_mv2=9.9)
    horizon = args.n_windows
    cases = [
        (
            "frequency (180 Hz)",
            FrequencyEnv(FrequencyEnvConfig(horizon=horizon, reward=reward, n_threads=args.n_threads)),
            PeriodicFrequency(180.0),
        ),
        (
            "pattern (90 pulses, sigma 0.1)",
            PatternEnv(PatternEnvConfig(horizon=horizon, reward=reward, n_threads=args.n_threads)),
            FixedPattern(evenly_spaced_pattern(), sigma=0.1),
        ),
    ]
    print(f"B = {args.n_brains} brains, {args.n_windows} windows of 2 s, {args.n_threads} simulator thread(s)")
    print("| MDP | simulator s/window | env.step s/window | step overhead | rollout overhead |")
    print("|---|---|---|---|---|")
    for name, env, pol in cases:
        m = measure(env, pol, args.n_brains, args.n_windows)
        n = args.n_windows
        step_over = (m["step_s"] - m["sim_s"]) / m["sim_s"]
        roll_over = (m["rollout_s"] - m["rollout_sim_s"]) / m["rollout_sim_s"]
        print(f"| {name} | {m['sim_s'] / n:.3f} | {m['step_s'] / n:.3f} | {step_over:+.2%} | {roll_over:+.2%} |")
    print("overhead = (time - simulator time) / simulator time, both measured in this run; target <= 5%.")
    print("The rollout column also counts the warm-up window, per-episode policy calls and logging.")


if __name__ == "__main__":
    main()
