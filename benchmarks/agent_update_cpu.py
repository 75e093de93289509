"""CPU per gradient update of the RL agents, fresh and at steady state (issue 21, item 2: pattern training's rest).

A fresh agent (``reproduce_cost.measure_update_cpu``'s setting) understates what an update costs later in a paper
training run: after ~600 updates, first moments of Adam whose gradients stay exactly 0 (dead ReLU units) decay by
β1 = 0.9 per step into the subnormal range, and every elementwise op that reads them takes microcode assists. Here
each agent's replay buffer holds the stored paper-profile transitions of its problem (every ``rl_checkpoint``'s
``episode.npz`` in ``data/``), and updates are timed in process CPU seconds, one thread, in two blocks: right after
``learning_starts`` and after ``--warm`` more updates. ``--flush-denormal`` adds a third block of the same agent with
subnormals flushed to zero (``torch.set_flush_denormal``), which changes the numbers: what it would gain, not used.

    python benchmarks/agent_update_cpu.py [--problem pattern] [--warm 1500] [--block 200] [--flush-denormal]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch


def stored_episodes(problem: str, data_dir: Path) -> tuple[list[dict[str, np.ndarray]], tuple[float, float]]:
    """Every stored paper checkpoint's episode of ``problem`` and the state scale they were trained with."""
    eps, scale = [], None
    for d in sorted((data_dir / "rl_checkpoint").glob("*/")):
        summary = json.loads((d / "summary.json").read_text())
        if summary["problem"] == problem:
            eps.append(dict(np.load(d / "episode.npz")))
            scale = tuple(summary["state_scale"])
    if scale is None:
        raise FileNotFoundError(f"no stored rl_checkpoint of problem {problem!r} under {data_dir}")
    return eps, (float(scale[0]), float(scale[1]))


def subnormal_entries(agent: Any) -> int:
    """Subnormal entries of the agent's Adam moments, parameters and gradients."""
    tiny = torch.finfo(torch.float32).tiny
    opts = [v for v in vars(agent).values() if isinstance(v, torch.optim.Optimizer)]
    n = 0
    for opt in opts:
        for p in opt.param_groups[0]["params"]:
            tensors = [p.detach(), p.grad, *(v for v in opt.state.get(p, {}).values() if v.dim() > 0)]
            n += sum(int(((t != 0) & (t.abs() < tiny)).sum()) for t in tensors if t is not None)
    return n


def block_ms(agent: Any, n: int) -> float:
    t0 = time.process_time()
    for _ in range(n):
        agent.update()
    return 1e3 * (time.process_time() - t0) / n


def measure(problem: str, name: str, warm: int, block: int, flush: bool, data_dir: Path) -> dict[str, Any]:
    from dbsope.agents import training as tr

    eps, scale = stored_episodes(problem, data_dir)
    agent = tr.new_agent(problem, name, 0, scale, env_gamma=tr.env_config(problem, tr.training_config("paper")).gamma)
    for ep in eps:
        for t in range(ep["rewards"].shape[1]):
            agent.observe(ep["states"][:, t], ep["actions"][:, t], ep["rewards"][:, t], ep["next_states"][:, t])
    out: dict[str, Any] = {"buffer": agent.buffer.size, "fresh_ms": block_ms(agent, block)}
    out["fresh_subnormals"] = subnormal_entries(agent)
    for _ in range(warm):
        agent.update()
    out["steady_ms"] = block_ms(agent, block)
    out["steady_subnormals"] = subnormal_entries(agent)
    if flush:
        torch.set_flush_denormal(True)
        try:
            out["steady_flush_denormal_ms"] = block_ms(agent, block)
        finally:
            torch.set_flush_denormal(False)
        out["steady_again_ms"] = block_ms(agent, block)
    out["steady_over_fresh"] = out["steady_ms"] / out["fresh_ms"]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problem", choices=("pattern", "frequency"), default="pattern")
    ap.add_argument("--configs", default="", help="comma-separated config names (default: the problem's four)")
    ap.add_argument("--warm", type=int, default=1500, help="updates between the fresh and the steady-state block")
    ap.add_argument("--block", type=int, default=200, help="updates per timed block")
    ap.add_argument("--flush-denormal", action="store_true")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    if args.warm < 0 or args.block < 1:
        ap.error(f"--warm must be >= 0 and --block >= 1, got {args.warm}, {args.block}")
    from dbsope import paths
    from dbsope.agents import training as tr

    torch.set_num_threads(1)
    names = [c for c in args.configs.split(",") if c] or tr.config_names(args.problem)
    data_dir = paths.data_dir(None)
    results = {n: measure(args.problem, n, args.warm, args.block, args.flush_denormal, data_dir) for n in names}
    for n, r in results.items():
        extra = f", flush-to-zero {r['steady_flush_denormal_ms']:.2f}" if "steady_flush_denormal_ms" in r else ""
        print(
            f"{args.problem} {n}: fresh {r['fresh_ms']:.2f} ms/update ({r['fresh_subnormals']} subnormals), after "
            f"{args.warm} more {r['steady_ms']:.2f} ({r['steady_subnormals']} subnormals){extra}; "
            f"steady/fresh {r['steady_over_fresh']:.2f}",
            flush=True,
        )
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
