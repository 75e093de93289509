"""Explicit context (issue 17.3): the data directory a run is given reaches the ξ_β calibration, environments never
calibrate by themselves, agents discount as their environment, and every artifact kind has a registered version.

Each run points ``DBSOPE_DATA_DIR`` at a second directory ("other") and checks that it stays empty."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import json
import math
import warnings
from pathlib import Path

import gymnasium as gym
import pytest

from dbsope import paths, versions
from dbsope.agents import training as tr
from dbsope.envs import calibration as cal_mod
from dbsope.envs.calibration import resolved_reward
from dbsope.envs.core import FrequencyEnvConfig, make_env
from dbsope.envs.rewards import RewardConfig
from dbsope.experiments import ope_benchmark as ob
from dbsope.experiments import ope_rl
from dbsope.experiments import ope_targets as tg

REPO = paths.repo_root()
SYNTH_NAN = tr.TrainingConfig(n_episodes=2, horizon=3, simulator="synthetic")


@pytest.fixture
def dirs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """(given, other): the data dir a run is given, and the one ``DBSOPE_DATA_DIR`` names."""
    given, other = tmp_path / "given", tmp_path / "other"
    monkeypatch.setenv(paths.DATA_DIR_ENV, str(other))
    cal_mod._MEMO.clear()
    return given, other


def written(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file()) if d.exists() else []


def calibrations(d: Path) -> list[str]:
    return [p for p in written(d) if p.startswith(cal_mod.ARTIFACT_KIND) and p.endswith("calibration.json")]


def test_benchmark_command_line_calibrates_into_its_data_dir(dirs: tuple[Path, Path]) -> None:
    """``--data-dir`` of the Experiment 5.1 command line (smoke: controllers trained, data, ground truth, two
    estimator families, metrics) reaches the calibration; nothing is written elsewhere."""
    given, other = dirs
    ob.main(
        [
            "--problem",
            "frequency",
            "--profile",
            "smoke",
            "--train-if-missing",
            "--data-dir",
            str(given),
            "-p",
            'families=["is", "tpdis"]',
        ]
    )
    assert len(calibrations(given)) == 1 and written(other) == []


def test_default_data_dir_is_used_only_when_nothing_is_given(
    dirs: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without a data dir and without ``DBSOPE_DATA_DIR``, the calibration goes to the default root."""
    given, other = dirs
    monkeypatch.delenv(paths.DATA_DIR_ENV)
    monkeypatch.setattr(paths, "default_root", lambda root=None: tmp_path / "default")
    env_cfg = tr.env_config("frequency", SYNTH_NAN)
    tg.checkpoint_key("frequency", tr.config_names("frequency")[0], SYNTH_NAN, 0, 1, given)
    assert len(calibrations(given)) == 1 and written(tmp_path / "default") == []
    resolved_reward(env_cfg, None)
    assert len(calibrations(tmp_path / "default" / "data")) == 1 and written(other) == []


def test_algorithm1_calibrates_into_its_data_dir(dirs: tuple[Path, Path]) -> None:
    given, other = dirs
    cfg = ope_rl.experiment_config(
        "smoke",
        simulator="synthetic",
        xi_beta_mv2=math.nan,
        n_episodes=4,
        horizon=6,
        f_patient=2,
        seeds=(0,),
        methods=("random",),
    )
    ope_rl.run_experiment(cfg, data_dir=given)
    assert len(calibrations(given)) == 1 and written(other) == []


def test_gym_make_calibrates_into_its_data_dir(
    dirs: tuple[Path, Path], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The first ``gym.make`` calibrates, says so on stderr naming the directory, and writes only there."""
    import dbsope.envs  # noqa: F401  (registers the ids)

    given, other = dirs
    monkeypatch.delenv("DBSOPE_QUIET", raising=False)
    env = gym.make("dbsope/Frequency-v0", simulator="synthetic", horizon=2, data_dir=str(given))
    assert math.isfinite(env.unwrapped._env.reward_config.xi_beta_mv2)
    err = capsys.readouterr().err
    assert "calibrat" in err and str(given) in err and "brain-seconds" in err, err
    assert len(calibrations(given)) == 1 and written(other) == []
    gym.make("dbsope/Frequency-v0", simulator="synthetic", horizon=2, data_dir=str(given))
    assert "calibrat" not in capsys.readouterr().err, "the stored calibration is reused silently"


def test_environment_never_calibrates_by_itself(dirs: tuple[Path, Path]) -> None:
    given, other = dirs
    cfg = FrequencyEnvConfig(simulator="synthetic", horizon=2)
    with pytest.raises(ValueError, match="xi_beta_mv2 is NaN"):
        make_env(cfg)
    with pytest.raises(ValueError, match="must be finite"):
        make_env(cfg, RewardConfig())
    with pytest.raises(ValueError, match="not config.reward"):
        make_env(cfg, RewardConfig(xi_e=0.3, xi_beta_mv2=2.0))
    fixed = dataclasses.replace(cfg, reward=RewardConfig(xi_beta_mv2=2.0))
    with pytest.raises(ValueError, match="not config.reward"):
        make_env(fixed, RewardConfig(xi_beta_mv2=3.0))
    assert make_env(fixed).reward_config.xi_beta_mv2 == 2.0
    assert written(given) == [] and written(other) == []


CALIBRATING_CALLS = {
    "resolved_reward": 2,
    "calibrated_xi_beta": 2,
    "load_or_calibrate": 2,
    "reward_in_force": 2,
    "run_key_config": 4,
    "keyed_env": 2,
    "run_reward": 2,
}
"""Functions that may calibrate, and the position of their data-dir argument (1-based)."""


@pytest.mark.parametrize("notebook", sorted((REPO / "notebooks").glob("*.ipynb")), ids=lambda p: p.stem)
def test_notebooks_pass_their_data_dir_to_the_calibration(notebook: Path) -> None:
    """Every call of a calibrating function in a notebook passes the notebook's ``data_dir`` parameter."""
    cells = json.loads(notebook.read_text())["cells"]
    source = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    code = "\n".join(line for line in source.splitlines() if not line.lstrip().startswith(("%", "!")))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SyntaxWarning)  # the notebooks' LaTeX labels
        warnings.simplefilter("ignore", DeprecationWarning)
        tree = ast.parse(code)
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if name in CALIBRATING_CALLS:
                pos = CALIBRATING_CALLS[name]
                arg = (
                    node.args[pos - 1]
                    if len(node.args) >= pos
                    else next((k.value for k in node.keywords if k.arg == "data_dir"), None)
                )
                assert arg is not None and "data_dir" in ast.unparse(arg), f"{notebook.name}: {ast.unparse(node)}"


def test_agents_discount_as_their_environment() -> None:
    env_cfg = tr.env_config("frequency", SYNTH_NAN)
    name = tr.config_names("frequency")[0]
    assert tr.new_agent("frequency", name, 0, (1.0, 1.0), env_gamma=env_cfg.gamma) is not None
    with pytest.raises(ValueError, match="gamma"):
        tr.new_agent("frequency", name, 0, (1.0, 1.0), env_gamma=0.9)
    with pytest.raises(ValueError, match="gamma"):
        tr.check_gamma(tr.agent_config("pattern", tr.config_names("pattern")[0]), 0.99, "pattern")


# ---------------------------------------------------------------------------------------------------- versions
def _written_kinds() -> dict[str, list[str]]:
    """kind → the files that write it through ``get_or_compute`` / ``map_cached`` (kinds resolved in their module;
    the generic pass-through in ``cache`` and ``parallel`` excluded)."""
    out: dict[str, list[str]] = {}
    for f in sorted((REPO / "dbsope").rglob("*.py")):
        mod_name = ".".join(f.relative_to(REPO).with_suffix("").parts)
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            pos = {"get_or_compute": 0, "map_cached": 1}.get(name)
            if pos is None or len(node.args) <= pos:
                continue
            expr = ast.unparse(node.args[pos])
            if expr in ("kind", "task.kind"):
                continue
            kind = eval(expr, vars(importlib.import_module(mod_name)))  # noqa: S307  (a constant of the module)
            out.setdefault(kind, []).append(f.name)
    return out


def test_every_written_artifact_kind_has_a_registered_version() -> None:
    kinds = _written_kinds()
    assert len(kinds) >= 10, kinds
    missing = sorted(set(kinds) - set(versions.ARTIFACT_VERSIONS))
    assert not missing, f"artifact kinds written without a version in versions.ARTIFACT_VERSIONS: {missing}"
    assert sorted(set(versions.ARTIFACT_VERSIONS) - set(kinds)) == [], "registered kinds nobody writes"


def test_every_stored_artifact_carries_its_kinds_version() -> None:
    metas = sorted((REPO / "data").glob("*/*/meta.json"))
    assert metas
    for meta_path in metas:
        kind = meta_path.parent.parent.name
        version = json.loads(meta_path.read_text())["code_version"]
        assert version in versions.known_versions(kind), f"{kind}/{meta_path.parent.name[:8]}: {version}"


def test_producers_use_the_registered_versions() -> None:
    env = tr.env_config("frequency", SYNTH_NAN)
    assert tg.simulation_code_version(env) == versions.artifact_version("ope_behaviour_data", "synthetic")
    cfg = ope_rl.experiment_config("smoke", simulator="synthetic")
    assert ope_rl.code_version(cfg) == versions.artifact_version("ope_rl_run", "synthetic")
    assert cal_mod.code_version(cal_mod.CalibrationConfig()) == versions.artifact_version("xi_beta_calibration", "bgm")
    with pytest.raises(ValueError, match="artifact kind must be one of"):
        versions.artifact_version("bgm_traces")
