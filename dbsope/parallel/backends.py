"""``make_executor``: the executor of a backend by name, its arguments checked."""

from __future__ import annotations

import os
from typing import Any, Literal

from dbsope.parallel.dask_cluster import DaskExecutor
from dbsope.parallel.executor import Executor, InProcessExecutor
from dbsope.parallel.processes import ProcessExecutor

Backend = Literal["inprocess", "processes", "dask"]
BACKENDS: tuple[str, ...] = ("inprocess", "processes", "dask")


def _check_count(name: str, value: Any, allow_zero: bool = False) -> int:
    low = 0 if allow_zero else 1
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return value


def default_workers() -> int:
    """The cores this process may use (``os.sched_getaffinity``)."""
    return max(1, len(os.sched_getaffinity(0)))


def make_executor(
    backend: str = "inprocess",
    workers: int | None = None,
    scheduler: str | None = None,
    *,
    n_threads: int | None = None,
    retries: int = 2,
    start_method: str = "spawn",
) -> Executor:
    """The executor for ``backend`` (one of ``BACKENDS``).

    ``workers``: pool size for "processes" and for the LocalCluster of "dask" (default: the cores available);
    must be 1 or ``None`` for "inprocess". ``scheduler``: a Dask scheduler address (only for "dask"; then
    ``workers`` must be ``None``, the cluster has its own). ``n_threads``: threads per task (``DBSOPE_THREADS``);
    ``None``: 1 per worker on "processes" and "dask" (workers × threads = cores), the caller's setting in-process
    (one worker: the kernel may use every core). ``retries``: how often a lost task is run again.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    if workers is not None:
        _check_count("workers", workers)
    if n_threads is not None:
        _check_count("n_threads", n_threads)
    _check_count("retries", retries, allow_zero=True)
    if scheduler is not None:
        if backend != "dask":
            raise ValueError(f"scheduler (a Dask scheduler address) needs backend='dask', got backend={backend!r}")
        if not isinstance(scheduler, str) or not scheduler:
            raise ValueError(f"scheduler must be a Dask scheduler address such as 'tcp://host:8786', got {scheduler!r}")
        if workers is not None:
            raise ValueError(
                "workers sizes the LocalCluster started for the run; with scheduler= the cluster's own "
                f"workers are used, so pass workers=None (got {workers})"
            )
    if backend == "inprocess":
        if workers not in (None, 1):
            raise ValueError(
                f"the 'inprocess' backend runs one task at a time: workers must be 1 or None, got {workers}"
            )
        return InProcessExecutor(n_threads=n_threads)
    threads = 1 if n_threads is None else n_threads
    if backend == "processes":
        return ProcessExecutor(
            workers or default_workers(), n_threads=threads, retries=retries, start_method=start_method
        )
    if scheduler is not None:
        return DaskExecutor(scheduler=scheduler, n_threads=threads, retries=retries)
    return DaskExecutor(workers=workers or default_workers(), n_threads=threads, retries=retries)
