"""Where dbsope reads and writes: the repository root, ``data/`` (artifact cache), ``figures/`` and ``notebooks/``.

``data/`` and ``figures/`` can be redirected with the environment variables ``DBSOPE_DATA_DIR`` and
``DBSOPE_FIGURES_DIR`` (the tests point them at temporary directories); ``notebooks/`` with
``DBSOPE_NOTEBOOKS_DIR``. When the package is not a source checkout (a wheel in site-packages), the defaults are
under the user cache ``$XDG_CACHE_HOME/dbsope`` (``~/.cache/dbsope``), never inside the installed package. Every
function also takes an explicit override, which wins over the environment::

    from dbsope import paths
    out = paths.figures_dir(figures_dir)   # a notebook's ``figures_dir`` parameter ("" means the default)

Outputs are separated by profile: at any profile but ``"paper"`` the defaults are ``figures/<profile>/`` and
``data/<profile>/`` (ignored by git), so a smoke run never touches the paper's figures, artifacts or MANIFEST::

    figures_dir, data_dir = paths.profile_dirs(profile, figures_dir, data_dir)   # a notebook's first code cell

A run on the opt-in float32 kernel (``dbsope reproduce --precision float32``) writes its figures to the
``float32/`` folder of the profile's figures directory (``figures/float32/``, ``smoke/figures/float32/``;
``precision_figures_dir``), so the float32 replicate never overwrites the float64 figures. Its artifacts share the
data directory: their keys and code versions differ from the float64 ones.
"""

from __future__ import annotations

import os
from pathlib import Path

DATA_DIR_ENV = "DBSOPE_DATA_DIR"
FIGURES_DIR_ENV = "DBSOPE_FIGURES_DIR"
NOTEBOOKS_DIR_ENV = "DBSOPE_NOTEBOOKS_DIR"


def repo_root() -> Path:
    """The directory that holds the ``dbsope`` package: the repository checkout for an editable install."""
    return Path(__file__).resolve().parent.parent


def is_checkout(root: Path | None = None) -> bool:
    """Whether ``root`` (default ``repo_root()``) is a source checkout of dbsope: it holds the project's
    ``pyproject.toml`` (a site-packages directory does not)."""
    project = (root or repo_root()) / "pyproject.toml"
    return project.is_file() and 'name = "dbsope"' in project.read_text(encoding="utf-8", errors="replace")


def user_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/dbsope``, else ``~/.cache/dbsope``: the default home of data and figures when the
    package is installed from a wheel."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    return (Path(base).expanduser() if base else Path.home() / ".cache") / "dbsope"


def default_root(root: Path | None = None) -> Path:
    """Where the default ``data/`` and ``figures/`` live: the checkout, else the user cache."""
    root = root or repo_root()
    return root if is_checkout(root) else user_cache_dir()


PAPER_PROFILE = "paper"


def _choose(override: str | os.PathLike[str] | None, env_var: str, default: str, profile: str | None = None) -> Path:
    if override is not None and str(override) != "":
        return Path(override).expanduser().resolve()
    from_env = os.environ.get(env_var, "")
    if from_env:
        return Path(from_env).expanduser().resolve()
    root = default_root()
    return root / default if profile in (None, PAPER_PROFILE) else root / profile / default


def data_dir(override: str | os.PathLike[str] | None = None, profile: str | None = None) -> Path:
    """The artifact cache: ``override``, else ``$DBSOPE_DATA_DIR``, else ``<root>/data`` (profile None or "paper")
    or ``<root>/<profile>/data`` (e.g. ``smoke/data``, ignored by git); ``<root>`` is ``default_root()``."""
    return _choose(override, DATA_DIR_ENV, "data", profile)


def figures_dir(override: str | os.PathLike[str] | None = None, profile: str | None = None) -> Path:
    """Figure outputs and executed notebooks: ``override``, else ``$DBSOPE_FIGURES_DIR``, else ``<root>/figures``
    (profile None or "paper") or ``<root>/<profile>/figures`` (e.g. ``smoke/figures``, ignored by git)."""
    return _choose(override, FIGURES_DIR_ENV, "figures", profile)


def profile_dirs(
    profile: str, figures: str | os.PathLike[str] | None = None, data: str | os.PathLike[str] | None = None
) -> tuple[str, str]:
    """A notebook's ``(figures_dir, data_dir)`` parameters resolved for ``profile`` (``figures_dir``, ``data_dir``)."""
    return str(figures_dir(figures, profile)), str(data_dir(data, profile))


FLOAT32_FIGURES = "float32"
"""The subfolder of the figures directory that holds the float32 replicate's figures."""


def precision_figures_dir(
    precision: str, override: str | os.PathLike[str] | None = None, profile: str | None = None
) -> Path:
    """Where a run at simulator ``precision`` writes its figures: ``override`` if given, else
    ``figures_dir(None, profile)`` for "float64" and its ``float32/`` subfolder for "float32"."""
    from dbsope.versions import check_precision

    check_precision(precision)
    if override is not None and str(override) != "":
        return figures_dir(override)
    base = figures_dir(None, profile)
    return base / FLOAT32_FIGURES if precision == "float32" else base


def notebooks_dir(override: str | os.PathLike[str] | None = None) -> Path:
    """Source notebooks: ``override``, else ``$DBSOPE_NOTEBOOKS_DIR``, else ``<repo>/notebooks``."""
    return _choose(override, NOTEBOOKS_DIR_ENV, "notebooks")
