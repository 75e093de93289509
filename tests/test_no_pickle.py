"""No load ever unpickles (issue 23, item 4): a stored file that needs pickle is refused, even with a valid checksum.

Each payload below holds an object whose unpickling would call ``_record`` (through ``__reduce__``); the files are
stored the regular way, so their recorded sha256 is correct and only the no-pickle rule stands between the file and
code execution. Must catch ``np.load(..., allow_pickle=True)`` and ``torch.load(..., weights_only=False)``.
"""

from __future__ import annotations

import io
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from dbsope import cache
from dbsope.data import Trajectories, sidecar_path
from dbsope.io import atomic_write_bytes, atomic_write_json, sha256_bytes

CALLS: list[str] = []


def _record(tag: str) -> str:
    CALLS.append(tag)
    return tag


class Payload:
    """Unpickling an instance runs ``_record`` — what a hostile file would do with a worse function."""

    def __init__(self, tag: str) -> None:
        self.tag = tag

    def __reduce__(self):
        return (_record, (self.tag,))


@pytest.fixture(autouse=True)
def _no_calls():
    CALLS.clear()
    yield
    assert CALLS == [], f"a load unpickled and ran code: {CALLS}"


def _object_npz() -> bytes:
    buf = io.BytesIO()
    np.savez(buf, x=np.array([Payload("npz"), 1], dtype=object))  # np.savez pickles object arrays
    return buf.getvalue()


def _torch_bytes(obj: object) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _artifact(name: str, data: bytes) -> cache.Artifact:
    def compute(out: Path) -> None:
        (out / name).write_bytes(data)

    return cache.get_or_compute("no_pickle_probe", {"file": name}, compute)


def test_cache_artifact_refuses_object_npz() -> None:
    art = _artifact("arrays.npz", _object_npz())
    assert art.read_bytes("arrays.npz")  # the checksum is valid: only the pickle rule refuses the load
    with pytest.raises(ValueError, match="allow_pickle"):
        art.arrays("arrays.npz")
    assert not cache.verify(), "the artifact itself is sound"


def test_trajectories_refuse_object_npz(tmp_path: Path) -> None:
    """A dataset whose payload needs pickle, with a sidecar recording its true sha256."""
    good = Trajectories(
        states=np.zeros((1, 2, 2), np.float32),
        actions=np.zeros((1, 2), np.int64),
        rewards=np.zeros((1, 2)),
        next_states=np.zeros((1, 2, 2), np.float32),
        behavior_logp=np.zeros((1, 2)),
        policy_ids=np.zeros(1, np.int64),
        seeds=np.zeros(1, np.int64),
        gamma=0.9,
        kind="discrete",
    )
    path = good.save(tmp_path / "d.npz")
    buf = io.BytesIO()
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["policy_ids"] = np.array([Payload("trajectories")], dtype=object)
    np.savez(buf, **arrays)
    payload = buf.getvalue()
    atomic_write_bytes(path, payload)
    side = json.loads(sidecar_path(path).read_text())
    side["sha256"] = sha256_bytes(payload)
    atomic_write_json(sidecar_path(path), side)
    with pytest.raises(ValueError, match="allow_pickle"):
        Trajectories.load(path)


def test_policy_weights_refuse_custom_class() -> None:
    """A cached controller's policy.pt holding a custom class (agents.training loads it weights-only)."""
    from dbsope.agents import training as tr

    art = _artifact("policy.pt", _torch_bytes({"w": torch.zeros(2), "evil": Payload("policy.pt")}))
    assert art.read_bytes("policy.pt")
    with pytest.raises(pickle.UnpicklingError):
        tr.load_weights(art)


def test_torch_loads_of_checkpoints_refuse_custom_class(tmp_path: Path) -> None:
    """The DL-MDP checkpoint and the Algorithm-1 resume state: both torch.load(weights_only=True)."""
    from dbsope.experiments import ope_rl
    from dbsope.ope import dlmdp

    path = tmp_path / "ckpt.pt"
    atomic_write_bytes(path, _torch_bytes({"format": "x", "evil": Payload("checkpoint")}))
    with pytest.raises(pickle.UnpicklingError):
        dlmdp.load_checkpoint(path)
    with pytest.raises(pickle.UnpicklingError):
        ope_rl.load_resume(path, None)  # type: ignore[arg-type]


def test_plain_tensors_still_load() -> None:
    """The refusal is specific: a weights-only payload from the same path loads."""
    from dbsope.agents import training as tr

    art = _artifact("policy.pt", _torch_bytes({"w": torch.arange(3.0)}))
    assert torch.equal(tr.load_weights(art)["w"], torch.arange(3.0))
