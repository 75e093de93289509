"""The ``"processes"`` backend: a ``concurrent.futures.ProcessPoolExecutor`` of local processes started with
``spawn`` or ``forkserver``; a pool broken by a dead worker is replaced and its unfinished tasks resubmitted."""

from __future__ import annotations

import multiprocessing
import os
import warnings
from collections.abc import Callable, Mapping
from concurrent.futures import FIRST_EXCEPTION, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import TypeVar

from dbsope.parallel.executor import Executor, LostTaskError, Progress, check_picklable, run_task

T = TypeVar("T")
R = TypeVar("R")

START_METHODS: tuple[str, ...] = ("spawn", "forkserver")


def _init_worker(env: Mapping[str, str]) -> None:
    os.environ.update(env)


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
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=multiprocessing.get_context(self.start_method),
                initializer=_init_worker,
                initargs=(self.env,),
            )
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

    def _map(self, fn: Callable[[T], R], tasks: list[T], bar: Progress) -> list[R]:
        check_picklable(fn, tasks)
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
                    raise LostTaskError(
                        f"{len(lost)} task(s) (indices {lost[:10]}) were lost to dead workers "
                        f"{losses} times; retries={self.retries}"
                    )
                warnings.warn(
                    f"a worker died; resubmitting {len(lost)} task(s) to a fresh pool "
                    f"(retry {losses} of {self.retries})",
                    RuntimeWarning,
                    stacklevel=3,
                )
            pending = lost
        return [results[i] for i in range(len(tasks))]

    def _round(
        self, fn: Callable[[T], R], tasks: list[T], pending: list[int], results: dict[int, R], bar: Progress
    ) -> list[int]:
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
