"""Share of RL training wall time spent outside the simulator (architecture.md §Performance rules).

Runs the real training loop (``dbsope.agents.training.train_controllers``) for one short episode of each problem
with the paper's four configs sharing one batch of brains (B = 4 × brains_per_controller), and times, in the same
run, the simulator calls (``BrainBatch.run``), the whole ``env.step`` and the agent work (acting, replay,
updates). A short episode never reaches ``learning_starts``, so the cost of the per-step gradient updates at a full
replay buffer (paper-size networks, batch 64) is measured separately and added. Prints the ratios and the estimate
for a paper-profile training run (4 configs × 50 episodes × 200 steps per problem, one brain per controller).

    python benchmarks/agent_overhead.py --horizon 3 --n-threads 1
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch
from _timing import TimedSim  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from dbsope.agents import training as tr
from dbsope.envs import core


def loop_costs(problem: str, horizon: int, brains: int, n_threads: int | None, xi_beta: float) -> dict[str, float]:
    """One training episode of the four configs on a shared batch: seconds per env step (batch)."""
    sims: list[TimedSim] = []
    real = core.make_simulator

    def timed_make(*args, **kwargs):
        sims.append(TimedSim(real(*args, **kwargs)))
        return sims[-1]

    cfg = tr.TrainingConfig(n_episodes=1, horizon=horizon, brains_per_controller=brains, xi_beta_mv2=xi_beta)
    core.make_simulator = timed_make
    try:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            runs = tr.train_controllers(problem, seed=0, training=cfg, data_dir=d, n_threads=n_threads)
            total = time.perf_counter() - t0
    finally:
        core.make_simulator = real
    curve = next(iter(runs.values())).curve
    n_win = horizon + cfg.warmup_windows
    return {
        "total_s": total,
        "episode_wall_s": float(curve["wall_s"][0]),
        "sim_s": sims[-1].seconds,
        "env_s": float(curve["env_s"][0]),
        "agent_s": float(curve["agent_s"][0]),
        "n_windows": n_win,
        "n_steps": horizon,
        "n_brains": 4 * brains,
    }


def update_cost(problem: str, n_reps: int) -> float:
    """Seconds for one env step's agent work per controller at a full buffer: act + observe + updates_per_step."""
    name = tr.config_names(problem)[0]
    agent = tr.new_agent(problem, name, 0, (0.1, 10.0), env_gamma=tr.env_config(problem, tr.training_config()).gamma)
    rng = np.random.default_rng(0)
    s = np.stack([rng.uniform(0, 0.4, (512, 20)), rng.uniform(0, 20, (512, 20))], 1).astype(np.float32)
    a, _ = agent.act(s, rng)
    agent.observe(s, a, rng.normal(size=512), s)
    t0 = time.perf_counter()
    for _ in range(n_reps):
        act, _ = agent.act(s[:1], rng)
        agent.observe(s[:1], act, np.zeros(1), s[:1])
        for _ in range(agent.cfg.updates_per_step):
            agent.update()
    return (time.perf_counter() - t0) / n_reps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, default=3)
    ap.add_argument("--brains-per-controller", type=int, default=1)
    ap.add_argument("--n-threads", type=int, default=1, help="simulator threads")
    ap.add_argument("--torch-threads", type=int, default=1)
    ap.add_argument("--xi-beta", type=float, default=10.0, help="ξ_β (mV²) for the run; the cost does not depend on it")
    args = ap.parse_args()
    torch.set_num_threads(args.torch_threads)
    print(
        f"agent overhead: 4 configs share one batch, {args.brains_per_controller} brain(s) each, "
        f"{args.horizon} steps + warm-up, simulator threads {args.n_threads}, torch threads {args.torch_threads}"
    )
    for problem in tr.PROBLEMS:
        loop = loop_costs(problem, args.horizon, args.brains_per_controller, args.n_threads, args.xi_beta)
        upd = update_cost(problem, 50)
        steps, B = loop["n_steps"], loop["n_brains"]
        sim_step = loop["sim_s"] / loop["n_windows"]
        env_over = (loop["env_s"] - loop["sim_s"]) / loop["n_windows"]
        agent_step = loop["agent_s"] / steps
        agent_full = agent_step + 4 * upd
        total_step = sim_step + env_over + agent_full
        outside = (env_over + agent_full) / total_step
        print(f"\n[{problem}] per env step of the batch (B = {B} brains, one 2-s window each):")
        per_bs = sim_step / (2.0 * B)
        print(f"  simulator (BrainBatch.run)        {sim_step:8.3f} s   ({per_bs:.3f} s per brain-second)")
        print(f"  env overhead (biomarkers, state)  {env_over:8.3f} s   ratio to simulator {env_over / sim_step:.3f}")
        print(f"  agents, measured in the loop      {agent_step:8.4f} s   (short episode: no updates yet)")
        print(f"  + 4 x updates at a full buffer    {4 * upd:8.4f} s   ({upd * 1e3:.2f} ms per controller-step)")
        print(f"  share of wall time outside the simulator: {outside:.1%}")
        n_win_paper = 50 * 201
        wall_paper = n_win_paper * total_step * (4 / B)
        print(
            f"  paper profile (4 configs x 50 ep x 200 steps, + warm-up): {4 * n_win_paper * 2:,} brain-seconds, "
            f"estimated {wall_paper / 3600:.2f} h on one core at this speed (B = 4 per call)"
        )


if __name__ == "__main__":
    main()
