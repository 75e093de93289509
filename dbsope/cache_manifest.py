"""The ``data/MANIFEST.json`` side of ``dbsope.cache``: an artifact's MANIFEST entry, the artifact directories of a
data directory, and ``verify``'s full check of a data directory against its MANIFEST (architecture.md §Data flow).

A MANIFEST entry of ``<kind>/<key>`` is ``{"code_version": ..., "files": {"<kind>/<key>/<name>": {"sha256": ...,
"size": ...}}}`` listing every file of the artifact, ``meta.json`` included. ``dbsope.cache.Cache`` writes the
entries (under its MANIFEST lock); this module only reads.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from dbsope.cache_checks import (
    MANIFEST_NAME,
    META_NAME,
    REBUILD_HINT,
    CacheError,
    ManifestError,
    artifact_problems,
    layout_problems,
    parse_manifest,
    parse_meta,
)
from dbsope.io import sha256_file


def file_info(path: Path) -> dict[str, Any]:
    """The ``{"sha256", "size"}`` record of one file."""
    return {"sha256": sha256_file(path), "size": path.stat().st_size}


def manifest_entry(root: Path, kind: str, key: str, meta: Mapping[str, Any]) -> dict[str, Any]:
    """The MANIFEST entry of the artifact ``root/<kind>/<key>/`` whose parsed ``meta.json`` is ``meta``: its code
    version, its files' records from the meta, and ``meta.json`` itself hashed from disk."""
    entry = {
        "code_version": meta["code_version"],
        "files": {f"{kind}/{key}/{name}": info for name, info in meta["files"].items()},
    }
    entry["files"][f"{kind}/{key}/{META_NAME}"] = file_info(root / kind / key / META_NAME)
    return entry


def stored_artifacts(root: Path) -> list[tuple[str, str]]:
    """(kind, key) of every artifact directory under ``root`` (one with a meta.json entry, valid or not), sorted;
    directories starting with "." and symlinks are not artifacts."""
    if not root.is_dir():
        return []
    return sorted(
        (kind.name, d.name)
        for kind in root.iterdir()
        if kind.is_dir() and not kind.is_symlink() and not kind.name.startswith(".")
        for d in kind.iterdir()
        if d.is_dir() and not d.is_symlink() and ((d / META_NAME).exists() or (d / META_NAME).is_symlink())
    )


def data_dir_problems(root: Path) -> list[str]:
    """Every problem of the data directory ``root``, each naming its path: the layout (stray files, symlinks), each
    artifact's files, sizes, sha256 and key against its meta, and the MANIFEST against the artifacts on disk and the
    files' current hashes. Never raises on malformed content."""
    if not root.exists():
        return [f"{root}: the data directory does not exist"]
    if not root.is_dir():
        return [f"{root}: the data directory is not a directory"]
    problems = layout_problems(root)
    stored = stored_artifacts(root)
    metas: dict[str, dict[str, Any]] = {}
    for kind, key in stored:
        directory = root / kind / key
        try:
            meta = parse_meta(directory)
        except CacheError as e:
            problems.append(str(e))
            continue
        problems.extend(artifact_problems(directory, meta, kind, key))
        metas[f"{kind}/{key}"] = meta
    try:
        listed = parse_manifest(root / MANIFEST_NAME)["artifacts"]
    except ManifestError as e:
        return problems + [str(e)]
    on_disk = {f"{kind}/{key}" for kind, key in stored}
    problems.extend(f"MANIFEST lists {name}, which is not in {root}" for name in sorted(set(listed) - on_disk))
    problems.extend(f"{root / name} is not in the MANIFEST; {REBUILD_HINT}" for name in sorted(on_disk - set(listed)))
    for name in sorted(set(metas) & set(listed)):
        expected = {f"{name}/{n}" for n in metas[name]["files"]} | {f"{name}/{META_NAME}"}
        problems.extend(
            f"{root / rel}: in the artifact but not in its MANIFEST entry"
            for rel in sorted(expected - set(listed[name]["files"]))
        )
        for rel, info in sorted(listed[name]["files"].items()):
            path = root / rel
            if path.is_symlink() or not path.is_file():
                problems.append(f"MANIFEST lists {rel}, which does not exist as a regular file")
            elif sha256_file(path) != info["sha256"]:
                problems.append(f"{path}: sha256 does not match the MANIFEST")
    return problems
