"""Every notebooks/fig*.ipynb: clean as a source file, and runs at profile ``smoke`` writing its declared figures.

Parametrised over ``dbsope.notebooks.list_notebooks()``, so notebooks are picked up as they are added; skipped when
there are none yet. Runs write into per-test temporary figures/ and data/ directories, never the repository's.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dbsope.notebooks import check_source_notebook, declared_figures, figure_files, list_notebooks, run_notebook

SMOKE_CELL_TIMEOUT_S = 600.0
NOTEBOOKS = list_notebooks()
CASES = [pytest.param(nb, id=nb.stem) for nb in NOTEBOOKS] or [
    pytest.param(None, id="none", marks=pytest.mark.skip(reason="no notebooks/fig*.ipynb yet"))]


@pytest.mark.parametrize("notebook", CASES)
def test_source_notebook_is_clean(notebook: Path) -> None:
    assert check_source_notebook(notebook) == []


@pytest.mark.timeout(1800)
@pytest.mark.parametrize("notebook", CASES)
def test_notebook_runs_at_smoke_profile(notebook: Path, tmp_path: Path) -> None:
    figures = tmp_path / "figures"
    run = run_notebook(notebook, profile="smoke", figures_dir=figures, data_dir=tmp_path / "data",
                       timeout_s=SMOKE_CELL_TIMEOUT_S)
    assert run.executed == figures / f"{notebook.stem}.ipynb" and run.executed.is_file()
    expected = figure_files(notebook, figures)
    assert len(expected) == 3 * len(declared_figures(notebook))
    for path in expected:
        assert path.is_file() and path.stat().st_size > 0, f"{notebook.stem} did not write {path.name}"
    for name in declared_figures(notebook):
        sidecar = json.loads((figures / f"{name}.json").read_text())
        assert sidecar["figure"] == name
    assert check_source_notebook(notebook) == [], "running must not modify the source notebook"
