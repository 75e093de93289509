"""The one papermill runner behind ``make figures``, ``dbsope figures``/``dbsope notebook`` and the notebook tests.

Notebook convention (every ``notebooks/figNN_topic.ipynb``):

1. Cell 1 is markdown: the paper citation (Gao et al., ICCPS 2022) and the figure/panel the notebook reproduces.
2. Cell 2 is the only cell tagged ``parameters``; it holds one annotated literal per line, so
   ``papermill --help-notebook`` documents them. Papermill's parser needs: no ``=`` inside the comment and
   ``Optional[X]`` rather than ``X | None`` (``notebook_parameters`` raises on lines it would silently skip)::

       from typing import Optional
       profile: str = "smoke"  # "smoke" (CI sizes) or "paper" (the paper's sizes)
       figures_dir: str = ""  # default: dbsope.paths.figures_dir()
       data_dir: str = ""  # default: dbsope.paths.data_dir()
       precision: str = "float64"  # simulator arithmetic: "float64" or the opt-in "float32" kernel
       n_brains: Optional[int] = None  # optional per-field override; None means from the profile

   ``precision`` goes into every config that simulates or looks up simulated artifacts (docs/notebooks.md);
   ``dbsope reproduce --precision float32`` passes it, with ``figures_dir`` = ``paths.precision_figures_dir``.

3. The notebook then builds its config with ``dbsope.config.resolve(Cfg, PROFILES, profile, overrides={...})``
   (mistyped values fail loudly), gets its artifacts from ``dbsope.cache`` and writes each figure with
   ``dbsope.plotting.save_figure(fig, name, sidecar, figures_dir)``.
4. The figures it writes are declared in the notebook metadata, ``{"dbsope": {"figures": ["fig02_neuron_activity",
...]}}``;
   without that entry a notebook declares one figure named after itself. The runner checks that each declared
   figure's ``.png``, ``.pdf`` and ``.json`` exist after the run.
5. Source notebooks keep no outputs or execution counts (``strip_outputs``; ``check_source_notebook``).

``run_notebook`` rejects parameters the notebook does not declare (papermill itself only warns), passes
``profile``, ``figures_dir`` and ``data_dir`` ("" for a directory left to the profile's default: ``figures/`` and
``data/`` at "paper", ``smoke/figures/`` and ``smoke/data/`` at "smoke", see ``dbsope.paths``), runs kernel
``python3`` (with the inline matplotlib backend) with papermill's per-cell execution timeout in
the notebook's own directory, and writes the executed notebook to ``<output_dir or figures_dir>/<name>.ipynb`` --
renamed into place only on success; a failed run leaves ``<name>.failed.ipynb`` (with the traceback) instead.
"""

from __future__ import annotations

import ast
import contextlib
import os
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import nbformat

from dbsope import paths
from dbsope.config import PROFILE_NAMES, environ
from dbsope.io import atomic_write_text
from dbsope.plotting import FIGURE_SUFFIXES

REQUIRED_PARAMETERS: tuple[str, ...] = ("profile", "figures_dir", "data_dir")
KERNEL_NAME = "python3"
INLINE_BACKEND = "module://matplotlib_inline.backend_inline"


class NotebookSkipped(RuntimeError):
    """Cached-only run: the notebook needs an artifact that is not in data/ (``dbsope.cache.ArtifactMissing``)."""


class NotebookError(RuntimeError):
    """A notebook failed to run (a cell raised or timed out) or did not write its declared figures."""

    def __init__(self, message: str, executed: Path | None = None) -> None:
        super().__init__(message)
        self.executed = executed


@dataclass(frozen=True)
class NotebookRun:
    """The result of one ``run_notebook`` call."""

    name: str
    source: Path
    executed: Path
    figures: tuple[Path, ...]
    wall_s: float


def list_notebooks(notebooks_dir: str | os.PathLike[str] | None = None) -> list[Path]:
    """The figure notebooks ``<notebooks_dir>/fig*.ipynb``, sorted by name."""
    return sorted(paths.notebooks_dir(notebooks_dir).glob("fig*.ipynb"))


def find_notebook(name_or_path: str | os.PathLike[str], notebooks_dir: str | os.PathLike[str] | None = None) -> Path:
    """A notebook path from a path, a file name or a bare name (``fig02_neuron_activity``) looked up in
    ``notebooks_dir``."""
    candidate = Path(name_or_path)
    if candidate.is_file():
        return candidate.resolve()
    if candidate.parent == Path("."):
        stem = candidate.name.removesuffix(".ipynb")
        in_dir = paths.notebooks_dir(notebooks_dir) / f"{stem}.ipynb"
        if in_dir.is_file():
            return in_dir.resolve()
    known = [p.stem for p in list_notebooks(notebooks_dir)]
    raise FileNotFoundError(
        f"no notebook {str(name_or_path)!r}; notebooks in {paths.notebooks_dir(notebooks_dir)}: {known}"
    )


def check_is_notebook(path: str | os.PathLike[str]) -> None:
    """A ``ValueError`` unless ``path`` is a ``.ipynb`` file nbformat reads as a notebook. The message names the
    file only: it never repeats the file's content (which may be any file the caller can read)."""
    path = Path(path)
    if path.suffix != ".ipynb":
        raise ValueError(f"{path}: not a notebook (the name must end in .ipynb)")
    try:
        nbformat.read(str(path), as_version=4)
    except Exception as e:
        raise ValueError(f"{path}: not a readable Jupyter notebook ({type(e).__name__}; content not shown)") from None


_RUNNING = re.compile(r"^\.(?P<stem>.+)\.(?P<pid>\d+)\.running\.ipynb$")


def remove_stale_running(out_dir: str | os.PathLike[str]) -> list[Path]:
    """Delete the ``.<name>.<pid>.running.ipynb`` files in ``out_dir`` whose process no longer exists (left by a
    killed run); returns them. Files of live processes, this one included, are kept."""
    removed = []
    for path in sorted(Path(out_dir).glob(".*.running.ipynb")):
        match = _RUNNING.match(path.name)
        if match is None or _alive(int(match["pid"])):
            continue
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
            removed.append(path)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def notebook_parameters(path: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """The parameters declared by the notebook's ``parameters`` cell, as papermill.inspect_notebook reads them.

    Raises ``ValueError`` when the cell assigns a name papermill cannot parse (an ``=`` inside a comment, an
    annotation such as ``int | None`` -- write ``Optional[int]``), since papermill would silently skip it.
    """
    import papermill

    found = dict(papermill.inspect_notebook(str(path)))
    nb = nbformat.read(str(path), as_version=4)
    assigned: list[str] = []
    for cell in nb.cells:
        if "parameters" in cell.metadata.get("tags", []):
            for node in ast.parse(cell.source).body:
                targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
                assigned.extend(t.id for t in targets if isinstance(t, ast.Name))
    unparsed = [name for name in assigned if name not in found]
    if unparsed:
        raise ValueError(
            f"{Path(path).name}: papermill cannot parse the parameters {unparsed}; write one "
            "'name: Type = literal  # help' per line, no '=' in the comment, Optional[X] not X | None"
        )
    return found


def declared_figures(path: str | os.PathLike[str]) -> tuple[str, ...]:
    """The figure names a notebook declares in ``metadata.dbsope.figures`` (default: the notebook's own name)."""
    nb = nbformat.read(str(path), as_version=4)
    figures = nb.metadata.get("dbsope", {}).get("figures", [Path(path).stem])
    if not isinstance(figures, list) or not all(isinstance(f, str) and f for f in figures):
        raise ValueError(f"{path}: metadata.dbsope.figures must be a list of figure names, got {figures!r}")
    return tuple(figures)


def figure_files(path: str | os.PathLike[str], figures_dir: str | os.PathLike[str] | None = None) -> list[Path]:
    """The ``.png``, ``.pdf`` and ``.json`` files the notebook at ``path`` declares, under ``figures_dir``."""
    out = paths.figures_dir(figures_dir)
    return [out / f"{name}{suffix}" for name in declared_figures(path) for suffix in FIGURE_SUFFIXES]


def run_notebook(
    name_or_path: str | os.PathLike[str],
    profile: str = "smoke",
    parameters: Mapping[str, Any] | None = None,
    figures_dir: str | os.PathLike[str] | None = None,
    data_dir: str | os.PathLike[str] | None = None,
    output_dir: str | os.PathLike[str] | None = None,
    timeout_s: float | None = None,
    kernel_name: str = KERNEL_NAME,
    log_output: bool = False,
    cached_only: bool = False,
) -> NotebookRun:
    """Execute a notebook with papermill and check its declared figures (see the module docstring).

    ``parameters`` may set any declared parameter except ``profile``/``figures_dir``/``data_dir`` (own arguments).
    ``timeout_s`` limits each cell (papermill ``execution_timeout``; None = no limit). ``cached_only`` forbids the
    notebook to compute missing artifacts (``DBSOPE_CACHED_ONLY``): it raises ``NotebookSkipped`` instead.
    """
    import papermill
    from nbclient.exceptions import CellTimeoutError, DeadKernelError
    from papermill.exceptions import PapermillExecutionError

    from dbsope.cache import CACHED_ONLY_ENV

    source = find_notebook(name_or_path)
    check_is_notebook(source)
    if profile not in PROFILE_NAMES:
        raise ValueError(f"profile must be one of {list(PROFILE_NAMES)}, got {profile!r}")
    if timeout_s is not None and not timeout_s > 0:
        raise ValueError(f"timeout_s must be positive or None, got {timeout_s!r}")
    parameters = dict(parameters or {})
    declared = notebook_parameters(source)
    missing = [p for p in REQUIRED_PARAMETERS if p not in declared]
    if missing:
        raise ValueError(
            f"{source.name}: its parameters cell must declare {list(REQUIRED_PARAMETERS)}; missing {missing}"
        )
    own = [k for k in parameters if k in REQUIRED_PARAMETERS]
    if own:
        raise ValueError(f"pass {own} as run_notebook arguments, not in parameters")
    unknown = sorted(k for k in parameters if k not in declared)
    if unknown:
        allowed = sorted(k for k in declared if k not in REQUIRED_PARAMETERS)
        raise ValueError(
            f"{source.name} has no parameter {', '.join(map(repr, unknown))}; "
            f"allowed: {allowed} (and the run_notebook arguments {list(REQUIRED_PARAMETERS)})"
        )

    figs = paths.figures_dir(figures_dir, profile)
    data = paths.data_dir(data_dir, profile)
    out_dir = Path(output_dir).resolve() if output_dir else figs
    out_dir.mkdir(parents=True, exist_ok=True)
    final = out_dir / f"{source.stem}.ipynb"
    failed = out_dir / f"{source.stem}.failed.ipynb"
    running = out_dir / f".{source.stem}.{os.getpid()}.running.ipynb"
    remove_stale_running(out_dir)
    all_parameters = {
        **parameters,
        "profile": profile,
        "figures_dir": _shown(figures_dir, figs),
        "data_dir": _shown(data_dir, data),
    }
    expected = figure_files(source, figs)
    before = {p: _identity(p) for p in expected}
    t0 = time.perf_counter()
    try:
        env = {
            paths.FIGURES_DIR_ENV: str(figs),
            paths.DATA_DIR_ENV: str(data),
            CACHED_ONLY_ENV: "1" if cached_only else "0",
            "MPLBACKEND": INLINE_BACKEND,
        }  # figures shown in the executed copy even under MPLBACKEND=Agg
        with environ(env):
            papermill.execute_notebook(
                str(source),
                str(running),
                parameters=all_parameters,
                kernel_name=kernel_name,
                progress_bar=False,
                log_output=log_output,
                cwd=str(source.parent),
                execution_timeout=timeout_s,
            )
    except BaseException as e:
        if running.exists():
            os.replace(running, failed)
        if isinstance(e, PapermillExecutionError) and (
            e.ename == "ArtifactMissing" or (cached_only and e.ename == "CacheMiss")
        ):
            with contextlib.suppress(FileNotFoundError):
                failed.unlink()  # nothing failed: the figure was not asked to be computed
            raise NotebookSkipped(f"{source.name}: {e.evalue}") from e
        if isinstance(e, PapermillExecutionError):
            raise NotebookError(
                f"{source.name} failed in cell index {e.cell_index} of the executed notebook with {e.ename}: "
                f"{e.evalue}; "
                f"executed notebook: {failed}",
                failed,
            ) from e
        if isinstance(e, CellTimeoutError):
            raise NotebookError(
                f"{source.name}: a cell ran past timeout_s={timeout_s}; executed notebook: {failed}", failed
            ) from e
        if isinstance(e, DeadKernelError):
            raise NotebookError(f"{source.name}: the kernel died ({e}); executed notebook: {failed}", failed) from e
        raise
    wall_s = time.perf_counter() - t0
    _drop_timings(running, final)
    os.replace(running, final)
    with contextlib.suppress(FileNotFoundError):
        failed.unlink()
    stale = [p.name for p in expected if _identity(p) is None or _identity(p) == before[p]]
    if stale:
        raise NotebookError(
            f"{source.name} ran but did not (re)write its declared figure files {stale} in {figs}", final
        )
    return NotebookRun(source.stem, source, final, tuple(expected), wall_s)


def strip_outputs(path: str | os.PathLike[str]) -> bool:
    """Remove outputs, execution counts, execution metadata and papermill's injected-parameters cell from a
    notebook, in place; True if it changed."""
    nb = nbformat.read(str(path), as_version=4)
    before = nbformat.writes(nb)
    nb.metadata.pop("papermill", None)
    nb.cells = [c for c in nb.cells if "injected-parameters" not in c.metadata.get("tags", [])]
    for cell in nb.cells:
        for key in ("execution", "papermill", "collapsed", "scrolled"):
            cell.metadata.pop(key, None)
        if cell.cell_type == "code":
            cell.outputs = []
            cell.execution_count = None
    after = nbformat.writes(nb)
    if after != before:
        atomic_write_text(path, after)
    return after != before


def check_source_notebook(path: str | os.PathLike[str]) -> list[str]:
    """Problems with a source notebook's hygiene and conventions (an empty list when it is clean)."""
    nb = nbformat.read(str(path), as_version=4)
    problems: list[str] = []
    tagged = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    if len(tagged) != 1:
        problems.append(f"exactly one cell must be tagged 'parameters', found {len(tagged)} (cells {tagged})")
    elif tagged[0] != 1:
        problems.append(f"the parameters cell must be cell 2, it is cell {tagged[0] + 1}")
    injected = [i + 1 for i, c in enumerate(nb.cells) if "injected-parameters" in c.metadata.get("tags", [])]
    if injected:
        problems.append(f"cells {injected} are papermill's injected parameters (an executed copy; strip_outputs)")
    if not nb.cells or nb.cells[0].cell_type != "markdown":
        problems.append("cell 1 must be markdown with the paper citation and the panel reproduced")
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code" and (cell.get("outputs") or cell.get("execution_count") is not None):
            problems.append(f"cell {i + 1} keeps outputs or an execution count (run dbsope.notebooks.strip_outputs)")
    if len(tagged) == 1:
        declared = notebook_parameters(path)
        missing = [p for p in REQUIRED_PARAMETERS if p not in declared]
        if missing:
            problems.append(f"the parameters cell must declare {list(REQUIRED_PARAMETERS)}; missing {missing}")
    try:
        declared_figures(path)
    except ValueError as e:
        problems.append(str(e))
    return problems


_VOLATILE = ("start_time", "end_time", "duration")


def _drop_timings(path: Path, final: Path) -> None:
    """Remove papermill's timestamps, durations and random cell id from an executed notebook, so a re-run that
    computes the same outputs writes the same file (readers find the run time in ``dbsope figures``' report instead)."""
    nb = nbformat.read(str(path), as_version=4)
    for meta in [nb.metadata, *(c.metadata for c in nb.cells)]:
        for key in _VOLATILE:
            meta.get("papermill", {}).pop(key, None)
        meta.pop("execution", None)
    if "papermill" in nb.metadata:
        nb.metadata.papermill["output_path"] = _in_repo(final)  # not the temporary name it was written under
        nb.metadata.papermill["input_path"] = _in_repo(Path(nb.metadata.papermill.get("input_path", "")))
    for cell in nb.cells:
        if "injected-parameters" in cell.metadata.get("tags", []):
            cell["id"] = "injected-parameters"  # papermill draws a random id
    nbformat.write(nb, str(path))


def _shown(override: str | os.PathLike[str] | None, resolved: Path) -> str:
    """The directory parameter injected into the notebook: "" when the caller left it to the profile's default (the
    notebook resolves it itself, and the executed copy shows no machine-specific path), else the resolved path."""
    return "" if override is None or str(override) == "" else str(resolved)


def _in_repo(path: Path) -> str:
    """``path`` relative to the repository root when it lies inside it, else unchanged."""
    try:
        return path.resolve().relative_to(paths.repo_root()).as_posix()
    except ValueError:
        return str(path)


def _identity(path: Path) -> tuple[int, int, int] | None:
    """(inode, mtime_ns, size) of a file, None if absent: an atomic rewrite changes it."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return (st.st_ino, st.st_mtime_ns, st.st_size)
