"""The executor interface (``Executor``: ``map`` in task order, progress, ``close``), what every backend runs in
a worker (``run_task``), and the in-process reference backend. See ``dbsope.parallel`` for the backends."""

from __future__ import annotations

import abc
import os
import pickle
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TypeVar

from dbsope.config import environ

T = TypeVar("T")
R = TypeVar("R")

THREAD_ENV_VARS: tuple[str, ...] = ("DBSOPE_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""The variables a worker sets to ``n_threads``: the simulator kernel's (read at every kernel call) and BLAS's."""


class LostTaskError(RuntimeError):
    """Tasks were lost (their worker died) more often than ``retries`` allows."""


def thread_env(n_threads: int | None) -> dict[str, str]:
    """The environment that makes a task use ``n_threads`` threads (empty for ``None``: leave the caller's)."""
    return {} if n_threads is None else {name: str(n_threads) for name in THREAD_ENV_VARS}


def run_task(fn: Callable[[T], R], task: T, env: Mapping[str, str]) -> R:
    """``fn(task)`` with ``env`` set in ``os.environ`` (what every backend runs, in the worker)."""
    os.environ.update(env)
    return fn(task)


@dataclass(frozen=True)
class TaskCall:
    """``run_task(fn, task, env)`` as one argument-free callable (Dask never looks inside it for futures or
    task tuples)."""

    fn: Callable[[Any], Any]
    task: Any
    env: Mapping[str, str]

    def __call__(self) -> Any:
        return run_task(self.fn, self.task, self.env)


class Executor(abc.ABC):
    """Runs independent tasks and returns their results in task order; a context manager (``close`` on exit)."""

    backend: str = ""

    def __init__(self, workers: int, n_threads: int | None, retries: int) -> None:
        self.workers = workers
        self.n_threads = n_threads
        self.retries = retries
        self.env = thread_env(n_threads)
        self.lost_tasks = 0
        """How many task runs were lost to dead workers and retried (processes backend; 0 elsewhere)."""
        self.closed = False

    def map(
        self,
        fn: Callable[[T], R],
        tasks: Iterable[T],
        *,
        desc: str | None = None,
        cost: Sequence[float] | None = None,
        unit: str = "task",
    ) -> list[R]:
        """``[fn(t) for t in tasks]``, computed on this backend; the first exception a task raises is raised here.

        Progress (tqdm, quiet under ``DBSOPE_QUIET``) counts tasks, or ``cost[i]`` ``unit`` per finished task
        (e.g. simulated brain-seconds, so the bar's rate and ETA are in simulated time).
        """
        if self.closed:
            raise RuntimeError(f"{self!r} is closed; make a new executor with make_executor")
        if not callable(fn):
            raise TypeError(f"fn must be callable, got {type(fn).__name__}")
        items = list(tasks)
        if cost is not None and len(cost) != len(items):
            raise ValueError(f"cost must give one number per task ({len(items)}), got {len(cost)}")
        if not items:
            return []
        with Progress([1.0] * len(items) if cost is None else [float(c) for c in cost], desc, unit) as bar:
            return self._map(fn, items, bar)

    @abc.abstractmethod
    def _map(self, fn: Callable[[T], R], tasks: list[T], bar: Progress) -> list[R]: ...

    def close(self) -> None:
        """Release the workers (idempotent); ``map`` is refused afterwards."""
        self.closed = True
        self._close()

    def _close(self) -> None:  # noqa: B027 (a hook: backends without workers release nothing)
        """Backend-specific release of the workers."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(workers={self.workers}, n_threads={self.n_threads}, retries={self.retries})"


class Progress:
    """A tqdm bar advanced by ``weights[i]`` when task i finishes."""

    def __init__(self, weights: list[float], desc: str | None, unit: str) -> None:
        from dbsope.config import progress

        self.weights = weights
        self.bar = progress(total=sum(weights), desc=desc or "tasks", unit=unit)

    def done(self, i: int) -> None:
        self.bar.update(self.weights[i])

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()


def check_picklable(fn: Callable[..., Any], tasks: Sequence[Any]) -> None:
    """Raise ``TypeError`` naming ``fn`` or the first task that cannot be sent to another process."""
    try:
        pickle.dumps(fn)
    except Exception as e:
        raise TypeError(f"fn must be picklable (a top-level function or a callable dataclass), got {fn!r}: {e}") from e
    for i, task in enumerate(tasks):
        try:
            pickle.dumps(task)
        except Exception as e:
            raise TypeError(f"task {i} must be picklable (e.g. a frozen config dataclass), got {task!r}: {e}") from e


class InProcessExecutor(Executor):
    """Tasks one after the other in the calling process (``n_threads`` set around each call if given)."""

    backend = "inprocess"

    def __init__(self, n_threads: int | None = None) -> None:
        super().__init__(1, n_threads, 0)

    def _map(self, fn: Callable[[T], R], tasks: list[T], bar: Progress) -> list[R]:
        results = []
        with environ(self.env):
            for i, task in enumerate(tasks):
                results.append(fn(task))
                bar.done(i)
        return results
