"""Meters of ``stage_throughput.py``: CPU per category, brain-s per batch size, and the paired kernel reference.

The paired reference runs the kernel's standalone case (``BrainBatch.run``, PD brains, 130-Hz DBS, the stage's
window length, kernel 1 thread) right after every ``pair_every``-th simulator call of the stage, at that call's
batch size, on brains of its own. It sees the machine's load at the same moments as the stage, which a reference
measured once after the stage does not; its CPU is left out of the stage and of every category.
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from typing import Any


class Meter:
    """CPU seconds per category (outermost call only) and simulated brain-s per batch size."""

    def __init__(self, pair_every: int = 0) -> None:
        self.cpu: dict[str, float] = defaultdict(float)
        self.brain_s: dict[int, float] = defaultdict(float)
        self.sim_cpu_by_b: dict[int, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._depth: dict[str, int] = defaultdict(int)
        self.pair_every = pair_every
        """Run the paired reference after every ``pair_every``-th simulator call per batch size (0: never)."""
        self.in_reference = False
        self.excluded: dict[str, float] = defaultdict(float)
        """CPU of the paired reference inside each category's timer (and under "total": all of it)."""
        self.ref_cpu_by_b: dict[int, float] = defaultdict(float)
        self.ref_brain_s_by_b: dict[int, float] = defaultdict(float)
        self._sim_calls_by_b: dict[int, int] = defaultdict(int)
        self._ref_sims: dict[int, Any] = {}
        self.excluded_wall = 0.0

    def paired_reference(self, n_brains: int, duration_ms: float) -> None:
        """After a stage's simulator call: the standalone kernel on ``n_brains`` brains for ``duration_ms``, every
        ``pair_every``-th call at this batch size, its CPU recorded apart and excluded from the stage."""
        calls = self._sim_calls_by_b[n_brains]
        self._sim_calls_by_b[n_brains] += 1
        if self.pair_every <= 0 or calls % self.pair_every or self.in_reference:
            return
        from dbsope.bgm import BrainBatch

        self.in_reference = True
        t0, w0 = time.process_time(), time.perf_counter()
        try:
            sim = self._ref_sims.get(n_brains)
            if sim is None:
                sim = BrainBatch("pd", list(range(1000, 1000 + n_brains)), impl="kernel", n_threads=1)
                sim.run(duration_ms, dbs_hz=130.0)
                self._ref_sims[n_brains] = sim
            t1 = time.process_time()
            sim.run(duration_ms, dbs_hz=130.0)
            self.ref_cpu_by_b[n_brains] += time.process_time() - t1
            self.ref_brain_s_by_b[n_brains] += n_brains * duration_ms / 1000.0
        finally:
            self.in_reference = False
            spent = time.process_time() - t0
            self.excluded_wall += time.perf_counter() - w0
            self.excluded["total"] += spent
            for category, depth in self._depth.items():
                if depth > 0:
                    self.excluded[category] += spent

    def paired_cpu_per_brain_s(self) -> dict[int, float]:
        """The paired reference's mean CPU s per brain-s, by batch size."""
        return {b: self.ref_cpu_by_b[b] / s for b, s in sorted(self.ref_brain_s_by_b.items()) if s > 0}

    @contextlib.contextmanager
    def timing(self, category: str) -> Iterator[None]:
        self._depth[category] += 1
        t0 = time.process_time()
        try:
            yield
        finally:
            self._depth[category] -= 1
            if self._depth[category] == 0:
                self.cpu[category] += time.process_time() - t0
                self.calls[category] += 1


class TimedSim:
    """A simulator whose ``run`` calls are timed and counted by batch size."""

    def __init__(self, sim: Any, meter: Meter) -> None:
        self._sim, self._meter = sim, meter

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sim, name)

    def __deepcopy__(self, memo: dict[int, Any]) -> TimedSim:
        import copy

        return TimedSim(copy.deepcopy(self._sim, memo), self._meter)

    def run(self, duration_ms: float, **stimulus: Any) -> Any:
        B = int(self._sim.n_brains)
        t0 = time.process_time()
        try:
            out = self._sim.run(duration_ms, **stimulus)
        finally:
            self._meter.sim_cpu_by_b[B] += time.process_time() - t0
            self._meter.brain_s[B] += B * duration_ms / 1000.0
        self._meter.paired_reference(B, duration_ms)
        return out


def _wrap_method(cls: type, name: str, meter: Meter, category: str) -> Callable[[], None]:
    original = cls.__dict__[name]

    @functools.wraps(original)
    def timed(self: Any, *args: Any, **kwargs: Any) -> Any:
        with meter.timing(category):
            return original(self, *args, **kwargs)

    setattr(cls, name, timed)
    return lambda: setattr(cls, name, original)


@contextlib.contextmanager
def instrumented(meter: Meter) -> Iterator[None]:
    """Patch the simulator factory, the environment and every policy/agent class for the duration."""
    from dbsope.agents import actor_critic, dqn, mixture, open_loop
    from dbsope.bgm import kernel as kernel_module
    from dbsope.envs import core
    from dbsope.envs import open_loop as env_open_loop
    from dbsope.experiments import ope_targets, pattern_search

    real_make = core.make_simulator
    real_build = ope_targets.build_policy

    def build(*args: Any, **kwargs: Any) -> Any:
        with meter.timing("setup"):
            return real_build(*args, **kwargs)

    ope_targets.build_policy = build
    real_kernel = kernel_module.run

    def kernel_run(**kwargs: Any) -> Any:
        if meter.in_reference:
            return real_kernel(**kwargs)
        with meter.timing("kernel_call"):
            return real_kernel(**kwargs)

    kernel_module.run = kernel_run

    def make(*args: Any, **kwargs: Any) -> TimedSim:
        return TimedSim(real_make(*args, **kwargs), meter)

    patched = [(core, "make_simulator"), (env_open_loop, "make_simulator"), (pattern_search, "make_simulator")]
    for mod, name in patched:
        setattr(mod, name, make)
    undo = [_wrap_method(core.DBSEnv, "reset", meter, "env"), _wrap_method(core.DBSEnv, "step", meter, "env")]
    for cls in (
        actor_critic.ScoresPolicy,
        actor_critic.ActorCriticAgent,
        dqn.EpsilonGreedyPolicy,
        dqn.DQNAgent,
        mixture.MixturePolicy,
        open_loop.PeriodicFrequency,
        open_loop.FixedPattern,
    ):
        if "act" in cls.__dict__:
            undo.append(_wrap_method(cls, "act", meter, "policy"))
    for cls in (actor_critic.ActorCriticAgent, dqn.DQNAgent):
        undo += [_wrap_method(cls, "observe", meter, "agent_learn"), _wrap_method(cls, "update", meter, "agent_learn")]
    try:
        yield
    finally:
        for fn in undo:
            fn()
        for mod, name in patched:
            setattr(mod, name, real_make)
        ope_targets.build_policy = real_build
        kernel_module.run = real_kernel
