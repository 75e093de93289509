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
one is computed into a staging directory and renamed into place atomically under the key's file lock, so a retried
task, or two workers racing on one key, leave exactly one artifact, and an interrupted run resumes from the
artifacts already saved. On a cluster the data directory must be on a file system every worker shares.

Modules: ``executor`` (the interface, the worker-side ``run_task``, the in-process backend), ``processes``,
``dask_cluster``, ``backends`` (``make_executor``) and ``cached`` (``map_cached``).

A worked example, rolling out an open-loop policy in chunks of episodes on any backend, is
``dbsope.experiments.parallel_rollout``; this module imports nothing from the agents, environments, estimators or
experiments.
"""

from dbsope.parallel.backends import BACKENDS, Backend, default_workers, make_executor
from dbsope.parallel.cached import ArtifactRef, CachedTask, Produce, map_cached, run_cached
from dbsope.parallel.dask_cluster import LOCAL_HOST, DaskExecutor
from dbsope.parallel.executor import (
    THREAD_ENV_VARS,
    Executor,
    InProcessExecutor,
    LostTaskError,
    TaskCall,
    run_task,
    thread_env,
)
from dbsope.parallel.processes import START_METHODS, ProcessExecutor

__all__ = [
    "BACKENDS",
    "LOCAL_HOST",
    "START_METHODS",
    "THREAD_ENV_VARS",
    "ArtifactRef",
    "Backend",
    "CachedTask",
    "DaskExecutor",
    "Executor",
    "InProcessExecutor",
    "LostTaskError",
    "ProcessExecutor",
    "Produce",
    "TaskCall",
    "default_workers",
    "make_executor",
    "map_cached",
    "run_cached",
    "run_task",
    "thread_env",
]
