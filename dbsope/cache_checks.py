"""Structural checks behind ``dbsope.cache``: a malformed ``MANIFEST.json`` or ``meta.json``, a corrupted artifact
file and anything in ``data/`` that is not an artifact are reported as problems naming the path, never as a
traceback (issue 18).

``parse_manifest``/``parse_meta`` return the parsed JSON or raise ``CacheError`` naming the file and what is wrong;
``artifact_problems`` re-hashes an artifact against its meta; ``layout_problems`` lists stray files, stray
directories and symlinks under the data directory.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from dbsope.config import config_hash
from dbsope.io import sha256_file

META_NAME = "meta.json"
MANIFEST_NAME = "MANIFEST.json"
SIDECAR_DIRS: tuple[str, ...] = ("rl_learner",)
"""Top-level directories of ``data/`` that hold resumable state, not artifacts (``dbsope.agents.training``);
names starting with "." (``.tmp``, ``.resume``) are private too."""
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
REBUILD_HINT = "run `dbsope cache rebuild-manifest` to rebuild it from the artifacts that verify"


class CacheError(RuntimeError):
    """An artifact is malformed (missing meta, missing or extra files, wrong key)."""


class ManifestError(CacheError):
    """``data/MANIFEST.json`` is unreadable or does not have the MANIFEST's structure."""


def _file_table_problem(files: Any) -> str | None:
    """Why ``files`` is not a mapping name → {"sha256": hex, "size": int >= 0} (None if it is one)."""
    if not isinstance(files, dict):
        return f"'files' must be a mapping of file name to {{sha256, size}}, got {type(files).__name__}"
    for name, info in files.items():
        if not isinstance(info, dict) or not isinstance(info.get("sha256"), str) or not _SHA256.match(info["sha256"]):
            return f"file {name!r} needs a 64-hex-digit 'sha256', got {info!r}"
        size = info.get("size")
        if isinstance(size, bool) or not isinstance(size, int) or size < 0:
            return f"file {name!r} needs an integer 'size' >= 0, got {size!r}"
        parts = Path(name).parts
        if not name or Path(name).is_absolute() or ".." in parts:
            return f"file name {name!r} must be a relative path inside the artifact"
    return None


def parse_manifest(path: Path) -> dict[str, Any]:
    """The parsed MANIFEST at ``path`` (an empty one if absent), or ``ManifestError`` naming what is malformed."""
    if not path.exists() and not path.is_symlink():
        return {"format": 1, "artifacts": {}}
    if path.is_symlink() or not path.is_file():
        raise ManifestError(f"{path}: must be a regular file; {REBUILD_HINT}")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ManifestError(f"{path}: not valid JSON ({e}); {REBUILD_HINT}") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("artifacts"), dict):
        raise ManifestError(
            f"{path}: must be a JSON object with an 'artifacts' mapping, got "
            f"{type(manifest).__name__} {_head(manifest)}; {REBUILD_HINT}"
        )
    for name, entry in manifest["artifacts"].items():
        problem = (
            f"entry must be an object with 'code_version' and 'files', got {type(entry).__name__}"
            if not isinstance(entry, dict)
            else _file_table_problem(entry.get("files"))
        )
        if problem is None and not isinstance(entry.get("code_version"), str):
            problem = f"'code_version' must be a string, got {entry.get('code_version')!r}"
        if problem is None and any(not f.startswith(f"{name}/") for f in entry["files"]):
            problem = f"every file must lie under {name}/"
        if problem:
            raise ManifestError(f"{path}: artifact {name!r}: {problem}; {REBUILD_HINT}")
    return manifest


def parse_meta(directory: Path) -> dict[str, Any]:
    """The parsed ``<directory>/meta.json``, or ``CacheError`` naming it and what is malformed."""
    path = directory / META_NAME
    if path.is_symlink():
        raise CacheError(f"{path}: is a symlink; an artifact holds regular files only")
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise CacheError(f"{directory}: no {META_NAME}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CacheError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise CacheError(f"{path}: must be a JSON object, got {type(meta).__name__} {_head(meta)}")
    wanted = {"kind": str, "key": str, "config": dict, "code_version": str, "files": dict}
    missing = [k for k, t in wanted.items() if not isinstance(meta.get(k), t)]
    if missing:
        raise CacheError(f"{path}: needs {', '.join(f'{k!r} ({wanted[k].__name__})' for k in missing)}")
    problem = _file_table_problem(meta["files"])
    if problem:
        raise CacheError(f"{path}: {problem}")
    return meta


def relative_files(directory: Path) -> list[str]:
    """Every non-directory entry under ``directory`` (symlinks included), relative, sorted."""
    return sorted(p.relative_to(directory).as_posix() for p in directory.rglob("*") if p.is_symlink() or not p.is_dir())


def artifact_problems(directory: Path, meta: Mapping[str, Any], kind: str, key: str) -> list[str]:
    """What is wrong with the artifact stored in ``directory`` as ``kind/key`` against its parsed ``meta``."""
    problems = []
    if (meta["kind"], meta["key"]) != (kind, key):
        problems.append(f"{directory}: meta says {meta['kind']}/{meta['key']}, stored as {kind}/{key}")
    else:
        try:
            if config_hash(meta["config"], meta["code_version"], kind=kind) != key:
                problems.append(f"{directory}: key does not match the hash of the recorded config and code version")
        except (TypeError, ValueError) as e:
            problems.append(f"{directory / META_NAME}: the recorded config cannot be hashed ({e})")
    on_disk = set(relative_files(directory)) - {META_NAME}
    recorded = set(meta["files"])
    problems.extend(f"{directory / n}: recorded in meta but missing" for n in sorted(recorded - on_disk))
    problems.extend(f"{directory / n}: present but not recorded in meta" for n in sorted(on_disk - recorded))
    for name in sorted(recorded & on_disk):
        path, info = directory / name, meta["files"][name]
        if path.is_symlink() or not path.is_file():
            problems.append(f"{path}: is a symlink or not a regular file; an artifact holds regular files only")
            continue
        got = sha256_file(path)
        if got != info["sha256"]:
            problems.append(f"{path}: sha256 {got} does not match the recorded {info['sha256']}")
        elif path.stat().st_size != info["size"]:
            problems.append(f"{path}: size does not match the recorded {info['size']}")
    for sub in sorted(p for p in directory.rglob("*") if p.is_dir() and not p.is_symlink()):
        if not any(sub.iterdir()):
            problems.append(f"{sub}: stray empty directory inside the artifact")
    return problems


def layout_problems(root: Path) -> list[str]:
    """Stray files, stray directories and symlinks under ``root`` outside the ``<kind>/<key>/`` artifact layout."""
    problems = []
    for entry in sorted(root.iterdir()):
        if entry.name.startswith(".") or entry.name == MANIFEST_NAME and not entry.is_symlink():
            continue
        if entry.is_symlink():
            problems.append(f"{entry}: is a symlink; data/ holds plain directories and files only")
        elif entry.name in SIDECAR_DIRS and entry.is_dir():
            continue
        elif not entry.is_dir():
            problems.append(f"{entry}: stray file (data/ holds MANIFEST.json and <kind>/<key>/ artifact directories)")
        else:
            for sub in sorted(entry.iterdir()):
                if sub.is_symlink():
                    problems.append(f"{sub}: is a symlink; an artifact directory must be a plain directory")
                elif not sub.is_dir():
                    problems.append(f"{sub}: stray file (a kind directory holds <key>/ artifact directories only)")
                elif not (sub / META_NAME).exists() and not (sub / META_NAME).is_symlink():
                    problems.append(f"{sub}: stray directory (no {META_NAME}, so not an artifact)")
    return problems


def _head(obj: Any) -> str:
    text = json.dumps(obj)
    return text if len(text) <= 40 else text[:37] + "..."
