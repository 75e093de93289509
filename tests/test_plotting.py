"""dbsope.plotting: one style, deterministic PNG/PDF bytes, JSON sidecars, atomic writes."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pytest

from dbsope import plotting


def _draw(seed: int) -> plt.Figure:
    rng = np.random.default_rng(seed)
    fig, (a, b) = plt.subplots(1, 2, figsize=(4, 2))
    a.plot(np.arange(20), rng.normal(size=20), label="trace")
    a.legend()
    b.imshow(rng.random((5, 5)))
    b.set_title("panel b")
    return fig


def _digests(written: dict[str, Path]) -> dict[str, str]:
    return {k: hashlib.sha256(p.read_bytes()).hexdigest() for k, p in written.items()}


def test_backend_and_style() -> None:
    assert matplotlib.get_backend().lower() == "agg"
    plotting.apply_style()
    assert plt.rcParams["pdf.fonttype"] == 42 and plt.rcParams["svg.hashsalt"] == "dbsope"
    assert plotting.STYLE_PATH.is_file()


def test_same_figure_gives_identical_bytes(tmp_path: Path) -> None:
    plotting.apply_style()
    digests = []
    for run in range(2):
        fig = _draw(seed=3)
        digests.append(_digests(plotting.save_figure(fig, "figXX_test", {"x": np.arange(3)}, tmp_path / str(run))))
        plt.close(fig)
    assert digests[0] == digests[1]
    fig = _draw(seed=4)
    other = _digests(plotting.save_figure(fig, "figXX_test", {"x": np.arange(3)}, tmp_path / "other"))
    plt.close(fig)
    assert other["png"] != digests[0]["png"] and other["pdf"] != digests[0]["pdf"]
    pdf = (tmp_path / "0" / "figXX_test.pdf").read_bytes()
    assert b"CreationDate" not in pdf and b"Matplotlib" not in pdf


def test_sidecar_content_and_default_dir() -> None:
    fig = _draw(seed=0)
    written = plotting.save_figure(
        fig,
        "figXX_sidecar",
        {"config": {"n": 2}, "y": np.array([1.5, np.nan]), "threshold_mV2": np.float64(0.25), "k": (1, 2)},
    )
    plt.close(fig)
    assert written["json"] == plotting.paths.figures_dir() / "figXX_sidecar.json"  # $DBSOPE_FIGURES_DIR (conftest)
    sidecar = json.loads(written["json"].read_text())
    assert sidecar["figure"] == "figXX_sidecar" and sidecar["code_version"]
    assert sidecar["y"] == [1.5, None] and sidecar["threshold_mV2"] == 0.25 and sidecar["k"] == [1, 2]
    assert written["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and written["pdf"].read_bytes()[:5] == b"%PDF-"
    assert not [p for p in written["png"].parent.iterdir() if p.name.endswith(".tmp")]


def test_bad_names_and_sidecars_are_rejected(tmp_path: Path) -> None:
    fig = _draw(seed=0)
    for name in ["../escape", "fig.png", "", "a/b"]:
        with pytest.raises(ValueError, match="figure name"):
            plotting.save_figure(fig, name, {}, tmp_path)
    with pytest.raises(ValueError, match="written by save_figure itself"):
        plotting.save_figure(fig, "ok", {"figure": 1}, tmp_path)
    with pytest.raises(TypeError, match="cannot write a object"):
        plotting.save_figure(fig, "ok", {"x": object()}, tmp_path)
    plt.close(fig)
    assert not any(tmp_path.iterdir()), "nothing is written for a rejected call"
