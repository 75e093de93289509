"""Content-addressed artifact cache in ``data/`` with a sha256 MANIFEST (architecture.md §Data flow).

An artifact is a directory ``data/<kind>/<key>/`` of files plus ``meta.json``. Its key is
``dbsope.config.config_hash(config, code_version, kind)``: the sha256 of the canonical JSON of the artifact kind,
the full config and the code version. ``meta.json`` records the kind, key, config, code version, every file's sha256
and size, the creation time and the producer's stats (``wall_s`` is always measured). ``data/MANIFEST.json`` lists
every artifact file with its sha256 and size, deterministically (sorted keys, no timestamps)::

    from dbsope import cache

    def simulate(out: Path) -> dict:                       # writes its files into a private staging directory
        cache.save_arrays(out / "traces.npz", {"t_ms": t_ms, "v_mV": v_mV})
        return {"n_spikes": 123}                           # optional producer stats, JSON-able

    art = cache.get_or_compute("bgm_traces", cfg, simulate)   # cfg: a config dataclass or a mapping
    arrays = art.arrays("traces.npz")                        # verified against meta.json, never unpickled

The code version defaults to ``dbsope.versions.BASE``. A stage whose output depends on more passes its own literal
from ``dbsope.versions`` (e.g. ``versions.simulated("bgm")``), bumped when its output changes, so old artifacts are
never reused by mistake.

Guarantees:

- Atomic: ``compute`` writes into ``data/.tmp/``; only a complete, fsynced directory is renamed into place, so an
  exception or an interruption leaves no partial artifact (a killed process leaves at most a stale ``data/.tmp/``
  entry, which ``clean_tmp`` removes).
- Concurrent: several processes (Dask workers) may compute artifacts at once. Each key has a file lock (``fcntl``)
  so the same artifact is computed once and the others wait and load it; MANIFEST updates happen under one lock,
  so no entry is lost.
- Verified: ``load`` re-hashes every file and raises ``ArtifactChecksumError`` (a ``dbsope.io.ChecksumError``)
  naming the file on a mismatch, and ``CacheError`` naming it when the artifact, its ``meta.json`` or its MANIFEST
  entry is malformed or missing; a corrupted artifact is never recomputed or skipped silently. ``verify``
  re-checks every artifact, its key, the MANIFEST and the layout of ``data/`` (stray files, symlinks).
- Healing: an install killed between its rename and its MANIFEST record leaves a mark in ``data/.tmp/pending``;
  the next hit records the artifact. ``rebuild_manifest`` (``dbsope cache rebuild-manifest``) rewrites the
  MANIFEST from the artifacts that verify.
- No pickles: arrays are deterministic ``.npz`` (``dbsope.io.npz_bytes``), read with ``allow_pickle=False``.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from dbsope import paths
from dbsope.cache_artifact import FORMAT_VERSION, Artifact, fsync_dir, seal
from dbsope.cache_artifact import save_arrays as save_arrays
from dbsope.cache_artifact import save_json as save_json
from dbsope.cache_checks import (
    MANIFEST_NAME,
    META_NAME,
    REBUILD_HINT,
    CacheError,
    ManifestError,  # noqa: F401  (re-exported)
    artifact_problems,
    parse_manifest,
    parse_meta,
)
from dbsope.cache_manifest import data_dir_problems, manifest_entry, stored_artifacts
from dbsope.config import canonical_json, config_hash, to_dict
from dbsope.io import (
    ChecksumError,
    atomic_write_json,
)

TMP_NAME = ".tmp"
PENDING_NAME = "pending"
_KIND = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")

Compute = Callable[[Path], "Mapping[str, Any] | None"]


class CacheMiss(KeyError):
    """No artifact of this kind and config is stored."""


CACHED_ONLY_ENV = "DBSOPE_CACHED_ONLY"
"""With ``DBSOPE_CACHED_ONLY=1``, ``get_or_compute`` never computes: a missing artifact raises ``ArtifactMissing``
(``dbsope figures --cached-only`` sets it, so ``make figures`` never starts hours of simulation)."""


class ArtifactMissing(CacheError):
    """Cached-only mode: the artifact is not stored, and computing it was not allowed."""


def cached_only() -> bool:
    return os.environ.get(CACHED_ONLY_ENV, "") not in ("", "0")


class ArtifactChecksumError(ChecksumError, CacheError):
    """A stored artifact file's sha256 does not match its ``meta.json`` (caught by both parents' handlers)."""


def default_code_version() -> str:
    """The default code version of an artifact: ``dbsope.versions.BASE``."""
    from dbsope import versions

    return versions.BASE


class Cache:
    """The artifact store rooted at ``root`` (default ``dbsope.paths.data_dir()``)."""

    def __init__(self, root: str | os.PathLike[str] | None = None) -> None:
        self.root = paths.data_dir(root)

    # ------------------------------------------------------------------ keys and places
    def key(self, kind: str, config: Any, code_version: str | None = None) -> str:
        _check_kind(kind)
        return config_hash(config, _version(code_version), kind=kind)

    def artifact_dir(self, kind: str, key: str) -> Path:
        return self.root / kind / key

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST_NAME

    @property
    def tmp_dir(self) -> Path:
        return self.root / TMP_NAME

    def exists(self, kind: str, config: Any, code_version: str | None = None) -> bool:
        return (self.artifact_dir(kind, self.key(kind, config, code_version)) / META_NAME).is_file()

    # ------------------------------------------------------------------ read
    def load(self, kind: str, config: Any, code_version: str | None = None) -> Artifact:
        """The stored artifact, every file re-hashed (``CacheMiss`` if absent, ``ArtifactChecksumError`` on a
        mismatch, ``CacheError`` if it is malformed or missing from the MANIFEST)."""
        key = self.key(kind, config, code_version)
        if not (self.artifact_dir(kind, key) / META_NAME).is_file():
            raise CacheMiss(
                f"no {kind!r} artifact with key {key[:12]}… in {self.root} (compute it with "
                "get_or_compute, or run with fresh=True)"
            )
        return self._hit(kind, key, locked=False)

    def load_key(self, kind: str, key: str) -> Artifact:
        """The artifact stored under ``data/<kind>/<key>/``, verified against its meta (not the MANIFEST)."""
        directory = self.artifact_dir(kind, key)
        meta = parse_meta(directory)
        problems = artifact_problems(directory, meta, kind, key)
        if problems:
            checksum = [p for p in problems if "sha256" in p]
            hint = f" (delete {directory} or recompute it with fresh=True)"
            raise (ArtifactChecksumError if checksum else CacheError)("; ".join(problems) + hint)
        return Artifact(kind, key, directory, meta)

    def manifest(self) -> dict[str, Any]:
        """The parsed MANIFEST (an empty one if none exists yet); ``ManifestError`` naming it if malformed."""
        return parse_manifest(self.manifest_path)

    def _hit(self, kind: str, key: str, locked: bool) -> Artifact:
        """The verified artifact, checked against its MANIFEST entry. An unlisted artifact whose install was
        interrupted (a pending mark in ``data/.tmp/pending``) is healed: recorded under its key lock (``locked``:
        the caller holds it; else taken if free). Any other mismatch with the MANIFEST is a ``CacheError``."""
        art = self.load_key(kind, key)
        name = f"{kind}/{key}"
        listed = self.manifest()["artifacts"].get(name)
        expected = self._entry(kind, key, art.meta)
        if listed == expected:
            return art
        pending = self._pending(kind, key)
        if listed is None and pending.exists():
            with contextlib.ExitStack() as stack:
                if locked or stack.enter_context(self._lock(f"{kind}-{key}", blocking=False)):
                    self._record(kind, key, art.meta)
            return art
        why = "is not in" if listed is None else "does not match its entry in"
        raise CacheError(
            f"{art.path} {why} {self.manifest_path} (the MANIFEST was edited or data/ copied in); {REBUILD_HINT}"
        )

    # ------------------------------------------------------------------ write
    def get_or_compute(
        self, kind: str, config: Any, compute: Compute, fresh: bool = False, code_version: str | None = None
    ) -> Artifact:
        """The stored artifact, or ``compute(staging_dir)`` stored atomically and returned (``fresh``: always compute).

        ``compute`` writes the artifact's files into the empty directory it is given and may return a mapping of
        producer stats; an exception inside it leaves nothing behind. Concurrent callers for the same key wait for
        the first one and load its result. A malformed MANIFEST fails here, before anything is computed.
        """
        version = _version(code_version)
        key = self.key(kind, config, version)
        canonical_config = to_dict(config)
        with self._lock(f"{kind}-{key}"):
            final = self.artifact_dir(kind, key)
            if not fresh and (final / META_NAME).is_file():
                return self._hit(kind, key, locked=True)
            if cached_only():
                raise ArtifactMissing(
                    f"artifact {kind}/{key} is not in {self.root} and {CACHED_ONLY_ENV} forbids computing it; "
                    "produce it with `dbsope reproduce` or run without --cached-only "
                    f"(config {canonical_json(canonical_config)})"
                )
            self.manifest()
            self.clean_tmp()
            self.tmp_dir.mkdir(parents=True, exist_ok=True)
            staging = Path(tempfile.mkdtemp(prefix=f"{kind}-{key}-", dir=self.tmp_dir))
            pending = self._pending(kind, key)
            try:
                t0 = time.perf_counter()
                stats = dict(compute(staging) or {})
                stats["wall_s"] = round(time.perf_counter() - t0, 6)
                meta = seal(staging, kind, key, canonical_config, version, stats)
                self.manifest()
                final.parent.mkdir(parents=True, exist_ok=True)
                pending.parent.mkdir(parents=True, exist_ok=True)
                pending.touch()
                if final.exists():
                    trash = Path(tempfile.mkdtemp(prefix=f"{kind}-{key}-old", dir=self.tmp_dir))
                    os.replace(final, trash / "old")
                    shutil.rmtree(trash)
                os.replace(staging, final)
                fsync_dir(final.parent)
            except BaseException:
                shutil.rmtree(staging, ignore_errors=True)
                if not final.exists():
                    pending.unlink(missing_ok=True)
                raise
            self._record(kind, key, meta)
            return Artifact(kind, key, final, meta)

    def _pending(self, kind: str, key: str) -> Path:
        """Marks an install between its rename and its MANIFEST record (removed once recorded)."""
        return self.tmp_dir / PENDING_NAME / f"{kind}-{key}"

    def _entry(self, kind: str, key: str, meta: Mapping[str, Any]) -> dict[str, Any]:
        return manifest_entry(self.root, kind, key, meta)

    def _record(self, kind: str, key: str, meta: Mapping[str, Any]) -> None:
        entry = self._entry(kind, key, meta)
        with self._lock("MANIFEST"):
            manifest = self.manifest()
            manifest["artifacts"][f"{kind}/{key}"] = entry
            atomic_write_json(self.manifest_path, manifest)
        self._pending(kind, key).unlink(missing_ok=True)

    def rebuild_manifest(self) -> dict[str, Any]:
        """Rewrite the MANIFEST from the artifact directories that verify (after copying data/ around)."""
        return self.rebuild_manifest_report()[0]

    def rebuild_manifest_report(self) -> tuple[dict[str, Any], list[str]]:
        """``rebuild_manifest`` and the problems of the artifacts it left out (those that do not verify)."""
        with self._lock("MANIFEST"):
            artifacts: dict[str, Any] = {}
            problems: list[str] = []
            for kind, key in self._stored():
                try:
                    art = self.load_key(kind, key)
                except CacheError as e:
                    problems.append(f"left out {kind}/{key}: {e}")
                    continue
                artifacts[f"{kind}/{key}"] = self._entry(kind, key, art.meta)
            manifest = {"format": FORMAT_VERSION, "artifacts": artifacts}
            atomic_write_json(self.manifest_path, manifest)
        for kind, key in self._stored():
            if f"{kind}/{key}" in artifacts:
                self._pending(kind, key).unlink(missing_ok=True)
        return manifest, problems

    def clean_tmp(self) -> list[Path]:
        """Remove staging directories left by killed processes (those whose key lock nobody holds); returns them."""
        removed = []
        if self.tmp_dir.is_dir():
            for entry in sorted(self.tmp_dir.iterdir()):
                if entry.name in ("locks", PENDING_NAME) or not entry.is_dir() or entry.is_symlink():
                    continue
                with self._lock(entry.name.rsplit("-", 1)[0], blocking=False) as acquired:
                    if acquired:
                        shutil.rmtree(entry, ignore_errors=True)
                        removed.append(entry)
        return removed

    # ------------------------------------------------------------------ check
    def verify(self) -> list[str]:
        """Re-check every artifact (files, sizes, sha256, key), the MANIFEST and the data directory's layout;
        returns the problems found, each naming its path (never raises on malformed content)."""
        return data_dir_problems(self.root)

    def _stored(self) -> list[tuple[str, str]]:
        """(kind, key) of every artifact directory (one with a meta.json entry, valid or not)."""
        return stored_artifacts(self.root)

    @contextlib.contextmanager
    def lock(self, name: str) -> Iterator[None]:
        """Hold the exclusive lock ``name`` of this data directory (e.g. a training run's key), blocking."""
        with self._lock(f"user-{name}"):
            yield

    @contextlib.contextmanager
    def _lock(self, name: str, blocking: bool = True) -> Iterator[bool]:
        """Hold the exclusive ``fcntl`` lock ``data/.tmp/locks/<name>.lock``; yields False if ``blocking`` is
        False and another process holds it. The kernel releases it when a holder dies."""
        lock_dir = self.tmp_dir / "locks"
        lock_dir.mkdir(parents=True, exist_ok=True)
        with open(lock_dir / f"{name}.lock", "a") as handle:
            try:
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
            except BlockingIOError:
                yield False
                return
            try:
                yield True
            finally:
                fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


# ---------------------------------------------------------------------------------------------------- shortcuts
def get_or_compute(
    kind: str,
    config: Any,
    compute: Compute,
    fresh: bool = False,
    data_dir: str | os.PathLike[str] | None = None,
    code_version: str | None = None,
) -> Artifact:
    """``Cache(data_dir).get_or_compute(...)``: the notebooks' entry point (``data_dir`` "" means the default)."""
    return Cache(data_dir).get_or_compute(kind, config, compute, fresh=fresh, code_version=code_version)


def load(
    kind: str, config: Any, data_dir: str | os.PathLike[str] | None = None, code_version: str | None = None
) -> Artifact:
    return Cache(data_dir).load(kind, config, code_version)


def verify(data_dir: str | os.PathLike[str] | None = None) -> list[str]:
    return Cache(data_dir).verify()


# ---------------------------------------------------------------------------------------------------- internals
def _version(code_version: str | None) -> str:
    return default_code_version() if code_version is None else code_version


def _check_kind(kind: str) -> None:
    if not isinstance(kind, str) or not _KIND.match(kind):
        raise ValueError(f"artifact kind must be letters, digits, '_', '.', '-' (no '/'), got {kind!r}")
