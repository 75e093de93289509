"""Source fingerprints that version simulated artifacts: a changed simulator or biomarker is a new cache entry."""

from __future__ import annotations

import hashlib

from dbsope import __version__, paths

SIMULATOR_SOURCES: tuple[str, ...] = (
    "bgm/params.py", "bgm/stimulus.py", "bgm/batch.py", "bgm/kernel.py", "bgm/kernel.c", "bgm/reference.py",
)  # fmt: skip
STATE_SOURCES: tuple[str, ...] = ("bgm/biomarkers.py", "envs/state.py")


def simulator_fingerprint(simulator: str) -> str:
    """sha256 over the sources that determine simulated biomarkers: the simulator ("bgm" or "synthetic") and the
    biomarker/state code."""
    pkg = paths.repo_root() / "dbsope"
    names = ("envs/synthetic.py",) if simulator == "synthetic" else SIMULATOR_SOURCES
    h = hashlib.sha256()
    for name in (*names, *STATE_SOURCES):
        f = pkg / name
        if f.is_file():
            h.update(name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def simulated_code_version(simulator: str) -> str:
    """The ``dbsope.cache`` code version of an artifact simulated with ``simulator``: package version + fingerprint."""
    return f"{__version__}+sim.{simulator_fingerprint(simulator)[:16]}"
