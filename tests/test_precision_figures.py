"""The float32 replicate draws its figures too (issue 21): the notebooks' ``precision`` parameter.

- Every figure notebook declares ``precision: str = "float64"`` in its parameters cell.
- The configs the notebooks build are key-neutral at the float64 default and keyed apart at float32.
- ``paths.precision_figures_dir``: float32 figures go to ``<figures>/float32/``, never over the float64 ones.
- The verdict tables say "float32 replicate" at float32 and nothing new at float64.
- ``resolve_controller`` with a float32 ``TrainingConfig`` loads the float32 training run's controller, not the
  float64 one (the closed-loop rows of Figs. 5-6 and Fig. 7).
- End to end: ``dbsope reproduce --profile smoke --precision float32 --only fig05 fig09`` into an empty data
  directory writes only float32-versioned simulated artifacts, and the figures' sidecars say float32.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import nbformat
import pytest

from dbsope import cache, cli, paths, verdicts, versions
from dbsope.agents import training as tr
from dbsope.config import config_hash, to_dict
from dbsope.experiments.controlled_activity import PROFILES as FIG07_PROFILES
from dbsope.experiments.controlled_activity import ControlledActivityConfig
from dbsope.experiments.neuron_activity import PROFILES as FIG02_PROFILES
from dbsope.experiments.neuron_activity import NeuronActivityConfig
from dbsope.experiments.ope_diagnosis import DiagnosisTask
from dbsope.notebooks import list_notebooks, notebook_parameters


@pytest.mark.parametrize("nb", list_notebooks(), ids=lambda p: p.stem)
def test_every_notebook_declares_precision(nb: Path) -> None:
    declared = notebook_parameters(nb)
    assert "precision" in declared, nb.name
    assert declared["precision"]["default"] == '"float64"' and declared["precision"]["inferred_type_name"] == "str"
    code = "\n".join(c.source for c in nbformat.read(str(nb), as_version=4).cells[2:] if c.cell_type == "code")
    assert "precision" in code, f"{nb.name} declares precision but never uses it"


def _figure_configs(precision: str) -> dict[str, Any]:
    return {
        "fig02": NeuronActivityConfig(**{**FIG02_PROFILES["paper"], "precision": precision}),
        "fig07": ControlledActivityConfig(**{**FIG07_PROFILES["paper"], "precision": precision}),
        "fig08_diagnosis": DiagnosisTask("pattern", 0, 15, precision=precision),
    }


@pytest.mark.parametrize("name", list(_figure_configs("float64")))
def test_figure_configs_are_key_neutral_at_float64(name: str) -> None:
    f64, f32 = _figure_configs("float64")[name], _figure_configs("float32")[name]
    assert "precision" not in json.dumps(to_dict(f64))
    assert to_dict(f32)["precision"] == "float32"
    assert config_hash(f64, "v") != config_hash(f32, "v")


@pytest.mark.parametrize(
    "make",
    [
        lambda: NeuronActivityConfig(300.0, 100.0, precision="float16"),
        lambda: ControlledActivityConfig("smoke", True, precision="double"),
        lambda: DiagnosisTask("pattern", precision="half"),
        lambda: paths.precision_figures_dir("float16"),
        lambda: verdicts.VerdictTable("Fig. 2", [verdicts.Verdict("c", "r", verdicts.HOLDS)], "paper", "f32"),
    ],
)
def test_bad_precision_names_the_parameter(make: Any) -> None:
    with pytest.raises(ValueError, match="precision must be one of"):
        make()


def test_float32_figures_go_to_their_own_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(paths.FIGURES_DIR_ENV, raising=False)
    assert paths.precision_figures_dir("float64", None, "paper") == paths.figures_dir(None, "paper")
    assert paths.precision_figures_dir("float32", None, "paper") == paths.figures_dir(None, "paper") / "float32"
    assert paths.precision_figures_dir("float32", None, "smoke") == paths.figures_dir(None, "smoke") / "float32"
    assert paths.precision_figures_dir("float32", tmp_path, "paper") == tmp_path.resolve()


def test_verdict_says_float32_replicate() -> None:
    rows = [verdicts.Verdict("claim", "numbers", verdicts.HOLDS)]
    f32 = verdicts.VerdictTable("Fig. 9", rows, "paper", "float32")
    f64 = verdicts.VerdictTable("Fig. 9", rows, "paper")
    assert "float32 replicate" in f32.caption().lower()
    assert "float32 replicate" in f32._repr_markdown_().lower() and "float32 replicate" in f32._repr_html_().lower()
    assert f64.caption() == "Fig. 9: the paper's claims checked on this run (paper profile)."
    assert verdicts.precision_note("float64") == ""
    assert "float32 replicate" in verdicts.precision_note("float32").lower()


def test_resolve_controller_loads_the_training_runs_precision(tmp_path: Path) -> None:
    """Two tiny smoke runs of one DQN config (float64 and float32); each precision's TrainingConfig gets its own
    checkpoint, the default the float64 one; a float32 TrainingConfig finds none until the float32 run exists."""
    name = tr.config_names("frequency")[0]
    t64, t32 = tr.training_config("smoke"), tr.training_config("smoke", precision="float32")
    tr.train_controllers("frequency", [name], "smoke", 0, training=t64, data_dir=tmp_path)
    with pytest.raises(cache.CacheMiss):
        tr.resolve_controller("frequency", name, "smoke", 0, training=t32, data_dir=tmp_path)
    assert not tr.controllers_stored("frequency", "smoke", 0, names=[name], training=t32, data_dir=tmp_path)
    _, art32 = tr.resolve_controller(
        "frequency", name, "smoke", 0, training=t32, data_dir=tmp_path, train_if_missing=True
    )
    _, art64 = tr.resolve_controller("frequency", name, "smoke", 0, data_dir=tmp_path)
    assert art32.key != art64.key
    assert art32.config["env"]["precision"] == "float32" and "precision" not in art64.config["env"]


def _metas(data_dir: Path) -> list[tuple[str, dict[str, Any]]]:
    return [(p.parent.parent.name, json.loads(p.read_text())) for p in data_dir.glob("*/*/" + cache.META_NAME)]


@pytest.mark.slow
def test_float32_reproduce_draws_figures_from_float32_artifacts_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Smoke profile, Figs. 5 (EI, with the RL rows) and 9 (Experiment 5.1, pattern) and the pattern search, into
    an empty data directory: every artifact simulated on the way carries ``versions.FLOAT32``, the RL rows use the
    float32 controllers, and the sidecars and verdicts say float32."""
    data, figs = tmp_path / "data", tmp_path / "figs"
    monkeypatch.setenv(paths.DATA_DIR_ENV, str(data))
    monkeypatch.setenv(paths.FIGURES_DIR_ENV, str(tmp_path / "float64-figures"))
    args = ["reproduce", "--profile", "smoke", "--precision", "float32", "--only", "fig05", "fig09"]
    assert cli.main([*args, "--data-dir", str(data), "--figures-dir", str(figs)]) == 0
    metas = _metas(data)
    simulated = [(kind, m) for kind, m in metas if "+sim." in m["code_version"]]
    kinds = {kind for kind, _ in simulated}
    expected = {"open_loop_biomarkers", "closed_loop_biomarkers", "xi_beta_calibration", "ope_behaviour_data"}
    assert expected | {"ope_ground_truth", "pattern_search_iteration"} <= kinds, sorted(kinds)
    for kind, m in simulated:
        assert m["code_version"].split("+")[2] == versions.FLOAT32, (kind, m["code_version"])
    checkpoints = {m["key"]: m for kind, m in metas if kind == "rl_checkpoint"}
    assert checkpoints and all(m["config"]["env"]["precision"] == "float32" for m in checkpoints.values())
    closed = [m for kind, m in metas if kind == "closed_loop_biomarkers"]
    assert len(closed) == 2 and all(m["config"]["checkpoint"] in checkpoints for m in closed)
    for name in ("fig05_error_index", "fig05_pattern_search", "fig09_ope_pattern"):
        assert json.loads((figs / f"{name}.json").read_text())["precision"] == "float32", name
        executed = (figs / f"{name}.ipynb").read_text()
        assert "float32 replicate" in executed.lower(), name
    assert not (tmp_path / "float64-figures").exists()
