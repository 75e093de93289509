"""dbsope.cache: round trip, tamper detection, atomicity, concurrent writers, fresh recomputation."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from dbsope import cache
from dbsope.cache import Cache, CacheError, CacheMiss
from dbsope.config import config_hash, to_dict
from dbsope.io import ChecksumError, sha256_file

pytestmark = pytest.mark.timeout(120)
FORK = mp.get_context("fork")


@dataclass(frozen=True)
class ToyConfig:
    n: int
    seed: int = 0


def _compute_toy(cfg: ToyConfig, calls: list[int] | None = None):
    def compute(out: Path) -> dict:
        if calls is not None:
            calls.append(1)
        rng = np.random.default_rng(cfg.seed)
        cache.save_arrays(out / "x.npz", {"x": rng.normal(size=cfg.n), "i": np.arange(cfg.n)})
        cache.save_json(out / "summary.json", {"n": cfg.n})
        (out / "sub").mkdir()
        (out / "sub" / "note.txt").write_text("nested files are part of the artifact\n")
        return {"n_draws": cfg.n}

    return compute


def test_round_trip_and_manifest(tmp_path: Path) -> None:
    store = Cache(tmp_path / "data")
    calls: list[int] = []
    cfg = ToyConfig(n=5, seed=1)
    art = store.get_or_compute("toy", cfg, _compute_toy(cfg, calls))
    again = store.get_or_compute("toy", cfg, _compute_toy(cfg, calls))
    assert len(calls) == 1, "a stored artifact is loaded, not recomputed"
    assert art.key == again.key == config_hash(cfg, cache.default_code_version(), kind="toy")
    assert art.path == tmp_path / "data" / "toy" / art.key
    np.testing.assert_array_equal(again.arrays("x.npz")["x"], np.random.default_rng(1).normal(size=5))
    assert again.json("summary.json") == {"n": 5}
    assert again.files == ["sub/note.txt", "summary.json", "x.npz"]
    assert again.config == to_dict(cfg) and again.meta["kind"] == "toy"
    assert again.stats["n_draws"] == 5 and again.stats["wall_s"] >= 0.0
    meta = json.loads((art.path / "meta.json").read_text())
    assert meta["files"]["x.npz"] == {
        "sha256": sha256_file(art.path / "x.npz"),
        "size": (art.path / "x.npz").stat().st_size,
    }
    manifest = json.loads(store.manifest_path.read_text())
    files = manifest["artifacts"][f"toy/{art.key}"]["files"]
    assert sorted(files) == sorted(f"toy/{art.key}/{n}" for n in ["meta.json", "sub/note.txt", "summary.json", "x.npz"])
    assert all(files[rel]["sha256"] == sha256_file(tmp_path / "data" / rel) for rel in files)
    assert store.verify() == []
    assert cache.load("toy", cfg, data_dir=tmp_path / "data").key == art.key
    with pytest.raises(CacheMiss, match="no 'toy' artifact"):
        store.load("toy", ToyConfig(n=6))


def test_keys_depend_on_kind_config_and_code_version(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    cfg = ToyConfig(n=3)
    keys = {
        store.key("toy", cfg),
        store.key("toy2", cfg),
        store.key("toy", ToyConfig(n=3, seed=1)),
        store.key("toy", cfg, code_version="0.0.9"),
    }
    assert len(keys) == 4
    assert store.key("toy", cfg) == store.key("toy", {"seed": 0, "n": 3})
    with pytest.raises(ValueError, match="artifact kind"):
        store.key("toy/../x", cfg)


def test_default_data_dir_comes_from_env(tmp_path: Path) -> None:
    cfg = ToyConfig(n=2)
    art = cache.get_or_compute("toy", cfg, _compute_toy(cfg))
    assert art.path.is_relative_to(Path(os.environ["DBSOPE_DATA_DIR"]))


def test_npz_is_deterministic_and_pickle_free(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    a = store.get_or_compute("toy", ToyConfig(n=4), _compute_toy(ToyConfig(n=4)))
    b = store.get_or_compute("toy_copy", ToyConfig(n=4), _compute_toy(ToyConfig(n=4)))
    assert a.meta["files"]["x.npz"]["sha256"] == b.meta["files"]["x.npz"]["sha256"]
    with pytest.raises(TypeError, match="dtype object"):
        cache.save_arrays(tmp_path / "bad.npz", {"o": np.array([{}, 1], dtype=object)})


def test_tampering_is_detected(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    cfg = ToyConfig(n=8)
    art = store.get_or_compute("toy", cfg, _compute_toy(cfg))
    target = art.path / "x.npz"
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match=r"x\.npz: sha256 .* does not match the recorded"):
        store.load("toy", cfg)
    problems = store.verify()
    assert any("x.npz" in p and "sha256" in p for p in problems), problems
    with pytest.raises(ChecksumError):
        art.arrays("x.npz")
    (art.path / "stray.bin").write_bytes(b"?")
    (art.path / "summary.json").unlink()
    with pytest.raises(CacheError) as info:
        Cache(tmp_path).load_key("toy", art.key)
    assert "stray.bin: present but not recorded" in str(info.value) and "x.npz: sha256" in str(info.value)
    assert any("summary.json: recorded in meta but missing" in p for p in store.verify())


def test_manifest_and_disk_disagreement_is_reported(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    one = store.get_or_compute("toy", ToyConfig(n=1), _compute_toy(ToyConfig(n=1)))
    store.get_or_compute("toy", ToyConfig(n=2), _compute_toy(ToyConfig(n=2)))
    manifest = store.manifest()
    del manifest["artifacts"][f"toy/{one.key}"]
    store.manifest_path.write_text(json.dumps(manifest))
    assert store.verify() == [f"{one.path} is not in the MANIFEST; {cache.REBUILD_HINT}"]
    with pytest.raises(CacheError, match="is not in .*MANIFEST.json"):
        store.load("toy", ToyConfig(n=1))
    store.rebuild_manifest()
    assert store.verify() == []


def test_exception_inside_compute_leaves_nothing(tmp_path: Path) -> None:
    store = Cache(tmp_path)

    def broken(out: Path) -> None:
        cache.save_arrays(out / "half.npz", {"a": np.zeros(3)})
        raise RuntimeError("simulator diverged")

    with pytest.raises(RuntimeError, match="simulator diverged"):
        store.get_or_compute("toy", ToyConfig(n=1), broken)
    assert not (tmp_path / "toy").exists() or not any((tmp_path / "toy").iterdir())
    assert store.manifest()["artifacts"] == {}
    assert [p.name for p in store.tmp_dir.iterdir()] == ["locks"], "the staging directory is removed"
    with pytest.raises(CacheError, match="wrote no files"):
        store.get_or_compute("toy", ToyConfig(n=1), lambda out: None)
    with pytest.raises(CacheError, match="reserves"):
        store.get_or_compute("toy", ToyConfig(n=1), lambda out: (out / "meta.json").write_text("{}") and None)
    assert store.verify() == []


def test_fresh_recomputes_and_replaces(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    calls: list[int] = []
    cfg = ToyConfig(n=3)
    first = store.get_or_compute("toy", cfg, _compute_toy(cfg, calls))

    def other(out: Path) -> dict:
        calls.append(1)
        cache.save_json(out / "summary.json", {"n": -1})
        return {}

    second = store.get_or_compute("toy", cfg, other, fresh=True)
    assert len(calls) == 2 and second.key == first.key
    assert store.load("toy", cfg).files == ["summary.json"] and store.load("toy", cfg).json("summary.json") == {"n": -1}
    assert sorted(store.manifest()["artifacts"][f"toy/{first.key}"]["files"]) == [
        f"toy/{first.key}/meta.json",
        f"toy/{first.key}/summary.json",
    ]
    assert store.verify() == []


def _writer(root: str, worker: int, count: int) -> None:
    store = Cache(root)
    for i in range(count):
        cfg = ToyConfig(n=2, seed=1000 * worker + i)
        store.get_or_compute("toy", cfg, _compute_toy(cfg))


def test_concurrent_writers_are_all_recorded(tmp_path: Path) -> None:
    """2 processes × 15 artifacts each: every one of the 30 must be on disk and in the MANIFEST."""
    procs = [FORK.Process(target=_writer, args=(str(tmp_path), w, 15)) for w in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    store = Cache(tmp_path)
    assert len(store.manifest()["artifacts"]) == 30
    assert store.verify() == []


def _same_key(root: str, log: str) -> None:
    def compute(out: Path) -> None:
        with open(log, "a") as f:
            f.write("computed\n")
        time.sleep(0.3)
        cache.save_json(out / "v.json", {"v": 1})

    Cache(root).get_or_compute("toy", ToyConfig(n=9), compute)


def test_same_artifact_is_computed_once_across_processes(tmp_path: Path) -> None:
    log = tmp_path / "log.txt"
    procs = [FORK.Process(target=_same_key, args=(str(tmp_path / "data"), str(log))) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    assert log.read_text() == "computed\n"
    assert Cache(tmp_path / "data").load("toy", ToyConfig(n=9)).json("v.json") == {"v": 1}


def _slow_writer(root: str, marker: str) -> None:
    def compute(out: Path) -> None:
        cache.save_arrays(out / "part.npz", {"a": np.zeros(10)})
        Path(marker).write_text("written")
        time.sleep(60)

    Cache(root).get_or_compute("toy", ToyConfig(n=4), compute)


def test_killed_writer_leaves_no_artifact(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    proc = FORK.Process(target=_slow_writer, args=(str(tmp_path / "data"), str(marker)))
    proc.start()
    deadline = time.monotonic() + 30
    while not marker.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(10)
    store = Cache(tmp_path / "data")
    assert not store.exists("toy", ToyConfig(n=4))
    assert store.manifest()["artifacts"] == {}
    assert len(store.clean_tmp()) == 1 and [p.name for p in store.tmp_dir.iterdir()] == ["locks"]
    art = store.get_or_compute("toy", ToyConfig(n=4), _compute_toy(ToyConfig(n=4)))  # the lock died with it
    assert art.files == ["sub/note.txt", "summary.json", "x.npz"] and store.verify() == []


def test_clean_tmp_spares_a_running_compute(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    seen: list[list[Path]] = []

    def compute(out: Path) -> None:
        seen.append(Cache(tmp_path).clean_tmp())  # another handle: the key lock is held, so nothing is removed
        cache.save_json(out / "v.json", [1])

    art = store.get_or_compute("toy-with-dash", ToyConfig(n=1), compute)
    assert seen == [[]] and art.json("v.json") == [1]


def test_cached_only_mode_refuses_to_compute(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """DBSOPE_CACHED_ONLY=1: a stored artifact loads, a missing one raises ArtifactMissing and computes nothing."""
    from dbsope.cache import ArtifactMissing, Cache

    store = Cache(tmp_path)
    calls = []

    def compute(out):  # type: ignore[no-untyped-def]
        calls.append(1)
        (out / "x.txt").write_text("x")

    store.get_or_compute("demo", {"a": 1}, compute)
    monkeypatch.setenv("DBSOPE_CACHED_ONLY", "1")
    assert store.get_or_compute("demo", {"a": 1}, compute).file("x.txt").read_text() == "x"
    with pytest.raises(ArtifactMissing, match="demo/"):
        store.get_or_compute("demo", {"a": 2}, compute)
    assert calls == [1] and not store.exists("demo", {"a": 2})


def _train_once(data: str, start: mp.synchronize.Barrier, out: mp.Queue) -> None:
    import torch

    from dbsope.agents import training as tr

    torch.set_num_threads(1)
    synth = tr.TrainingConfig(n_episodes=2, horizon=4, simulator="synthetic", xi_beta_mv2=5.0)
    name = tr.config_names("frequency")[0]
    start.wait(30)
    runs = tr.train_controllers("frequency", [name], seed=3, training=synth, data_dir=data)
    out.put(runs[name].resumed_from)


def test_two_identical_training_runs_train_once(tmp_path: Path) -> None:
    """Two processes start the same ``rl_checkpoint`` training at once: one trains both episodes, the other waits
    for its run lock and then finds the run finished (resumed from episode 2, nothing retrained)."""
    start, out = FORK.Barrier(2), FORK.Queue()
    procs = [FORK.Process(target=_train_once, args=(str(tmp_path), start, out)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0]
    assert sorted(out.get(timeout=5) for _ in procs) == [0, 2]
    assert Cache(tmp_path).verify() == []
