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
