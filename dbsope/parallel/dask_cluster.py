"""The ``"dask"`` backend: a ``distributed.Client`` on a scheduler address, or on a ``LocalCluster`` started for the
run. ``dask``/``distributed`` are imported only when such an executor is made."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

from dbsope.parallel.executor import Executor, LostTaskError, Progress, TaskCall, check_picklable, thread_env

T = TypeVar("T")
R = TypeVar("R")

LOCAL_HOST = "127.0.0.1"
"""The interface a ``LocalCluster`` listens on (scheduler, its HTTP routes, workers, nannies) unless ``host`` is
given: nothing is served beyond this machine."""


class DaskExecutor(Executor):
    """A ``distributed.Client`` on ``scheduler``, or on a ``LocalCluster`` (``workers`` processes × 1 thread)
    started here, listening on ``host`` only (default 127.0.0.1), and closed by ``close``."""

    backend = "dask"

    def __init__(
        self,
        workers: int | None = None,
        scheduler: str | None = None,
        n_threads: int | None = 1,
        retries: int = 2,
        connect_timeout_s: float | None = None,
        host: str = LOCAL_HOST,
    ) -> None:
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
                self._cluster = LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,
                    processes=True,
                    host=host,
                    dashboard_address=None,
                    worker_dashboard_address=None,
                    scheduler_kwargs={"dashboard_address": f"{host}:0"},
                    env=thread_env(n_threads),
                )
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

    def _map(self, fn: Callable[[T], R], tasks: list[T], bar: Progress) -> list[R]:
        from distributed import KilledWorker, as_completed

        check_picklable(fn, tasks)
        futures = [
            self._client.submit(TaskCall(fn, task, self.env), pure=False, retries=self.retries) for task in tasks
        ]
        index = {fut.key: i for i, fut in enumerate(futures)}
        try:
            for fut in as_completed(futures):
                if fut.status == "error":
                    fut.result()  # raises the task's exception (or KilledWorker)
                bar.done(index[fut.key])
            return self._client.gather(futures)
        except KilledWorker as e:
            self._client.cancel(futures)
            raise LostTaskError(
                f"a task was lost with its worker more often than the scheduler allows "
                f"(allowed-failures; retries={self.retries}): {e}"
            ) from e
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
