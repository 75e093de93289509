"""dbsope.notebooks: the papermill runner on the tiny fixture notebook (tests/fixtures/fixture_square.ipynb)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import nbformat
import pytest

from dbsope import paths
from dbsope.notebooks import (
    NotebookError,
    check_source_notebook,
    declared_figures,
    find_notebook,
    list_notebooks,
    notebook_parameters,
    run_notebook,
    strip_outputs,
)

pytestmark = pytest.mark.timeout(180)


@pytest.fixture
def fixture_nb(fixtures_dir: Path) -> Path:
    return fixtures_dir / "fixture_square.ipynb"


def test_runs_with_a_parameter_and_writes_outputs(fixture_nb: Path, tmp_path: Path) -> None:
    figures = tmp_path / "figs"
    run = run_notebook(
        fixture_nb,
        profile="paper",
        parameters={"n_points": 7},
        figures_dir=figures,
        data_dir=tmp_path / "d",
        timeout_s=120,
    )
    assert run.name == "fixture_square" and run.executed == figures / "fixture_square.ipynb"
    assert [p.name for p in run.figures] == ["fixture_square.png", "fixture_square.pdf", "fixture_square.json"]
    assert all(p.is_file() and p.stat().st_size > 0 for p in run.figures)
    sidecar = json.loads((figures / "fixture_square.json").read_text())
    assert sidecar["config"] == {"n_points": 7, "scale": 1.0}
    assert sidecar["y"] == [float(i * i) for i in range(7)]
    assert sidecar["data_dir"] == str((tmp_path / "d").resolve())
    executed = nbformat.read(run.executed, as_version=4)
    assert any(c.cell_type == "code" and c.outputs for c in executed.cells), "executed notebook has no outputs"
    assert any("sum of squares: 91" in json.dumps(c.get("outputs", [])) for c in executed.cells)
    assert check_source_notebook(fixture_nb) == [], "the source notebook must stay clean"
    assert not list(figures.glob(".*running*")), "no temporary notebook left behind"


def test_rejects_unknown_parameter_before_running(fixture_nb: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError) as info:
        run_notebook(fixture_nb, parameters={"n_point": 3}, figures_dir=tmp_path)
    message = str(info.value)
    assert "no parameter 'n_point'" in message and "n_points" in message and "fail" in message
    assert not any(tmp_path.iterdir()), "nothing is executed or written for a rejected parameter"
    with pytest.raises(ValueError, match="as run_notebook arguments"):
        run_notebook(fixture_nb, parameters={"profile": "paper"}, figures_dir=tmp_path)
    with pytest.raises(ValueError, match="profile must be one of"):
        run_notebook(fixture_nb, profile="full", figures_dir=tmp_path)


def test_mistyped_value_and_failures_keep_a_failed_notebook(fixture_nb: Path, tmp_path: Path) -> None:
    with pytest.raises(NotebookError, match=r"TypeError: SquareConfig.n_points must be int, got str '3'") as info:
        run_notebook(fixture_nb, parameters={"n_points": "3"}, figures_dir=tmp_path, timeout_s=120)
    assert info.value.executed == tmp_path / "fixture_square.failed.ipynb" and info.value.executed.is_file()
    assert not (tmp_path / "fixture_square.ipynb").exists()
    run_notebook(fixture_nb, figures_dir=tmp_path, timeout_s=120)
    assert (tmp_path / "fixture_square.ipynb").is_file() and not (tmp_path / "fixture_square.failed.ipynb").exists()


def test_cell_timeout_is_a_notebook_error(fixture_nb: Path, tmp_path: Path) -> None:
    with pytest.raises(NotebookError, match="ran past timeout_s=2"):
        run_notebook(fixture_nb, parameters={"sleep_s": 60.0}, figures_dir=tmp_path, timeout_s=2)


def test_undeclared_figures_are_an_error(fixture_nb: Path, tmp_path: Path) -> None:
    nb = nbformat.read(fixture_nb, as_version=4)
    nb.metadata["dbsope"] = {"figures": ["fixture_square", "fixture_missing"]}
    path = tmp_path / "declares_two.ipynb"
    nbformat.write(nb, path)
    assert declared_figures(path) == ("fixture_square", "fixture_missing")
    with pytest.raises(NotebookError, match="fixture_missing.png"):
        run_notebook(path, figures_dir=tmp_path / "out", timeout_s=120)


def test_unparseable_parameters_are_reported(fixture_nb: Path, tmp_path: Path) -> None:
    nb = nbformat.read(fixture_nb, as_version=4)
    nb.cells[1].source += "\nwidth: int | None = None  # papermill cannot read this annotation"
    path = tmp_path / "bad_params.ipynb"
    nbformat.write(nb, path)
    with pytest.raises(ValueError, match=r"cannot parse the parameters \['width'\]"):
        notebook_parameters(path)


def test_defaults_from_env_then_hygiene_of_the_executed_copy(fixture_nb: Path, tmp_path: Path) -> None:
    run = run_notebook(fixture_nb, timeout_s=120)  # figures_dir from $DBSOPE_FIGURES_DIR (conftest tmp dir)
    assert run.executed.parent == paths.figures_dir()
    assert json.loads(run.figures[2].read_text())["config"] == {"n_points": 5, "scale": 1.0}  # smoke profile
    dirty = tmp_path / "dirty.ipynb"
    shutil.copy(run.executed, dirty)
    problems = check_source_notebook(dirty)
    assert any("keeps outputs" in p for p in problems)
    assert any("injected parameters" in p for p in problems)
    assert strip_outputs(dirty) is True and strip_outputs(dirty) is False
    assert check_source_notebook(dirty) == []
    nb = nbformat.read(fixture_nb, as_version=4)
    nb.cells = nb.cells[1:]
    nbformat.write(nb, tmp_path / "no_title.ipynb")
    problems = check_source_notebook(tmp_path / "no_title.ipynb")
    assert any("cell 1 must be markdown" in p for p in problems)
    assert any("must be cell 2" in p for p in problems)


def test_find_and_list(fixture_nb: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DBSOPE_NOTEBOOKS_DIR", str(tmp_path))
    shutil.copy(fixture_nb, tmp_path / "fig99_square.ipynb")
    shutil.copy(fixture_nb, tmp_path / "other.ipynb")
    assert list_notebooks() == [tmp_path / "fig99_square.ipynb"]
    assert find_notebook("fig99_square") == find_notebook("fig99_square.ipynb") == tmp_path / "fig99_square.ipynb"
    with pytest.raises(FileNotFoundError, match=r"no notebook 'fig98'.*\['fig99_square'\]"):
        find_notebook("fig98")


# ---------------------------------------------------------------------------------------------- the CLI on the runner
def test_cli_parse_assignment() -> None:
    from dbsope.cli import parse_assignment

    assert parse_assignment("n=3") == ("n", 3)
    assert parse_assignment("x=2.5") == ("x", 2.5)
    assert parse_assignment("flag=True") == ("flag", True)
    assert parse_assignment("v=None") == ("v", None)
    assert parse_assignment("mode=pattern") == ("mode", "pattern")
    assert parse_assignment("s='3'") == ("s", "3")
    assert parse_assignment("l=[1, 2]") == ("l", [1, 2])
    with pytest.raises(Exception, match="key=value"):
        parse_assignment("novalue")


def test_cli_notebook_and_figures(
    fixture_nb: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from dbsope.cli import main

    assert main(["notebook", str(fixture_nb), "-p", "n_points=3", "--figures-dir", str(tmp_path / "a")]) == 0
    assert json.loads((tmp_path / "a" / "fixture_square.json").read_text())["config"]["n_points"] == 3
    assert main(["notebook", str(fixture_nb), "-p", "n_pts=3"]) == 2
    assert "no parameter 'n_pts'" in capsys.readouterr().err
    assert main(["notebook", str(fixture_nb), "-p", "fail=True", "--figures-dir", str(tmp_path / "b")]) == 1
    assert "the fixture was asked to fail" in capsys.readouterr().err

    monkeypatch.setenv("DBSOPE_NOTEBOOKS_DIR", str(tmp_path / "nbs"))
    assert main(["figures"]) == 0 and "nothing to run" in capsys.readouterr().out
    (tmp_path / "nbs").mkdir()
    nb = nbformat.read(fixture_nb, as_version=4)
    nb.metadata["dbsope"] = {"figures": ["fixture_square"]}
    nbformat.write(nb, tmp_path / "nbs" / "fig99_square.ipynb")
    assert main(["figures", "--only", "fig98"]) == 2
    assert main(["figures", "--only", "fig99", "--profile", "paper", "--figures-dir", str(tmp_path / "c")]) == 0
    assert "1/1 notebooks ok" in capsys.readouterr().out
    assert json.loads((tmp_path / "c" / "fixture_square.json").read_text())["config"]["n_points"] == 50
    assert (tmp_path / "c" / "fig99_square.ipynb").is_file()
    assert main(["check-notebooks"]) == 0


def test_cli_registers_simulate_when_available(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys
    import types

    from dbsope.cli import build_parser, main

    fake = types.ModuleType("dbsope.bgm.cli")

    def register(subparsers) -> None:
        p = subparsers.add_parser("simulate")
        p.add_argument("--seconds", type=float, default=1.0)
        p.set_defaults(func=lambda args: 7 if args.seconds == 2.0 else 0)

    fake.register = register  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "dbsope.bgm.cli", fake)
    assert main(["simulate", "--seconds", "2"]) == 7
    monkeypatch.setitem(sys.modules, "dbsope.bgm.cli", None)  # importing it now fails like a missing module
    assert "simulate" not in build_parser().format_help()


def test_cli_cache_verify(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from dbsope import cache
    from dbsope.cli import main

    art = cache.get_or_compute("toy", {"n": 1}, lambda out: cache.save_json(out / "a.json", [1]), data_dir=tmp_path)
    assert main(["cache", "verify", "--data-dir", str(tmp_path)]) == 0
    (art.path / "a.json").write_text("[2]\n")
    assert main(["cache", "verify", "--data-dir", str(tmp_path)]) == 1
    assert "a.json: sha256" in capsys.readouterr().out


def test_cached_only_run_skips_a_notebook_whose_artifact_is_missing(tmp_path: Path) -> None:
    """``cached_only``: NotebookSkipped while the artifact is absent; after a normal run stored it, the run works."""
    from dbsope.notebooks import NotebookSkipped

    fixture = Path(__file__).parent / "fixtures" / "fixture_cached.ipynb"
    data, figs = tmp_path / "data", tmp_path / "figs"
    with pytest.raises(NotebookSkipped, match="fixture_value"):
        run_notebook(fixture, figures_dir=figs, data_dir=data, cached_only=True)
    run_notebook(fixture, figures_dir=figs, data_dir=data)
    run = run_notebook(fixture, figures_dir=figs, data_dir=data, cached_only=True)
    assert (figs / "fixture_cached.png").exists() and run.wall_s > 0
