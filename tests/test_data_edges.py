"""Edges of dbsope.data (the logged-trajectory schema, ope.md §1) that its mutation run (docs/mutation.md) showed
untested: exact messages naming the field, the bounds that are accepted, slicing and concatenation details, and
what the sidecar records."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from dbsope.data import SCHEMA_VERSION, Trajectories, sidecar_path


def _traj(n: int = 6, T: int = 4, kind: str = "discrete") -> Trajectories:
    rng = np.random.default_rng(1)
    s = rng.normal(size=(n, T + 1, 2, 3)).astype(np.float32)
    actions = rng.integers(0, 5, (n, T)) if kind == "discrete" else rng.normal(size=(n, T, 8)).astype(np.float32)
    env = None if kind == "discrete" else (rng.random((n, T, 8)) < 0.5).astype(np.int8)
    return Trajectories(
        states=s[:, :-1],
        actions=actions,
        rewards=rng.normal(size=(n, T)),
        next_states=s[:, 1:],
        behavior_logp=np.log(rng.uniform(0.1, 1, (n, T))),
        policy_ids=np.array([0, 0, 1, 1, 1, 0])[:n],
        seeds=np.arange(100, 100 + n),
        gamma=0.5,
        kind=kind,
        env_actions=env,
        meta={"note": "edge"},
    )


def _raises(msg: str, **changes) -> None:
    with pytest.raises(ValueError, match="^" + re.escape(msg) + "$"):
        dataclasses.replace(_traj(), **changes)


def test_messages_name_the_field() -> None:
    t = _traj()
    _raises("rewards must have shape (n_episodes, T), got (4,)", rewards=t.rewards[0])
    _raises("kind must be 'discrete' or 'scores', got 'bogus'", kind="bogus")
    _raises("gamma must be in [0, 1], got -0.1", gamma=-0.1)
    _raises("gamma must be in [0, 1], got 1.5", gamma=1.5)
    _raises("states must start with (n_episodes, T) = (6, 4), got (6, 3, 2, 3)", states=t.states[:, :3])
    _raises("next_states must start with (n_episodes, T) = (6, 4), got (5, 4, 2, 3)", next_states=t.next_states[:5])
    _raises("behavior_logp must start with (n_episodes, T) = (6, 4), got (6, 2)", behavior_logp=t.behavior_logp[:, :2])
    _raises("actions must start with (n_episodes, T) = (6, 4), got (6,)", actions=t.actions[:, 0])
    _raises("states (6, 4, 2, 2) and next_states (6, 4, 2, 3) differ", states=t.states[..., :2])
    _raises("discrete actions must have shape (n, T), got (6, 4, 1)", actions=t.actions[..., None])
    _raises("score actions must have shape (n, T, D), got (6, 4)", kind="scores")
    _raises("policy_ids must have shape (n_episodes,) = (6,), got (2,)", policy_ids=t.policy_ids[:2])
    _raises("seeds must have shape (n_episodes,) = (6,), got (6, 1)", seeds=t.seeds[:, None])
    _raises("env_actions must start with (6, 4), got (2, 4, 8)", env_actions=np.zeros((2, 4, 8), np.int8))


def test_bounds_that_are_accepted() -> None:
    t = _traj()
    for g in (0.0, 1.0):
        assert dataclasses.replace(t, gamma=g).gamma == g
    one = _traj(n=1, T=1)
    assert (one.n_episodes, one.horizon, one.n_transitions, one.state_shape) == (1, 1, 1, (2, 3))
    s = _traj(kind="scores")
    np.testing.assert_array_equal(s.executed_actions, s.env_actions)
    np.testing.assert_array_equal(t.executed_actions, t.actions)


def test_select_and_first_k_per_policy() -> None:
    t = _traj(kind="scores")
    sel = t.select([4, 1])
    np.testing.assert_array_equal(sel.seeds, [104, 101])
    np.testing.assert_array_equal(sel.env_actions, t.env_actions[[4, 1]])
    np.testing.assert_array_equal(t.select(slice(2, 4)).rewards, t.rewards[2:4])
    first = t.first_k_per_policy(3)  # policy 0: episodes 0, 1, 5; policy 1: 2, 3, 4
    np.testing.assert_array_equal(first.seeds, t.seeds)
    np.testing.assert_array_equal(t.first_k_per_policy(1).seeds, [100, 102])
    np.testing.assert_array_equal(t.first_k_per_policy(2).seeds, [100, 101, 102, 103])
    with pytest.raises(ValueError, match=r"^k must be >= 1, got 0$"):
        t.first_k_per_policy(0)
    with pytest.raises(ValueError, match=r"^k=4 exceeds the 3 episodes logged for behaviour policy 0$"):
        t.first_k_per_policy(4)


def test_episode_returns_with_and_without_gamma() -> None:
    t = _traj()
    np.testing.assert_allclose(t.episode_returns(), t.rewards @ (0.5 ** np.arange(4)))
    np.testing.assert_allclose(t.episode_returns(0.9), t.rewards @ (0.9 ** np.arange(4)))
    np.testing.assert_allclose(t.episode_returns(0.0), t.rewards[:, 0])


def test_concatenate() -> None:
    a, b = _traj(), _traj().select([0, 2])
    c = Trajectories.concatenate([a, b])
    np.testing.assert_array_equal(c.seeds, np.concatenate([a.seeds, b.seeds]))
    assert Trajectories.concatenate([a]).n_episodes == 6
    with pytest.raises(ValueError, match=r"^parts must hold at least one Trajectories$"):
        Trajectories.concatenate([])
    for other in (
        dataclasses.replace(a, gamma=0.9),
        _traj(T=3),
        dataclasses.replace(a, states=a.states[..., :2], next_states=a.next_states[..., :2]),
    ):
        with pytest.raises(ValueError, match=r"^all parts must share horizon, gamma, kind and state shape$"):
            Trajectories.concatenate([a, other])
    s = _traj(kind="scores")
    with pytest.raises(ValueError, match=r"^either every part logs env_actions or none does$"):
        Trajectories.concatenate([s, dataclasses.replace(s, env_actions=None)])
    cs = Trajectories.concatenate([s, s])
    np.testing.assert_array_equal(cs.env_actions, np.concatenate([s.env_actions, s.env_actions]))


def test_save_suffix_and_sidecar(tmp_path: Path) -> None:
    t = _traj()
    path = t.save(tmp_path / "data.bin", config={"a": 1}, units={"rewards": "1"})
    assert path == tmp_path / "data.npz" and path.is_file()
    side = json.loads(sidecar_path(path).read_text())
    assert sidecar_path(path) == tmp_path / "data.npz.json"
    assert side["schema_version"] == SCHEMA_VERSION and side["gamma"] == 0.5 and side["kind"] == "discrete"
    assert (side["n_episodes"], side["horizon"]) == (6, 4)
    assert side["config"] == {"a": 1} and side["units"] == {"rewards": "1"} and side["meta"] == {"note": "edge"}
    assert len(side["sha256"]) == 64
    back = Trajectories.load(path)
    assert back.meta == {"note": "edge"} and back.env_actions is None
    side["schema_version"] = SCHEMA_VERSION + 1
    sidecar_path(path).write_text(json.dumps(side))
    with pytest.raises(ValueError, match=re.escape(f"schema_version {SCHEMA_VERSION + 1} != {SCHEMA_VERSION}")):
        Trajectories.load(path)
    plain = t.save(tmp_path / "plain.npz")
    side = json.loads(sidecar_path(plain).read_text())
    assert side["config"] == {} and side["units"] == {}


def test_first_k_per_policy_of_three_policies() -> None:
    """Episodes of policies 2, 0, 1, 0, 2, 1, 0: the first of each are episodes 1 (policy 0), 2 (policy 1) and 0
    (policy 2); the first two of each are all but the last; a third of policy 1 or 2 does not exist."""
    a = _traj()
    t = Trajectories.concatenate([a, a.select([0])])
    t = dataclasses.replace(t, policy_ids=np.array([2, 0, 1, 0, 2, 1, 0]), seeds=np.arange(100, 107))
    np.testing.assert_array_equal(t.first_k_per_policy(1).seeds, [100, 101, 102])
    np.testing.assert_array_equal(t.first_k_per_policy(2).seeds, [100, 101, 102, 103, 104, 105])
    with pytest.raises(ValueError, match=r"^k=3 exceeds the 2 episodes logged for behaviour policy 1$"):
        t.first_k_per_policy(3)


def test_sidecar_records_the_package_version(tmp_path: Path) -> None:
    import dbsope

    path = _traj().save(tmp_path / "v.npz")
    assert json.loads(sidecar_path(path).read_text())["code_version"] == dbsope.__version__


def test_a_sidecar_without_meta_loads_with_empty_meta(tmp_path: Path) -> None:
    """Sidecars written before ``meta`` was recorded load with ``meta == {}``."""
    path = _traj().save(tmp_path / "old.npz")
    side = json.loads(sidecar_path(path).read_text())
    del side["meta"]
    sidecar_path(path).write_text(json.dumps(side))
    assert Trajectories.load(path).meta == {}
