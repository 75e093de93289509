"""The executed notebooks in figures/ as a reader sees them: each converted to HTML with nbconvert, then checked for
what must never reach a reader -- stderr streams (warnings), ``PosixPath`` reprs, progress widgets or bars, this
machine's absolute paths -- and for a figure shown inline and the rendered verdict table
(``dbsope.verdicts.TABLE_CLASS``) every figure
notebook ends with. Parametrised over ``figures/*.ipynb`` (the committed paper-profile copies)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import nbformat
import pytest

from dbsope import paths
from dbsope.verdicts import TABLE_CLASS

EXECUTED = sorted((paths.repo_root() / "figures").glob("fig*.ipynb"))
PENDING: dict[str, str] = {}
"""Notebooks whose rendering is fixed on another branch; xfail (not strict) until that branch is merged."""
ABSOLUTE_PATH = re.compile(r"(?<![\w.~-])/(?:home|tmp|work|Users|root|var|private|mnt|opt)/[\w.-]")
PROGRESS_BAR = re.compile(r"\d+%\|[█▏▎▍▌▋▊▉ #]*\||\d+(?:\.\d+)?(?:it|s)/s\]")
WIDGET_MIME = "application/vnd.jupyter.widget-view+json"
CASES = [
    pytest.param(
        nb, id=nb.stem, marks=[pytest.mark.xfail(reason=PENDING[nb.stem], strict=False)] if nb.stem in PENDING else []
    )
    for nb in EXECUTED
] or [pytest.param(None, id="none", marks=pytest.mark.skip(reason="no executed notebooks in figures/"))]


def rendered_html(path: Path) -> str:
    from nbconvert import HTMLExporter

    body, _ = HTMLExporter().from_notebook_node(nbformat.read(str(path), as_version=4))
    return body


def reader_problems(path: Path) -> list[str]:
    """Everything in the executed notebook at ``path`` that a reader should not see, and a missing verdict."""
    nb = nbformat.read(str(path), as_version=4)
    problems: list[str] = []
    for i, cell in enumerate(nb.cells):
        for out in cell.get("outputs", []):
            text = json.dumps(out, ensure_ascii=False)
            if out.get("output_type") == "stream" and out.get("name") == "stderr":
                problems.append(f"cell {i}: stderr stream {out.get('text', '')[:120]!r}")
            if "PosixPath" in text or "WindowsPath" in text:
                problems.append(f"cell {i}: a PosixPath repr in an output")
            if WIDGET_MIME in out.get("data", {}) or "tqdm" in text or PROGRESS_BAR.search(text):
                problems.append(f"cell {i}: a progress widget or bar in an output")
    if not any("image/png" in out.get("data", {}) for cell in nb.cells for out in cell.get("outputs", [])):
        problems.append("no figure shown (no image/png output)")
    html = rendered_html(path)
    root = str(paths.repo_root())
    visible = re.sub(r"<style.*?</style>|<script.*?</script>", "", html, flags=re.S)
    if root in visible or ABSOLUTE_PATH.search(visible):
        found = root if root in visible else ABSOLUTE_PATH.search(visible).group(0)  # type: ignore[union-attr]
        problems.append(f"an absolute path ({found}...) in the rendered notebook")
    if TABLE_CLASS not in html:
        problems.append(f"no verdict table (class {TABLE_CLASS!r}) in the rendered notebook")
    return problems


@pytest.mark.parametrize("notebook", CASES)
def test_rendered_notebook_is_clean_and_ends_with_its_verdict(notebook: Path) -> None:
    assert reader_problems(notebook) == []


def test_the_checks_catch_what_they_look_for(tmp_path: Path) -> None:
    nb = nbformat.v4.new_notebook()
    cell = nbformat.v4.new_code_cell("x")
    cell.outputs = [
        nbformat.v4.new_output("stream", name="stderr", text="UserWarning: tight layout\n"),
        nbformat.v4.new_output("execute_result", data={"text/plain": "PosixPath('/home/me/data')"}),
        nbformat.v4.new_output("stream", name="stdout", text=" 40%|████      | 4/10 [00:01<00:02, 3.1it/s]"),
    ]
    nb.cells = [cell]
    path = tmp_path / "bad.ipynb"
    nbformat.write(nb, str(path))
    problems = reader_problems(path)
    assert any("stderr" in p for p in problems)
    assert any("PosixPath" in p for p in problems)
    assert any("progress" in p for p in problems)
    assert any("absolute path" in p for p in problems)
    assert any("no verdict table" in p for p in problems)
    assert any("no figure shown" in p for p in problems)
