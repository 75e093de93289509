"""The files of one ``dbsope.cache`` artifact: writing them (``save_arrays``, ``save_json``), sealing a computed
staging directory (fsync, sha256 of every file, ``meta.json``), and reading a stored artifact's files verified
against its meta (``Artifact``). No pickles: arrays are deterministic ``.npz`` read with ``allow_pickle=False``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from dbsope.cache_checks import META_NAME, CacheError, relative_files
from dbsope.cache_manifest import file_info
from dbsope.io import (
    _UMASK,
    atomic_write_bytes,
    atomic_write_json,
    dumps_json,
    load_npz_bytes,
    npz_bytes,
    read_verified,
)

FORMAT_VERSION = 1
"""The ``format`` field of ``meta.json`` and ``MANIFEST.json``."""
_DIR_MODE = 0o777 & ~_UMASK


def save_arrays(path: str | os.PathLike[str], arrays: Mapping[str, np.ndarray]) -> None:
    """Write plain arrays as a deterministic ``.npz`` (no pickles), atomically."""
    atomic_write_bytes(path, npz_bytes(dict(arrays)))


def save_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write deterministic JSON (sorted keys), atomically."""
    atomic_write_json(path, obj)


@dataclass(frozen=True)
class Artifact:
    """A stored, verified artifact: ``path`` is ``data/<kind>/<key>/``, ``meta`` its parsed ``meta.json``."""

    kind: str
    key: str
    path: Path
    meta: dict[str, Any]

    @property
    def files(self) -> list[str]:
        """Relative names of the artifact's files (without ``meta.json``), sorted."""
        return sorted(self.meta["files"])

    @property
    def config(self) -> dict[str, Any]:
        return self.meta["config"]

    @property
    def stats(self) -> dict[str, Any]:
        return self.meta["stats"]

    def file(self, name: str) -> Path:
        """Path of one of the artifact's files (``KeyError`` naming the files it has otherwise)."""
        if name not in self.meta["files"]:
            raise KeyError(f"artifact {self.kind}/{self.key[:12]} has no file {name!r}; it has {self.files}")
        return self.path / name

    def read_bytes(self, name: str) -> bytes:
        """The bytes of a file, checked against its recorded sha256."""
        return read_verified(self.file(name), self.meta["files"][name]["sha256"])

    def arrays(self, name: str) -> dict[str, np.ndarray]:
        """The arrays of an ``.npz`` file (verified, ``allow_pickle=False``)."""
        return load_npz_bytes(self.read_bytes(name))

    def json(self, name: str) -> Any:
        """The parsed content of a JSON file (verified)."""
        return json.loads(self.read_bytes(name))


def seal(
    staging: Path, kind: str, key: str, config: dict[str, Any], version: str, stats: dict[str, Any]
) -> dict[str, Any]:
    """fsync the computed files, hash them and write ``meta.json``; returns the meta. Directories get the
    permissions ``mkdir`` would give (``mkdtemp`` makes them 0700, the files are 0644 under umask 022)."""
    names = relative_files(staging)
    bad = [n for n in names if (staging / n).is_symlink() or not (staging / n).is_file()]
    if bad:
        raise CacheError(f"compute for {kind!r} wrote non-regular files {bad}; write plain files only")
    if META_NAME in names:
        raise CacheError(f"compute for {kind!r} wrote {META_NAME}, a name the cache reserves")
    if not names:
        raise CacheError(f"compute for {kind!r} wrote no files into {staging}")
    files = {}
    for name in names:
        with open(staging / name, "rb") as f:
            os.fsync(f.fileno())
        files[name] = file_info(staging / name)
    meta = {
        "format": FORMAT_VERSION,
        "kind": kind,
        "key": key,
        "config": config,
        "code_version": version,
        "files": files,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "stats": json.loads(dumps_json(stats)),
    }
    atomic_write_json(staging / META_NAME, meta)
    for directory in [staging, *(p for p in staging.rglob("*") if p.is_dir())]:
        os.chmod(directory, _DIR_MODE)
    fsync_dir(staging)
    return meta


def fsync_dir(directory: Path) -> None:
    """fsync a directory (its entries: a rename into it is durable)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
