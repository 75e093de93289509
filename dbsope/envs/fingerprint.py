"""Simulator versions of simulated artifacts (``dbsope.versions``) and the source digest that guards them."""

from __future__ import annotations

import hashlib

from dbsope import paths, versions


def simulator_fingerprint(simulator: str) -> str:
    """The version of ``simulator`` ("bgm" or "synthetic"), as recorded in ``dbsope.versions.SIMULATOR``."""
    versions.simulated(simulator)  # validates the name
    return versions.SIMULATOR[simulator]


def simulator_sources_digest(simulator: str) -> str:
    """sha256 over the sources that determine simulated biomarkers and rewards: the simulator's own and the
    biomarker/state/reward code (``versions.SIMULATOR_SOURCES``, ``versions.STATE_SOURCES``)."""
    versions.simulated(simulator)
    pkg = paths.repo_root() / "dbsope"
    h = hashlib.sha256()
    for name in (*versions.SIMULATOR_SOURCES[simulator], *versions.STATE_SOURCES):
        h.update(name.encode() + b"\0" + (pkg / name).read_bytes())
    return h.hexdigest()


def simulated_code_version(simulator: str, precision: str = "float64") -> str:
    """The ``dbsope.cache`` code version of an artifact simulated with ``simulator`` at ``precision``
    (``dbsope.versions.simulated``: float32 artifacts carry ``versions.FLOAT32``)."""
    return versions.simulated(simulator, precision)
