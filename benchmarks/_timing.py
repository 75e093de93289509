"""Shared by the benchmarks (run as scripts: ``python benchmarks/x.py`` puts this folder on sys.path)."""

from __future__ import annotations

import time
from typing import Any


class TimedSim:
    """Wraps a simulator and accumulates the wall time of its ``run`` calls."""

    def __init__(self, sim: Any) -> None:
        self.sim, self.seconds = sim, 0.0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sim, name)

    def run(self, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return self.sim.run(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0
