"""CPU per gradient update of the RL agents, fresh and at steady state (issue 21, item 2: pattern training's rest).

A fresh agent (``reproduce_cost.measure_update_cpu``'s setting) understates what an update costs later in a paper
training run: after ~600 updates, first moments of Adam whose gradients stay exactly 0 (dead ReLU units) decay by
β1 = 0.9 per step into the subnormal range, and every elementwise op that reads them takes microcode assists. Here
each agent's replay buffer holds the stored paper-profile transitions of its problem (every ``rl_checkpoint``'s
``episode.npz`` in ``data/``), and updates are timed in process CPU seconds, one thread, in two blocks: right after
``learning_starts`` and after ``--warm`` more updates. ``--flush-denormal`` adds a third block of the same agent with
subnormals flushed to zero (``torch.set_flush_denormal``), which changes the numbers: what it would gain, not used.

``--baseline`` also times the same agent's update written with the plain torch calls (``nn.utils.clip_grad_norm_``,
``opt.step()``, a per-tensor Polyak loop, the critic's weights in the actor step's graph), interleaved with the
agent's own in rounds on two copies, fresh and at steady state, and checks after every round that both copies
hold bitwise the same weights and optimiser state: the before/after ratio of ``dbsope.agents.optim_steps``.

    python benchmarks/agent_update_cpu.py [--problem pattern] [--warm 1500] [--block 200] [--flush-denormal]
        [--baseline]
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


def block_ms(agent: Any, n: int, update: Any = None) -> float:
    t0 = time.process_time()
    for _ in range(n):
        (update or type(agent).update)(agent)
    return 1e3 * (time.process_time() - t0) / n


def plain_polyak(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    with torch.no_grad():
        for pt, p in zip(target.parameters(), source.parameters(), strict=True):
            pt.mul_(1.0 - tau).add_(p, alpha=tau)


def plain_update(agent: Any) -> dict[str, float] | None:
    """The agent's update (eqs. 10-11 or 15) with the plain torch calls it had before ``optim_steps``."""
    from torch import nn

    cfg = agent.cfg
    if agent.buffer.size < cfg.learning_starts:
        return None
    s, a, r, s2 = agent.buffer.sample(cfg.batch_size, agent.generator)
    if agent.problem == "frequency":
        with torch.no_grad():
            y = r + cfg.gamma * agent.q_target(s2).max(dim=1).values
        loss = torch.mean((agent.q(s).gather(1, a.view(-1, 1)).squeeze(1) - y) ** 2)
        agent.opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(agent.q.parameters(), cfg.grad_clip)
        agent.opt.step()
        plain_polyak(agent.q_target, agent.q, cfg.tau)
        agent.n_updates += 1
        return {"q_loss": loss.item()}
    with torch.no_grad():
        y = r + cfg.gamma * agent.critic_target(s2, agent.actor_target(s2))
    critic_loss = torch.mean((agent.critic(s, a) - y) ** 2)
    agent.critic_opt.zero_grad()
    critic_loss.backward()
    nn.utils.clip_grad_norm_(agent.critic.parameters(), cfg.grad_clip)
    agent.critic_opt.step()
    actor_loss = -agent.critic(s, agent.actor(s)).mean()
    agent.actor_opt.zero_grad()
    actor_loss.backward()
    nn.utils.clip_grad_norm_(agent.actor.parameters(), cfg.grad_clip)
    agent.actor_opt.step()
    plain_polyak(agent.actor_target, agent.actor, cfg.tau)
    plain_polyak(agent.critic_target, agent.critic, cfg.tau)
    agent.n_updates += 1
    return {"critic_loss": critic_loss.item(), "actor_objective": -actor_loss.item()}


def same_state(a: Any, b: Any) -> bool:
    """Bitwise equality of two agents' ``state_dict`` (weights, targets, optimiser moments, generator)."""

    def flat(v: Any) -> list[Any]:
        if isinstance(v, dict):
            return [x for k in sorted(v, key=str) for x in (str(k), *flat(v[k]))]
        if isinstance(v, (list, tuple)):
            return [x for item in v for x in flat(item)]
        if isinstance(v, torch.Tensor):
            return [str(v.dtype), tuple(v.shape), v.detach().numpy().tobytes()]
        return [repr(v)]

    return flat(a.state_dict()) == flat(b.state_dict())


def versus_plain(agent: Any, rounds: int, block: int) -> dict[str, Any]:
    """Interleaved rounds of ``block`` updates: the agent's own update vs ``plain_update`` on a copy."""
    import copy

    twin = copy.deepcopy(agent)
    own, plain, identical = [], [], True
    for _ in range(rounds):
        plain.append(block_ms(twin, block, plain_update))
        own.append(block_ms(agent, block))
        identical = identical and same_state(agent, twin)
    return {
        "plain_ms": float(np.median(plain)),
        "own_ms": float(np.median(own)),
        "own_over_plain": float(np.median(own) / np.median(plain)),
        "bit_identical": identical,
    }


def measure(
    problem: str, name: str, warm: int, block: int, flush: bool, data_dir: Path, baseline: bool = False
) -> dict[str, Any]:
    from dbsope.agents import training as tr

    eps, scale = stored_episodes(problem, data_dir)
    agent = tr.new_agent(problem, name, 0, scale, env_gamma=tr.env_config(problem, tr.training_config("paper")).gamma)
    for ep in eps:
        for t in range(ep["rewards"].shape[1]):
            agent.observe(ep["states"][:, t], ep["actions"][:, t], ep["rewards"][:, t], ep["next_states"][:, t])
    out: dict[str, Any] = {"buffer": agent.buffer.size}
    if baseline:
        out["fresh_vs_plain"] = versus_plain(agent, 4, max(1, block // 4))
    out["fresh_ms"] = block_ms(agent, block)
    out["fresh_subnormals"] = subnormal_entries(agent)
    for _ in range(warm):
        agent.update()
    out["steady_ms"] = block_ms(agent, block)
    out["steady_subnormals"] = subnormal_entries(agent)
    if baseline:
        out["steady_vs_plain"] = versus_plain(agent, 4, max(1, block // 4))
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
    ap.add_argument("--baseline", action="store_true", help="also time the plain-torch update (before/after)")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    if args.warm < 0 or args.block < 1:
        ap.error(f"--warm must be >= 0 and --block >= 1, got {args.warm}, {args.block}")
    from dbsope import paths
    from dbsope.agents import training as tr

    torch.set_num_threads(1)
    names = [c for c in args.configs.split(",") if c] or tr.config_names(args.problem)
    data_dir = paths.data_dir(None)
    results = {
        n: measure(args.problem, n, args.warm, args.block, args.flush_denormal, data_dir, args.baseline) for n in names
    }
    for n, r in results.items():
        extra = f", flush-to-zero {r['steady_flush_denormal_ms']:.2f}" if "steady_flush_denormal_ms" in r else ""
        print(
            f"{args.problem} {n}: fresh {r['fresh_ms']:.2f} ms/update ({r['fresh_subnormals']} subnormals), after "
            f"{args.warm} more {r['steady_ms']:.2f} ({r['steady_subnormals']} subnormals){extra}; "
            f"steady/fresh {r['steady_over_fresh']:.2f}",
            flush=True,
        )
        for phase in ("fresh", "steady"):
            if f"{phase}_vs_plain" in r:
                v = r[f"{phase}_vs_plain"]
                print(
                    f"  {phase}: plain torch {v['plain_ms']:.2f} ms, optim_steps {v['own_ms']:.2f} ms, ratio "
                    f"{v['own_over_plain']:.3f}, bit-identical {v['bit_identical']}",
                    flush=True,
                )
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
