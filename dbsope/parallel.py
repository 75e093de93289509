"""One executor interface for the simulation-heavy stages: in-process, local processes or a Dask cluster
(architecture.md §Performance rules).

Controller training runs, behaviour data, ground-truth rollouts and Algorithm-1 seeds are lists of independent
tasks: a picklable top-level function applied to picklable task values (frozen config dataclasses)::

    from dbsope import parallel

    with parallel.make_executor("processes", workers=2) as ex:      # or "inprocess", or "dask"
        results = ex.map(simulate, configs)                         # in task order

    with parallel.make_executor("dask", scheduler="tcp://host:8786") as ex:   # an existing cluster
        artifacts = parallel.map_cached(ex, "ground_truth", produce, configs)  # dbsope.cache artifacts

Backends:

- ``"inprocess"``: tasks run one after the other in the caller (the reference; no pickling).
- ``"processes"``: a ``concurrent.futures.ProcessPoolExecutor`` of ``workers`` processes started with ``spawn``
  (or ``forkserver``). A worker that dies (killed, out of memory) breaks the pool: the unfinished tasks are
  resubmitted to a fresh pool, at most ``retries`` times.
- ``"dask"``: a ``distributed.Client`` on ``scheduler`` (an address), or on a ``LocalCluster`` of ``workers``
  processes × 1 thread started for the run and shut down on exit. The scheduler reschedules the tasks of a lost
  worker (up to ``retries`` losses per task on a local cluster, the cluster's ``allowed-failures`` otherwise);
  ``retries`` is also passed to ``Client.submit``, so a task that raised is run again up to ``retries`` times.

Threads: every task on a pool backend runs with ``DBSOPE_THREADS`` (the simulator kernel's OpenMP threads) and the
BLAS/OpenMP variables set to ``n_threads`` (default 1), so workers × threads = cores; in-process tasks keep the
caller's setting unless ``n_threads`` is given.

No duplicated or lost results: ``map_cached`` runs each task as a ``dbsope.cache`` artifact keyed by its
(kind, config). A stored artifact is loaded (one that fails verification is an error, never recomputed); a missing
one is computed into a staging directory and renamed into place atomically under the key's file lock, so a retried task, or two workers
racing on one key, leave exactly one artifact, and an interrupted run resumes from the artifacts already saved.
On a cluster the data directory must be on a file system every worker shares.

A worked example, rolling out an open-loop policy in chunks of episodes on any backend, is
``dbsope.experiments.parallel_rollout``; this module imports nothing from the agents, environments, estimators or
experiments.
"""

from __future__ import annotations

import abc
import contextlib
import multiprocessing
import os
import pickle
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_EXCEPTION, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, TypeVar

from dbsope import cache, paths
from dbsope.config import environ

T = TypeVar("T")
R = TypeVar("R")

Backend = Literal["inprocess", "processes", "dask"]
BACKENDS: tuple[str, ...] = ("inprocess", "processes", "dask")
START_METHODS: tuple[str, ...] = ("spawn", "forkserver")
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


def _init_worker(env: Mapping[str, str]) -> None:
    os.environ.update(env)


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

    def map(self, fn: Callable[[T], R], tasks: Iterable[T], *, desc: str | None = None,
            cost: Sequence[float] | None = None, unit: str = "task") -> list[R]:  # fmt: skip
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
        with _Progress([1.0] * len(items) if cost is None else [float(c) for c in cost], desc, unit) as bar:
            return self._map(fn, items, bar)

    @abc.abstractmethod
    def _map(self, fn: Callable[[T], R], tasks: list[T], bar: "_Progress") -> list[R]: ...

    def close(self) -> None:
        """Release the workers (idempotent); ``map`` is refused afterwards."""
        self.closed = True
        self._close()

    def _close(self) -> None:
        """Backend-specific release of the workers."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:  # fmt: skip
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(workers={self.workers}, n_threads={self.n_threads}, retries={self.retries})"


class _Progress:
    """A tqdm bar advanced by ``weights[i]`` when task i finishes."""

    def __init__(self, weights: list[float], desc: str | None, unit: str) -> None:
        from dbsope.config import progress

        self.weights = weights
        self.bar = progress(total=sum(weights), desc=desc or "tasks", unit=unit)

    def done(self, i: int) -> None:
        self.bar.update(self.weights[i])

    def __enter__(self) -> "_Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()


def _check_picklable(fn: Callable[..., Any], tasks: Sequence[Any]) -> None:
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

    def _map(self, fn: Callable[[T], R], tasks: list[T], bar: _Progress) -> list[R]:
        results = []
        with environ(self.env):
            for i, task in enumerate(tasks):
                results.append(fn(task))
                bar.done(i)
        return results


class ProcessExecutor(Executor):
    """A pool of ``workers`` local processes (``spawn``/``forkserver``); a broken pool is replaced and the
    unfinished tasks resubmitted, at most ``retries`` times per ``map``."""

    backend = "processes"

    def __init__(self, workers: int, n_threads: int | None = 1, retries: int = 2, start_method: str = "spawn") -> None:
        if start_method not in START_METHODS:
            raise ValueError(f"start_method must be one of {list(START_METHODS)}, got {start_method!r}")
        super().__init__(workers, n_threads, retries)
        self.start_method = start_method
        self._pool: ProcessPoolExecutor | None = None

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                             mp_context=multiprocessing.get_context(self.start_method),
                                             initializer=_init_worker, initargs=(self.env,))  # fmt: skip
        return self._pool

    def _discard_pool(self, terminate: bool) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if terminate:  # stop tasks still running (a failed or interrupted map); artifacts in progress are atomic
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                if proc.is_alive():
                    proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)

    def _map(self, fn: Callable[[T], R], tasks: list[T], bar: _Progress) -> list[R]:
        _check_picklable(fn, tasks)
        results: dict[int, R] = {}
        pending = list(range(len(tasks)))
        losses = 0
        while pending:
            try:
                lost = self._round(fn, tasks, pending, results, bar)
            except BaseException:
                self._discard_pool(terminate=True)
                raise
            if lost:
                self._discard_pool(terminate=True)
                losses += 1
                self.lost_tasks += len(lost)
                if losses > self.retries:
                    raise LostTaskError(f"{len(lost)} task(s) (indices {lost[:10]}) were lost to dead workers "
                                        f"{losses} times; retries={self.retries}")  # fmt: skip
                warnings.warn(f"a worker died; resubmitting {len(lost)} task(s) to a fresh pool "
                              f"(retry {losses} of {self.retries})", RuntimeWarning, stacklevel=3)  # fmt: skip
            pending = lost
        return [results[i] for i in range(len(tasks))]

    def _round(self, fn: Callable[[T], R], tasks: list[T], pending: list[int], results: dict[int, R],
               bar: _Progress) -> list[int]:  # fmt: skip
        """Submit the ``pending`` tasks to the pool, store their results; returns the tasks lost to a broken pool."""
        pool = self._get_pool()
        try:
            futures: dict[Future[R], int] = {pool.submit(run_task, fn, tasks[i], self.env): i for i in pending}
        except BrokenProcessPool:
            return list(pending)
        lost = []
        not_done = set(futures)
        while not_done:
            done, not_done = wait(not_done, return_when=FIRST_EXCEPTION)
            for fut in done:
                exc = fut.exception()
                if isinstance(exc, BrokenProcessPool):
                    lost.append(futures[fut])
                elif exc is not None:
                    raise exc
                else:
                    results[futures[fut]] = fut.result()
                    bar.done(futures[fut])
        return sorted(lost)

    def _close(self) -> None:
        self._discard_pool(terminate=False)


LOCAL_HOST = "127.0.0.1"
"""The interface a ``LocalCluster`` listens on (scheduler, its HTTP routes, workers, nannies) unless ``host`` is
given: nothing is served beyond this machine."""


class DaskExecutor(Executor):
    """A ``distributed.Client`` on ``scheduler``, or on a ``LocalCluster`` (``workers`` processes × 1 thread)
    started here, listening on ``host`` only (default 127.0.0.1), and closed by ``close``."""

    backend = "dask"

    def __init__(self, workers: int | None = None, scheduler: str | None = None, n_threads: int | None = 1,
                 retries: int = 2, connect_timeout_s: float | None = None, host: str = LOCAL_HOST) -> None:  # fmt: skip
        import dask
        from dask.utils import parse_timedelta
        from distributed import Client, LocalCluster

        self._cluster: Any = None
        if connect_timeout_s is None:  # Dask's own setting (30 s unless DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT)
            connect_timeout_s = float(parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"), "s"))
        if scheduler is not None:
            try:
                self._client = Client(scheduler, timeout=connect_timeout_s)
            except OSError as e:
                raise ConnectionError(f"cannot reach the Dask scheduler at {scheduler!r}: {e}") from e
            n = len(self._client.scheduler_info().get("workers", {}))
        else:
            if workers is None:
                raise ValueError("DaskExecutor needs workers (the LocalCluster size) or a scheduler address")
            if not isinstance(host, str) or not host or "://" in host or ":" in host:
                raise ValueError(f"host must be an interface address such as {LOCAL_HOST!r} (no port), got {host!r}")
            with dask.config.set({"distributed.scheduler.allowed-failures": retries}):
                # no dashboard; the scheduler's HTTP routes on a free port of `host` (8787 may be taken)
                self._cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host=host,
                                             dashboard_address=None, worker_dashboard_address=None,
                                             scheduler_kwargs={"dashboard_address": f"{host}:0"},
                                             env=thread_env(n_threads))  # fmt: skip
            try:
                self._client = Client(self._cluster)
            except BaseException:
                self._cluster.close()
                raise
            n = workers
        super().__init__(n, n_threads, retries)
        self.scheduler = scheduler

    @property
    def client(self) -> Any:
        """The ``distributed.Client`` (e.g. to watch or restart workers)."""
        return self._client

    def _map(self, fn: Callable[[T], R], tasks: list[T], bar: _Progress) -> list[R]:
        from distributed import KilledWorker, as_completed

        _check_picklable(fn, tasks)
        futures = [self._client.submit(TaskCall(fn, task, self.env), pure=False, retries=self.retries)
                   for task in tasks]  # fmt: skip
        index = {fut.key: i for i, fut in enumerate(futures)}
        try:
            for fut in as_completed(futures):
                if fut.status == "error":
                    fut.result()  # raises the task's exception (or KilledWorker)
                bar.done(index[fut.key])
            return self._client.gather(futures)
        except KilledWorker as e:
            self._client.cancel(futures)
            raise LostTaskError(f"a task was lost with its worker more often than the scheduler allows "
                                f"(allowed-failures; retries={self.retries}): {e}") from e
        except BaseException:
            self._client.cancel(futures)
            raise

    def _close(self) -> None:
        client, self._client = getattr(self, "_client", None), None
        if client is not None:
            client.close()
        cluster, self._cluster = self._cluster, None
        if cluster is not None:
            cluster.close()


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
            raise ValueError("workers sizes the LocalCluster started for the run; with scheduler= the cluster's own "
                             f"workers are used, so pass workers=None (got {workers})")  # fmt: skip
    if backend == "inprocess":
        if workers not in (None, 1):
            raise ValueError(f"the 'inprocess' backend runs one task at a time: workers must be 1 or None, "
                             f"got {workers}")
        return InProcessExecutor(n_threads=n_threads)
    threads = 1 if n_threads is None else n_threads
    if backend == "processes":
        return ProcessExecutor(workers or default_workers(), n_threads=threads, retries=retries,
                               start_method=start_method)  # fmt: skip
    if scheduler is not None:
        return DaskExecutor(scheduler=scheduler, n_threads=threads, retries=retries)
    return DaskExecutor(workers=workers or default_workers(), n_threads=threads, retries=retries)


# ---------------------------------------------------------------------------------------------------- cached tasks
Produce = Callable[[Any, Path], "Mapping[str, Any] | None"]


@dataclass(frozen=True)
class CachedTask:
    """``produce(config, out_dir)`` run as the ``dbsope.cache`` artifact ``(kind, config)`` in ``data_dir``.

    ``produce`` (a top-level function) writes the artifact's files into the empty staging directory it is given
    and may return JSON-able stats. Calling the task loads the stored artifact when it exists and verifies;
    otherwise (absent, or ``fresh``) it computes and stores it atomically. A stored artifact that does not verify
    is an error naming the file (``dbsope.cache.ArtifactChecksumError``/``CacheError``), never recomputed.
    """

    kind: str
    config: Any
    produce: Produce
    data_dir: str
    fresh: bool = False
    code_version: str | None = None

    def __call__(self) -> "ArtifactRef":
        return run_cached(self)


@dataclass(frozen=True)
class ArtifactRef:
    """Where a task's artifact is stored; ``computed`` is False when a stored one was loaded instead."""

    kind: str
    key: str
    computed: bool

    def load(self, data_dir: str | os.PathLike[str] | None = None) -> cache.Artifact:
        """The artifact, every file re-hashed against its ``meta.json``."""
        return cache.Cache(data_dir).load_key(self.kind, self.key)


def run_cached(task: CachedTask) -> ArtifactRef:
    """Run one ``CachedTask`` (in a worker): load its artifact if stored and valid, else compute and store it."""
    store = cache.Cache(task.data_dir)
    computed: list[bool] = []

    def compute(out: Path) -> Mapping[str, Any] | None:
        computed.append(True)
        return task.produce(task.config, out)

    art = store.get_or_compute(task.kind, task.config, compute, fresh=task.fresh, code_version=task.code_version)
    return ArtifactRef(art.kind, art.key, bool(computed))


def map_cached(
    executor: Executor,
    kind: str,
    produce: Produce,
    configs: Iterable[Any],
    *,
    fresh: bool = False,
    data_dir: str | os.PathLike[str] | None = None,
    code_version: str | None = None,
    desc: str | None = None,
    cost: Sequence[float] | None = None,
    unit: str = "task",
) -> list[cache.Artifact]:
    """The artifacts ``(kind, config)`` for every config, in order: stored ones are loaded and verified here,
    the missing ones computed on ``executor`` (one task each) and stored atomically (see ``CachedTask``). A stored
    artifact that fails verification raises (naming the file) before anything is computed; delete it or pass
    ``fresh`` to replace it.

    Re-running after an interruption computes only what is missing. ``fresh`` recomputes every artifact.
    ``cost``/``unit``: the progress weights of the configs (``Executor.map``).
    """
    root = str(paths.data_dir(data_dir))
    store = cache.Cache(root)
    configs = list(configs)
    found: dict[int, cache.Artifact] = {}
    if not fresh:
        for i, cfg in enumerate(configs):
            with contextlib.suppress(cache.CacheMiss):
                found[i] = store.load(kind, cfg, code_version)
    todo: dict[str, list[int]] = {}  # one task per key, even if a config repeats
    for i in range(len(configs)):
        if i not in found:
            todo.setdefault(store.key(kind, configs[i], code_version), []).append(i)
    tasks = [CachedTask(kind, configs[idx[0]], produce, root, fresh, code_version) for idx in todo.values()]
    refs = executor.map(run_cached, tasks, desc=desc or kind, cost=None if cost is None else
                        [float(cost[idx[0]]) for idx in todo.values()], unit=unit)  # fmt: skip
    for idx, ref in zip(todo.values(), refs):
        art = ref.load(root)
        found.update({i: art for i in idx})
    return [found[i] for i in range(len(configs))]
