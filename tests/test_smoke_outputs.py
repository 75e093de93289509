"""A smoke run never modifies tracked files: plain papermill with the notebook's defaults (profile "smoke") and the
project's runner both write under the ignored ``smoke/figures/`` and ``smoke/data/``, never ``figures/``, ``data/``
or ``data/MANIFEST.json``; a smoke figure carries the visible profile mark.

These tests write into the repository's ignored smoke directories on purpose (that is the behaviour under test) and
compare ``git status --porcelain`` before and after, so unrelated uncommitted work does not matter."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import pytest

from dbsope import paths, plotting
from dbsope.notebooks import run_notebook

REPO = paths.repo_root()
FIG02 = REPO / "notebooks" / "fig02_neuron_activity.ipynb"
pytestmark = pytest.mark.skipif(
    shutil.which("git") is None or not (REPO / ".git").exists(), reason="needs a git checkout of the repository"
)


def porcelain() -> str:
    return subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=all"], cwd=REPO, check=True, capture_output=True, text=True
    ).stdout


def tracked_digest() -> str:
    """Hashes of every tracked file under figures/ and data/ as they are on disk (catches rewrites to equal bytes
    too, which porcelain would not show, only through their content)."""
    out = subprocess.run(
        ["git", "ls-files", "-s", "figures", "data"], cwd=REPO, check=True, capture_output=True, text=True
    ).stdout.split("\n")
    files = [line.split("\t", 1)[1] for line in out if "\t" in line]
    hashed = subprocess.run(
        ["git", "hash-object", "--stdin-paths"],
        cwd=REPO,
        input="\n".join(files),
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return hashed


@pytest.fixture
def repo_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    """Undo conftest's redirection: the defaults under test are the repository's own directories."""
    monkeypatch.delenv(paths.DATA_DIR_ENV, raising=False)
    monkeypatch.delenv(paths.FIGURES_DIR_ENV, raising=False)


def test_profile_dirs_separate_smoke_from_paper(repo_defaults: None) -> None:
    assert paths.figures_dir(profile="paper") == paths.figures_dir() == REPO / "figures"
    assert paths.data_dir(profile="paper") == REPO / "data"
    assert paths.figures_dir(profile="smoke") == REPO / "smoke" / "figures"
    assert paths.data_dir("", profile="smoke") == REPO / "smoke" / "data"
    assert paths.profile_dirs("smoke", "/x/f", "") == (str(Path("/x/f").resolve()), str(REPO / "smoke" / "data"))
    ignored = subprocess.run(
        ["git", "check-ignore", "smoke/figures/a.png", "smoke/data/k/a/meta.json"],
        cwd=REPO,
        capture_output=True,
        text=True,
    ).stdout.split()
    assert ignored == ["smoke/figures/a.png", "smoke/data/k/a/meta.json"]


@pytest.mark.timeout(600)
def test_plain_papermill_at_smoke_leaves_the_checkout_clean(repo_defaults: None, tmp_path: Path) -> None:
    before, digest = porcelain(), tracked_digest()
    env = {k: v for k, v in os.environ.items() if k not in (paths.DATA_DIR_ENV, paths.FIGURES_DIR_ENV)}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    out = tmp_path / "out.ipynb"
    subprocess.run(
        [sys.executable, "-m", "papermill", str(FIG02), str(out), "-k", "python3", "--no-progress-bar"],
        cwd=REPO,
        env=env,
        check=True,
        capture_output=True,
        text=True,
        timeout=540,
    )
    assert porcelain() == before, "a plain papermill run at the default (smoke) profile changed the checkout"
    assert tracked_digest() == digest
    sidecar = json.loads((REPO / "smoke" / "figures" / "fig02_neuron_activity.json").read_text())
    assert sidecar["profile"] == "smoke"


@pytest.mark.timeout(600)
def test_runner_at_smoke_leaves_tracked_data_and_figures_unchanged(repo_defaults: None, fixtures_dir: Path) -> None:
    before, digest = porcelain(), tracked_digest()
    run = run_notebook(FIG02, profile="smoke", timeout_s=300)
    cached = run_notebook(fixtures_dir / "fixture_cached.ipynb", profile="smoke", timeout_s=300)
    assert run.executed == REPO / "smoke" / "figures" / "fig02_neuron_activity.ipynb"
    assert cached.executed.parent == REPO / "smoke" / "figures"
    assert list((REPO / "smoke" / "data" / "fixture_value").glob("*/meta.json")), "the artifact went elsewhere"
    assert porcelain() == before, "a smoke run through the runner changed the checkout"
    assert tracked_digest() == digest
    injected = [
        "".join(c["source"])
        for c in json.loads(run.executed.read_text())["cells"]
        if "injected-parameters" in c["metadata"].get("tags", [])
    ]
    assert injected and str(REPO) not in "".join(injected), "the executed copy shows this machine's paths"


def test_a_smoke_figure_is_marked_and_a_paper_figure_is_not(tmp_path: Path) -> None:
    for profile in ("smoke", "paper"):
        fig, ax = plt.subplots()
        ax.plot([0, 1], [0, 1])
        plotting.save_figure(fig, f"f_{profile}", {"profile": profile}, tmp_path)
        marks = [t.get_text() for t in fig.texts if t.get_gid() == plotting.PROFILE_MARK_GID]
        assert marks == (["smoke profile — not the paper's numbers"] if profile == "smoke" else [])
        plt.close(fig)
    assert (tmp_path / "f_smoke.png").read_bytes() != (tmp_path / "f_paper.png").read_bytes()
