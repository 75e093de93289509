"""Cache-aware tasks: each task a ``dbsope.cache`` artifact ``(kind, config)``, loaded when stored, otherwise
computed on an executor and stored atomically (no duplicated or lost results; an interrupted run resumes)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dbsope import cache, paths
from dbsope.parallel.executor import Executor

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

    def __call__(self) -> ArtifactRef:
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
    refs = executor.map(
        run_cached,
        tasks,
        desc=desc or kind,
        cost=None if cost is None else [float(cost[idx[0]]) for idx in todo.values()],
        unit=unit,
    )
    for idx, ref in zip(todo.values(), refs, strict=True):
        art = ref.load(root)
        found.update({i: art for i in idx})
    return [found[i] for i in range(len(configs))]
