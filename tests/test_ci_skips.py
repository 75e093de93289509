"""Under CI=true a missing declared dependency fails instead of skipping (issue 23, item 8; tests/conftest.py).

Runs pytest in a subprocess on a scratch directory holding a copy of tests/conftest.py, the repository's
pyproject.toml, and two tests that ``importorskip`` a module: a declared one (``distributed``, renamed so it is
missing: the hook reads the module name from the skip message) and an undeclared one.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp_path: Path, ci: str | None) -> subprocess.CompletedProcess:
    (tmp_path / "tests").mkdir(exist_ok=True)
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "tests" / "conftest.py")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    (tmp_path / "tests" / "test_probe.py").write_text(
        "import pytest\n"
        "def test_declared():\n"
        "    pytest.importorskip('distributed.no_such_submodule_23')\n"
        "def test_undeclared():\n"
        "    pytest.importorskip('no_such_module_23')\n"
    )
    (tmp_path / "tests" / "test_probe_module.py").write_text(
        "import pytest\npytest.importorskip('numpy.no_such_submodule_23')\ndef test_x():\n    pass\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-rA",
            "-p",
            "no:cacheprovider",
            "--continue-on-collection-errors",
            "tests",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_declared_dependency_missing_fails_under_ci(tmp_path: Path) -> None:
    r = _run(tmp_path, "true")
    assert r.returncode != 0, r.stdout
    assert "FAILED tests/test_probe.py::test_declared" in r.stdout, r.stdout
    assert "SKIPPED" in r.stdout and "no_such_module_23" in r.stdout, "an undeclared module may still skip"
    assert "ERROR tests/test_probe_module.py" in r.stdout or "FAILED tests/test_probe_module.py" in r.stdout, r.stdout


@pytest.mark.parametrize("ci", [None, "false"])
def test_outside_ci_it_skips(tmp_path: Path, ci: str | None) -> None:
    r = _run(tmp_path, ci)
    assert r.returncode == 0, r.stdout
    assert "failed" not in r.stdout.lower().split("=")[-1], r.stdout
