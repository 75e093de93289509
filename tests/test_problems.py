"""The ControlProblem seam (``dbsope.problems``) and the shared step loop (``dbsope.envs.step_loop``), issue 17."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from dbsope import paths
from dbsope.agents import FixedPattern, PeriodicFrequency, evenly_spaced_pattern
from dbsope.envs import FrequencyEnvConfig, PatternEnvConfig, RewardConfig
from dbsope.envs.step_loop import run_episodes
from dbsope.problems import FREQUENCY, PATTERN, PROBLEM_NAMES, control_problem, problem_of

REWARD = RewardConfig(xi_e=0.1, xi_beta_mv2=5.0)
CONFIGS = {
    "pattern": PatternEnvConfig(simulator="synthetic", horizon=4, reward=REWARD),
    "frequency": FrequencyEnvConfig(simulator="synthetic", horizon=4, reward=REWARD),
}


def test_lookup_names_the_parameter_and_the_allowed_values() -> None:
    assert PROBLEM_NAMES == ("pattern", "frequency")
    assert control_problem("pattern") is PATTERN and control_problem("frequency") is FREQUENCY
    for bad in ("Pattern", "", None, 3):
        with pytest.raises(ValueError, match=r"problem must be one of \['pattern', 'frequency'\]"):
            control_problem(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", PROBLEM_NAMES)
def test_problem_of_its_config_and_env_is_itself(name: str) -> None:
    problem = control_problem(name)
    env = problem.make_env(CONFIGS[name])
    assert problem_of(CONFIGS[name]) is problem and problem_of(env) is problem
    assert env.problem == name and env.kind == problem.kind
    other = CONFIGS["frequency" if name == "pattern" else "pattern"]
    with pytest.raises(TypeError, match=problem.config_class.__name__):
        problem.make_env(other)


def test_problem_of_rejects_other_configs() -> None:
    with pytest.raises(TypeError, match="PatternEnvConfig, FrequencyEnvConfig"):
        problem_of(RewardConfig())  # type: ignore[arg-type]


def test_pattern_executes_the_top_k_projection_of_its_scores() -> None:
    cfg = CONFIGS["pattern"]
    scores = np.random.default_rng(0).standard_normal((3, cfg.n_slots)).astype(np.float32)
    executed = PATTERN.executed_actions(cfg, scores)
    assert executed.dtype == np.int8 and executed.shape == (3, 200)
    assert np.all(executed.sum(axis=1) == cfg.n_pulses)
    top = np.argsort(-scores, axis=1, kind="stable")[:, : cfg.n_pulses]
    assert all(set(np.flatnonzero(executed[b])) == set(top[b]) for b in range(3))
    onsets = PATTERN.stimulus(cfg, executed)["pulse_onsets_ms"]
    np.testing.assert_array_equal(onsets[0], np.flatnonzero(executed[0]) * cfg.slot_ms)
    assert PATTERN.kind == "scores" and PATTERN.action_dtype is np.float32 and PATTERN.logs_executed_actions()


def test_frequency_executes_its_indices() -> None:
    cfg = CONFIGS["frequency"]
    executed = FREQUENCY.executed_actions(cfg, np.array([0, 3, 12], dtype=np.int32))
    assert executed.dtype == np.int64 and executed.tolist() == [0, 3, 12]
    assert FREQUENCY.stimulus(cfg, executed)["dbs_hz"].tolist() == [0.0, 45.0, 180.0]
    assert FREQUENCY.kind == "discrete" and FREQUENCY.action_dtype is np.int64 and not FREQUENCY.logs_executed_actions()


def test_reward_bound_and_exploration_checks() -> None:
    assert PATTERN.reward_bound(CONFIGS["pattern"]) == 1.0
    assert FREQUENCY.reward_bound(CONFIGS["frequency"]) == pytest.approx(1.0 + 0.002 * 180)
    FREQUENCY.check_exploration(1.0)
    PATTERN.check_exploration(0.3)
    with pytest.raises(ValueError, match="epsilon"):
        FREQUENCY.check_exploration(1.5)
    with pytest.raises(ValueError, match="sigma"):
        PATTERN.check_exploration(0.0)


@pytest.mark.parametrize("name", PROBLEM_NAMES)
def test_agent_factory_and_model_encoding_fit_the_problem(name: str) -> None:
    problem = control_problem(name)
    config_name = problem.config_names()[0]
    agent = problem.make_agent(problem.agent_config(config_name), (0.1, 5.0), np.random.SeedSequence(0))
    assert agent.policy("target").kind == problem.kind
    with pytest.raises(ValueError, match=config_name):
        problem.agent_config(config_name + "x")
    enc = problem.model_action_encoding(CONFIGS[name])
    assert enc.dim == (200 if name == "pattern" else 13)


@pytest.mark.parametrize("name", PROBLEM_NAMES)
def test_step_loop_records_policy_and_executed_actions(name: str) -> None:
    problem = control_problem(name)
    env = problem.make_env(CONFIGS[name])
    policy = (
        FixedPattern(evenly_spaced_pattern(), n_pulses=90, sigma=0.2) if name == "pattern" else PeriodicFrequency(45.0)
    )
    rng = np.random.default_rng(1)
    seen: list[np.ndarray] = []
    rec = run_episodes(env, [3, 4], lambda s: policy.act(s, rng), 3, lambda s, a, res: seen.append(a))
    assert len(seen) == 3 and rec.rewards.shape == (2, 3) and rec.states.dtype == np.float32
    assert rec.actions.dtype == problem.action_dtype
    for t in range(3):
        np.testing.assert_array_equal(rec.actions[:, t], seen[t])
        np.testing.assert_array_equal(rec.env_actions[:, t], problem.executed_actions(env.config, seen[t]))
    np.testing.assert_array_equal(rec.states[:, 1:], rec.next_states[:, :-1])
    pulses = problem.pulses_per_window(env.config, rec.actions, rec.env_actions)
    expected = rec.n_pulses if name == "pattern" else np.full((2, 3), 90.0)  # 45 Hz × 2 s, nominal
    np.testing.assert_array_equal(pulses, expected)
    assert rec.env_s > 0 and rec.agent_s > 0


EXPERIMENTS = paths.repo_root() / "dbsope" / "experiments"
SEAM_MODULES = ["problems.py", "envs", "agents", "evaluation", *[p.name for p in EXPERIMENTS.glob("ope_rl*.py")]]


def _seam_files() -> list[Path]:
    root = paths.repo_root() / "dbsope"
    files: list[Path] = []
    for m in SEAM_MODULES:
        p = root / m if (root / m).exists() else root / "experiments" / m
        files += sorted(p.rglob("*.py")) if p.is_dir() else [p]
    return files


@pytest.mark.parametrize("path", _seam_files(), ids=lambda p: str(p.relative_to(paths.repo_root())))
def test_no_private_names_of_other_modules(path: Path) -> None:
    """No ``module._name`` of an imported dbsope module and no ``from dbsope.x import _name`` (e.g. the former
    ``training._TORCH``)."""
    tree = ast.parse(path.read_text())
    aliases = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("dbsope"):
            bad = [a.name for a in node.names if a.name.startswith("_")]
            assert not bad, f"{path.name} imports private {bad} from {node.module}"
            aliases |= {a.asname or a.name for a in node.names}
        elif isinstance(node, ast.Import):
            aliases |= {(a.asname or a.name).split(".")[0] for a in node.names if a.name.startswith("dbsope")}
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases:
            assert not (node.attr.startswith("_") and not node.attr.startswith("__")), (
                f"{path.name}: {node.value.id}.{node.attr}"
            )


@pytest.mark.parametrize("path", _seam_files(), ids=lambda p: str(p.relative_to(paths.repo_root())))
def test_seam_modules_stay_small(path: Path) -> None:
    assert len(path.read_text().splitlines()) <= 450, f"{path.name} has more than 450 lines"
