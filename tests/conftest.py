"""Shared test setup: every test writes into its own temporary data/ and figures/, never the repository's."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("DBSOPE_QUIET", "1")
os.environ.setdefault("TQDM_DISABLE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(autouse=True)
def _isolated_dirs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Point DBSOPE_DATA_DIR and DBSOPE_FIGURES_DIR at per-test temporary directories."""
    monkeypatch.setenv("DBSOPE_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("DBSOPE_FIGURES_DIR", str(tmp_path / "figures"))


@pytest.fixture
def fixtures_dir() -> Path:
    """tests/fixtures (tiny notebooks for the runner tests)."""
    return FIXTURES


def _declared_modules() -> frozenset[str]:
    """Top-level modules of the dependencies pyproject.toml declares (extras of a requirement included)."""
    import re
    import tomllib

    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]
    reqs = list(project.get("dependencies", []))
    for extra in project.get("optional-dependencies", {}).values():
        reqs += extra
    names = set()
    for req in reqs:
        m = re.match(r"^\s*([A-Za-z0-9_.-]+)\s*(?:\[([^\]]*)\])?", req)
        if m:
            names.add(m.group(1))
            names.update(x.strip() for x in (m.group(2) or "").split(",") if x.strip())
    return frozenset(n.lower().replace("-", "_") for n in names)


DECLARED_MODULES = _declared_modules()


def _missing_declared(longrepr: object) -> str | None:
    """The declared module a skip report says could not be imported (``pytest.importorskip``), if any."""
    import re

    m = re.search(r"could not import '([A-Za-z0-9_.]+)'", str(longrepr))
    if m and m.group(1).split(".")[0].lower() in DECLARED_MODULES:
        return m.group(1)
    return None


def _fail_skip_under_ci(report: pytest.CollectReport | pytest.TestReport) -> None:
    """Under CI (``CI`` set), a skip for a missing *declared* dependency is a failure: CI must never silently drop
    the tests of a promise (e.g. the Dask executor) because the environment lacks what pyproject.toml requires."""
    if report.skipped and os.environ.get("CI", "").lower() not in ("", "0", "false", "no"):
        name = _missing_declared(report.longrepr)
        if name is not None:
            report.outcome = "failed"
            report.longrepr = f"declared dependency {name!r} is missing under CI=true (a skip would hide its tests)"


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector):
    outcome = yield
    _fail_skip_under_ci(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    outcome = yield
    _fail_skip_under_ci(outcome.get_result())
