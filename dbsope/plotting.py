"""Figure style and deterministic figure files (architecture.md §Conventions, Figures).

Every figure uses ``dbsope/dbsope.mplstyle`` and is written by ``save_figure`` as ``<name>.png``, ``<name>.pdf``
and ``<name>.json`` (the numbers plotted, the config, thresholds, ...), each atomically, with no timestamps or
version strings in the PNG/PDF metadata, so re-running a notebook gives identical bytes where matplotlib allows::

    from dbsope import plotting
    plotting.apply_style()
    fig, ax = plt.subplots()
    ax.plot(t_ms, ei)
    plotting.save_figure(fig, "fig02_neuron_activity", {"config": to_dict(cfg), "t_ms": t_ms, "ei": ei}, figures_dir)

Outside a Jupyter kernel with the inline backend, importing this module selects the non-interactive Agg backend.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

if "inline" not in matplotlib.get_backend().lower():
    matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from dbsope import paths  # noqa: E402
from dbsope.io import atomic_write_bytes, dumps_json  # noqa: E402

STYLE_PATH = Path(__file__).with_name("dbsope.mplstyle")
FIGURE_SUFFIXES: tuple[str, ...] = (".png", ".pdf", ".json")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_RESERVED = ("figure", "code_version")
_PNG_METADATA = {"Software": None}
_PDF_METADATA = {"CreationDate": None, "ModDate": None, "Producer": None, "Creator": None}


def apply_style() -> None:
    """Make the dbsope style the global matplotlib style (call once at the top of a notebook)."""
    plt.style.use(STYLE_PATH)


def jsonable(obj: Any) -> Any:
    """``obj`` as JSON types: arrays and tuples as lists, numpy scalars as Python scalars, dataclasses as dicts."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    raise TypeError(f"cannot write a {type(obj).__name__} into a figure sidecar")


PROFILE_MARK_GID = "dbsope-profile-mark"


def mark_profile(fig: Figure, profile: str) -> None:
    """Stamp "<profile> profile" across the figure (once), so a smoke figure is never mistaken for a paper one."""
    if any(t.get_gid() == PROFILE_MARK_GID for t in fig.texts):
        return
    fig.text(
        0.5,
        0.5,
        f"{profile} profile — not the paper's numbers",
        gid=PROFILE_MARK_GID,
        ha="center",
        va="center",
        rotation=20,
        fontsize=28,
        color="red",
        alpha=0.25,
        zorder=100,
    )


def save_figure(
    fig: Figure, name: str, sidecar: Mapping[str, Any], figures_dir: str | os.PathLike[str] | None = None
) -> dict[str, Path]:
    """Write ``<figures_dir>/<name>.{png,pdf,json}`` atomically; returns ``{"png": ..., "pdf": ..., "json": ...}``.

    ``sidecar`` holds the plotted numbers (arrays allowed) and whatever a reader needs to check them; non-finite
    floats are written as ``null``. ``figures_dir`` "" or None means ``dbsope.paths.figures_dir(profile=...)`` with
    the sidecar's ``profile``: ``figures/`` at "paper", ``smoke/figures/`` at "smoke". A figure whose sidecar names a
    profile other than "paper" carries a visible mark saying so (``mark_profile``).
    """
    from dbsope import __version__

    if not isinstance(name, str) or not _NAME.match(name) or name.endswith(FIGURE_SUFFIXES):
        raise ValueError(f"figure name must be a file stem of letters, digits, '_', '.', '-' (no suffix), got {name!r}")
    clash = [k for k in _RESERVED if k in sidecar]
    if clash:
        raise ValueError(f"sidecar keys {clash} are written by save_figure itself; rename them")
    profile = sidecar.get("profile")
    out_dir = paths.figures_dir(figures_dir, profile if isinstance(profile, str) else None)
    if isinstance(profile, str) and profile != paths.PAPER_PROFILE:
        mark_profile(fig, profile)
    body = dumps_json({"figure": name, "code_version": __version__, **jsonable(sidecar)})
    with matplotlib.rc_context({"svg.hashsalt": "dbsope"}):
        png, pdf = io.BytesIO(), io.BytesIO()
        fig.savefig(png, format="png", metadata=_PNG_METADATA)
        fig.savefig(pdf, format="pdf", metadata=_PDF_METADATA)
    written = {"png": out_dir / f"{name}.png", "pdf": out_dir / f"{name}.pdf", "json": out_dir / f"{name}.json"}
    atomic_write_bytes(written["png"], png.getvalue())
    atomic_write_bytes(written["pdf"], pdf.getvalue())
    atomic_write_bytes(written["json"], body.encode("utf-8"))
    return written
