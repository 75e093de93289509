"""``dbsope reproduce``: the stage plan and a real run of the cheapest figure (issue 9)."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from dbsope.cli import main
from dbsope.experiments.reproduce import STAGES, plan, reproduce


def test_plan_follows_dependencies() -> None:
    stages, notebooks = plan(["fig09"])
    assert [s.name for s in stages] == ["controllers", "ope_pattern"]
    assert [nb.stem[:5] for nb in notebooks] == ["fig09"]
    stages, notebooks = plan(["fig02"])
    assert stages == [] and [nb.stem for nb in notebooks] == ["fig02_neuron_activity"]
    stages, _ = plan([])
    assert [s.name for s in stages] == [s.name for s in STAGES]
    with pytest.raises(ValueError, match="no figure"):
        plan(["fig99"])


def test_paper_plan_costs_the_mdp_budget() -> None:
    """mdp.md §8: training is 4 × 50 × 200 × 2 s = 80 000 brain-seconds per problem (warm-up windows on top)."""
    training = next(s for s in STAGES if s.name == "controllers").cost_brain_s("paper")
    assert training == pytest.approx(2 * 4 * 50 * 201 * 2.0)


def test_reproduce_fig02_and_fresh_guard(tmp_path: Path) -> None:
    out = io.StringIO()
    code = reproduce(
        "smoke", only=["fig02"], data_dir=str(tmp_path / "data"), figures_dir=str(tmp_path / "figs"), out=out
    )
    assert code == 0, out.getvalue()
    assert (tmp_path / "figs" / "fig02_neuron_activity.png").exists()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        reproduce("smoke", only=["fig02"], fresh=True, data_dir=str(tmp_path / "full"))
    assert main(["reproduce", "--workers", "0"]) == 2


def test_in_process_stages_run_with_one_torch_thread(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """In-process (no --workers), every stage runs with one torch thread, as each worker process does; the caller's
    setting is restored afterwards (docs/performance.md §1: default threads cost up to a third of a stage's CPU)."""
    import dataclasses

    import torch

    from dbsope.experiments import reproduce as rp

    seen: list[int] = []
    stage = dataclasses.replace(
        rp.STAGES[0], run=lambda *a: seen.append(torch.get_num_threads()), cost_brain_s=lambda profile: 0.0
    )
    monkeypatch.setattr(rp, "plan", lambda only: ([stage], []))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert reproduce("smoke", data_dir=str(tmp_path / "d"), figures_dir=str(tmp_path / "f"), out=io.StringIO()) == 0
        assert seen == [1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
