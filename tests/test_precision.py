"""The opt-in float32 kernel through the pipeline (issue 21): ``EnvConfig.precision`` and ``--precision``.

- The float64 default is key-neutral: no config's canonical dict gains a field, so every stored key stays valid
  (``tests/test_versions.py`` re-derives them all).
- A float32 environment reaches the kernel: its rollout differs from float64's, and is bit-identical per brain
  whatever the batch size (seeds 11, 12, 13 on the BGM, 1 warm-up window + 2 steps of 2 s).
- float32 artifacts carry another code version than float64 ones (``versions.FLOAT32``), for every simulated kind.
- ``dbsope reproduce --precision float32`` and ``python -m dbsope.experiments.ope_benchmark --precision float32``
  reach the environment config (and the ξ_β calibration) of every simulating stage; the smoke-profile Experiment 5.1
  writes only float32-versioned simulated artifacts.
- Bad values: an error naming ``precision`` and the allowed values.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dbsope import cache, cli, paths, versions
from dbsope.agents import training as tr
from dbsope.bgm import kernel
from dbsope.config import config_hash, from_dict, to_dict
from dbsope.envs.calibration import CalibrationConfig
from dbsope.envs.calibration import code_version as calibration_version
from dbsope.envs.core import EnvConfig, FrequencyEnvConfig, PatternEnvConfig, make_env, make_simulator
from dbsope.envs.rewards import RewardConfig
from dbsope.experiments import ope_benchmark as ob
from dbsope.experiments import ope_targets as tg
from dbsope.experiments import reproduce
from dbsope.experiments.ope_rl_cache import code_version as algorithm1_version
from dbsope.experiments.ope_rl_config import experiment_config, training_of
from dbsope.experiments.open_loop_runs import OpenLoopFigConfig, open_loop_figure_runs
from dbsope.experiments.parallel_rollout import OpenLoopSpec, RolloutChunk, rollout_code_version
from dbsope.experiments.pattern_search_plan import PatternSearchConfig


def _configs(precision: str) -> dict[str, Any]:
    """One config of each kind that carries the precision, at the smoke profile."""
    training = tr.training_config("smoke", precision=precision)
    return {
        "env": EnvConfig(precision=precision),
        "pattern_env": tr.env_config("pattern", training),
        "training": training,
        "calibration": CalibrationConfig(precision=precision),
        "ope_rl": experiment_config("smoke", precision=precision),
        "ope_benchmark": ob.with_precision(ob.benchmark_config("frequency", "smoke"), precision),
        "open_loop_figure": OpenLoopFigConfig(n_brains=2, n_windows=1, precision=precision),
        "pattern_search": PatternSearchConfig(precision=precision),
        "pattern_objective": PatternSearchConfig(precision=precision).objective((1, 2), 10.0),
    }


@pytest.mark.parametrize("name", list(_configs("float64")))
def test_default_precision_is_key_neutral(name: str) -> None:
    default, f32 = _configs("float64")[name], _configs("float32")[name]
    assert "precision" not in json.dumps(to_dict(default))
    assert from_dict(type(default), to_dict(default)) == default
    assert from_dict(type(f32), to_dict(f32)) == f32
    assert config_hash(default, "v") != config_hash(f32, "v")


def test_default_env_config_hash_is_the_stored_one() -> None:
    """The pre-precision canonical dict of the default environment, written out: adding the field changed nothing."""
    expected = {
        "condition": "pd",
        "gamma": 0.5,
        "horizon": 200,
        "impl": "kernel",
        "n_threads": None,
        "reward": to_dict(RewardConfig()),
        "simulator": "bgm",
        "state_period_ms": 100.0,
        "warmup_windows": 1,
        "window_ms": 2000.0,
    }
    assert to_dict(EnvConfig()) == expected


def _rollout(precision: str, seeds: list[int]) -> tuple[np.ndarray, np.ndarray]:
    cfg = FrequencyEnvConfig(horizon=2, precision=precision, reward=RewardConfig(xi_beta_mv2=1.0), n_threads=1)
    env = make_env(cfg)
    states = [env.reset(seeds)]
    rewards = []
    for action in (8, 3):  # 120 Hz, then 45 Hz
        step = env.step(np.full(len(seeds), action))
        states.append(step.states)
        rewards.append(step.rewards)
    return np.stack(states, axis=1), np.stack(rewards, axis=1)


def test_float32_rollout_differs_from_float64_and_is_deterministic_across_batch_sizes() -> None:
    s32, r32 = _rollout("float32", [11, 12, 13])
    alone32, alone_r32 = _rollout("float32", [12])
    s64, _ = _rollout("float64", [11, 12, 13])
    assert np.array_equal(s32[1], alone32[0]) and np.array_equal(r32[1], alone_r32[0])
    assert not np.array_equal(s32, s64)
    beta32, beta64 = s32[:, 1:, 1].mean(axis=-1), s64[:, 1:, 1].mean(axis=-1)
    assert np.all(np.isfinite(beta32)) and np.all(beta32 > 0)
    assert np.abs(np.log(beta32 / beta64)).max() < np.log(10.0), "window β of the two kernels within 10× of each other"


def test_pattern_search_objective_simulates_at_its_precision() -> None:
    objective = PatternSearchConfig(precision="float32").objective((1, 2), 10.0, xi_beta_mv2=1.0)
    assert objective.env_config().precision == "float32" and objective.precision == "float32"
    assert PatternSearchConfig().objective((1, 2), 10.0).env_config().precision == "float64"


def test_figs_5_6_open_loop_runs_at_float32_are_stored_apart(tmp_path: Path) -> None:
    runs = {}
    for p in ("float64", "float32"):
        runs[p] = open_loop_figure_runs(OpenLoopFigConfig(n_brains=2, n_windows=1, precision=p), tmp_path)
    assert not np.array_equal(runs["float64"]["pd"].states, runs["float32"]["pd"].states)
    np.testing.assert_array_equal(runs["float64"]["pd"].seeds, runs["float32"]["pd"].seeds)
    metas = [json.loads(m.read_text()) for m in (tmp_path / "open_loop_biomarkers").glob("*/" + cache.META_NAME)]
    assert sorted(m["code_version"] for m in metas) == sorted(
        [versions.simulated("bgm"), versions.simulated("bgm", "float32")]
    )


def test_make_simulator_passes_the_precision() -> None:
    assert make_simulator(EnvConfig(precision="float32"), [1]).precision == "float32"
    assert make_simulator(EnvConfig(), [1]).precision == "float64"


def test_float32_artifacts_carry_another_version() -> None:
    assert versions.FLOAT32 == kernel.FLOAT32_VERSION
    for sim in versions.SIMULATOR:
        for fn in (versions.simulated, versions.ope_simulation, versions.algorithm1):
            f64, f32 = fn(sim), fn(sim, "float32")
            assert f32 != f64 and versions.FLOAT32 in f32 and versions.FLOAT32 not in f64
            assert fn(sim, "float64") == f64
    env64, env32 = PatternEnvConfig(), PatternEnvConfig(precision="float32")
    assert tg.simulation_code_version(env32) == versions.ope_simulation("bgm", "float32")
    assert tg.simulation_code_version(env64) == versions.ope_simulation("bgm")
    assert calibration_version(CalibrationConfig.for_env(env32)) == versions.simulated("bgm", "float32")
    assert calibration_version(CalibrationConfig.for_env(env64)) == versions.simulated("bgm")
    rl64, rl32 = experiment_config("smoke"), experiment_config("smoke", precision="float32")
    assert algorithm1_version(rl32) == versions.algorithm1(rl32.simulator, "float32") != algorithm1_version(rl64)
    freq32 = FrequencyEnvConfig(precision="float32")
    chunk32, chunk64 = (
        RolloutChunk(e, OpenLoopSpec("frequency", 45.0), 0, 0, 1) for e in (freq32, FrequencyEnvConfig())
    )
    assert rollout_code_version(chunk32) == versions.simulated("bgm", "float32")
    assert rollout_code_version(chunk64) == versions.simulated("bgm")
    for kind in ("xi_beta_calibration", "ope_behaviour_data", "ope_ground_truth", "ope_rl_run", "rollout_chunk"):
        assert any(versions.FLOAT32 in v for v in versions.known_versions(kind)), kind


@pytest.mark.parametrize(
    "make",
    [
        lambda: EnvConfig(precision="float16"),
        lambda: EnvConfig(precision="float32", impl="reference"),
        lambda: versions.simulated("bgm", "double"),
        lambda: experiment_config("smoke", precision="float16"),
        lambda: ob.with_precision(ob.benchmark_config("pattern", "smoke"), "half"),
        lambda: reproduce.reproduce("smoke", precision="float16"),
    ],
)
def test_bad_precision_names_the_parameter(make: Any) -> None:
    with pytest.raises(ValueError, match="precision"):
        make()


def test_bad_precision_on_the_command_line_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        cli.main(["reproduce", "--precision", "float16"])
    assert e.value.code == 2 and "float32" in capsys.readouterr().err


class _Captured(Exception):
    pass


def test_reproduce_flag_reaches_every_simulating_stage(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The stage entry points are replaced by recorders; each stage's environment (and so its ξ_β calibration) is
    float32; every notebook runs with ``precision="float32"`` into ``<figures>/float32/``."""
    seen: dict[str, Any] = {}
    from dbsope import notebooks
    from dbsope.experiments import ope_rl

    def train(problem: str, **kw: Any) -> None:
        seen[f"train_{problem}"] = tr.env_config(problem, kw["training"])

    def evaluate(problem: str, *args: Any, **kw: Any) -> None:
        seen[f"evaluate_{problem}"] = tr.env_config(problem, kw["training"])

    def benchmark(cfg: ob.OPEBenchmarkConfig, *args: Any, **kw: Any) -> None:
        seen[f"ope_{cfg.problem}"] = ob.behaviour_env(cfg, None)
        seen[f"gt_{cfg.problem}"] = ob.ground_truth_env(cfg, None)

    def experiment(cfg: Any, **kw: Any) -> None:
        seen["ope_rl"] = tr.env_config(cfg.problem, training_of(cfg))

    monkeypatch.setattr(tr, "train_controllers", train)
    monkeypatch.setattr(tr, "evaluate_controllers", evaluate)
    monkeypatch.setattr(ob, "run_benchmark", benchmark)
    monkeypatch.setattr(ope_rl, "run_experiment", experiment)
    ran: list[dict[str, Any]] = []

    def run_notebook(nb: Path, **kw: Any) -> Any:
        ran.append(kw)
        return type("Run", (), {"wall_s": 0.0})()

    monkeypatch.setattr(notebooks, "run_notebook", run_notebook)
    monkeypatch.delenv("DBSOPE_FIGURES_DIR", raising=False)
    assert cli.main(["reproduce", "--profile", "smoke", "--precision", "float32", "--data-dir", str(tmp_path)]) == 0
    assert len(ran) == len(notebooks.list_notebooks())
    for kw in ran:
        assert kw["parameters"] == {"precision": "float32"}
        assert Path(kw["figures_dir"]) == paths.figures_dir(None, "smoke") / "float32"
    stages = [f"{stage}_{p}" for stage in ("train", "evaluate", "ope", "gt") for p in ("pattern", "frequency")]
    stages.append("ope_rl")
    assert sorted(seen) == sorted(stages)
    for name, env in seen.items():
        assert env.precision == "float32", name
        assert CalibrationConfig.for_env(env).precision == "float32", name


def test_reproduce_default_keeps_float64(monkeypatch: pytest.MonkeyPatch) -> None:
    for name, cfg in reproduce.stage_configs("paper").items():
        assert "precision" not in json.dumps(to_dict(cfg)), name
    assert all("precision" in json.dumps(to_dict(c)) for c in reproduce.stage_configs("paper", "float32").values())


def test_ope_benchmark_cli_flag_reaches_the_config(monkeypatch: pytest.MonkeyPatch) -> None:
    from dbsope.experiments.ope_benchmark import cli as ob_cli

    def capture(cfg: ob.OPEBenchmarkConfig, *args: Any, **kw: Any) -> None:
        raise _Captured(cfg)

    monkeypatch.setattr(ob_cli, "run_benchmark", capture)
    with pytest.raises(_Captured) as e:
        ob_cli.main(["--problem", "pattern", "--profile", "smoke", "--precision", "float32"])
    cfg = e.value.args[0]
    assert cfg.training.precision == "float32" and ob.behaviour_env(cfg, None).precision == "float32"


def test_smoke_benchmark_writes_float32_versioned_artifacts_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Experiment 5.1 end to end at the smoke profile (synthetic simulator) with float32: every simulated artifact
    carries the float32 version, none the float64 one."""
    monkeypatch.setenv("DBSOPE_DATA_DIR", str(tmp_path))
    cfg = ob.with_precision(ob.benchmark_config("frequency", "smoke"), "float32")
    ob.run_benchmark(cfg, data_dir=tmp_path)
    metas = [(p.parent.parent.name, json.loads(p.read_text())) for p in tmp_path.glob("*/*/" + cache.META_NAME)]
    simulated_kinds = {"ope_behaviour_data", "ope_ground_truth", "xi_beta_calibration"}
    assert simulated_kinds | {"rl_checkpoint"} <= {kind for kind, _ in metas}, sorted({kind for kind, _ in metas})
    for kind, meta in metas:
        if kind in simulated_kinds:
            assert meta["code_version"].split("+")[2] == versions.FLOAT32, (kind, meta["code_version"])
        if kind == "rl_checkpoint":
            assert meta["config"]["env"]["precision"] == "float32"
