"""The logged-trajectory schema of dbsope/data.py (ope.md §1): persistence, checksums, slicing, shape errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from dbsope.data import Trajectories, sidecar_path
from dbsope.io import ChecksumError


def _traj(n: int = 6, T: int = 4, kind: str = "discrete", seed: int = 0) -> Trajectories:
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, T + 1, 2, 3)).astype(np.float32)
    actions = rng.integers(0, 5, (n, T)) if kind == "discrete" else rng.normal(size=(n, T, 8)).astype(np.float32)
    env = None if kind == "discrete" else (rng.random((n, T, 8)) < 0.5).astype(np.int8)
    return Trajectories(
        states=s[:, :-1],
        actions=actions,
        rewards=rng.normal(size=(n, T)),
        next_states=s[:, 1:],
        behavior_logp=np.log(rng.uniform(0.1, 1, (n, T))),
        policy_ids=np.arange(n) % 2,
        seeds=np.arange(100, 100 + n),
        gamma=0.5,
        kind=kind,
        env_actions=env,
        meta={"note": "test"},
    )


@pytest.mark.parametrize("kind", ["discrete", "scores"])
def test_save_load_round_trip(tmp_path: Path, kind: str) -> None:
    t = _traj(kind=kind)
    path = t.save(tmp_path / "d", config={"a": 1}, units={"rewards": "1"})
    assert path.suffix == ".npz"
    side = json.loads(sidecar_path(path).read_text())
    assert side["config"] == {"a": 1} and side["kind"] == kind and side["n_episodes"] == 6
    u = Trajectories.load(path)
    for f in ("states", "actions", "rewards", "next_states", "behavior_logp", "policy_ids", "seeds"):
        np.testing.assert_array_equal(getattr(u, f), getattr(t, f))
        assert getattr(u, f).dtype == getattr(t, f).dtype
    assert (u.gamma, u.kind, u.meta) == (t.gamma, t.kind, t.meta)
    if kind == "scores":
        np.testing.assert_array_equal(u.env_actions, t.env_actions)
    else:
        assert u.env_actions is None
    # deterministic bytes: the same data saves to the same payload
    p2 = t.save(tmp_path / "e")
    assert path.read_bytes() == p2.read_bytes()


def test_sha_mismatch_raises(tmp_path: Path) -> None:
    path = _traj().save(tmp_path / "d.npz")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match="sha256"):
        Trajectories.load(path)


def test_schema_version_checked(tmp_path: Path) -> None:
    path = _traj().save(tmp_path / "d.npz")
    side = json.loads(sidecar_path(path).read_text())
    side["schema_version"] = 99
    sidecar_path(path).write_text(json.dumps(side))
    with pytest.raises(ValueError, match="schema_version"):
        Trajectories.load(path)


def test_first_k_per_policy_and_select() -> None:
    t = _traj(n=7)  # policy ids 0,1,0,1,0,1,0
    k2 = t.first_k_per_policy(2)
    np.testing.assert_array_equal(k2.seeds, [100, 101, 102, 103])
    np.testing.assert_array_equal(k2.policy_ids, [0, 1, 0, 1])
    np.testing.assert_array_equal(k2.states, t.states[:4])
    with pytest.raises(ValueError, match="exceeds"):
        t.first_k_per_policy(4)
    with pytest.raises(ValueError, match="k must be"):
        t.first_k_per_policy(0)
    assert t.select([3, 1]).seeds.tolist() == [103, 101]
    both = Trajectories.concatenate([t.select([0]), t.select([1, 2])])
    np.testing.assert_array_equal(both.seeds, [100, 101, 102])
    assert t.n_transitions == 28 and t.state_shape == (2, 3) and t.horizon == 4


def test_episode_returns() -> None:
    t = _traj()
    np.testing.assert_allclose(t.episode_returns(), t.rewards @ (0.5 ** np.arange(4)))
    np.testing.assert_allclose(t.episode_returns(gamma=1.0), t.rewards.sum(1))


def test_shape_errors() -> None:
    t = _traj()
    with pytest.raises(ValueError, match="rewards must have shape"):
        dataclasses.replace(t, rewards=t.rewards[0])
    with pytest.raises(ValueError, match="behavior_logp must start"):
        dataclasses.replace(t, behavior_logp=t.behavior_logp[:, :2])
    with pytest.raises(ValueError, match="next_states"):
        dataclasses.replace(t, next_states=t.next_states[..., :2])
    with pytest.raises(ValueError, match="discrete actions"):
        dataclasses.replace(t, actions=t.actions[..., None])
    with pytest.raises(ValueError, match="policy_ids"):
        dataclasses.replace(t, policy_ids=t.policy_ids[:2])
    with pytest.raises(ValueError, match="kind"):
        dataclasses.replace(t, kind="bogus")
    with pytest.raises(ValueError, match="gamma"):
        dataclasses.replace(t, gamma=2.0)
    with pytest.raises(ValueError, match="env_actions"):
        dataclasses.replace(t, env_actions=np.zeros((2, 4, 8), np.int8))
    with pytest.raises(ValueError, match="score actions"):
        dataclasses.replace(t, kind="scores")
    with pytest.raises(ValueError, match="share"):
        Trajectories.concatenate([t, dataclasses.replace(t, gamma=0.9)])
