"""Edges of dbsope.cache that its mutation run (docs/mutation.md) showed untested: what compute may write, what
meta.json records, each kind of malformed artifact, kinds, the cached-only switch and the staging cleanup.
Messages are matched on the words that name the problem only (the wording may be refined)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from dbsope import cache, versions
from dbsope.cache import ArtifactChecksumError, ArtifactMissing, Cache, CacheError, CacheMiss
from dbsope.config import config_hash
from dbsope.io import ChecksumError


def _write(files: dict[str, bytes], stats: dict | None = None):
    def compute(out: Path):
        for name, data in files.items():
            (out / name).parent.mkdir(parents=True, exist_ok=True)
            (out / name).write_bytes(data)
        return stats

    return compute


def test_meta_records_everything(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    art = store.get_or_compute("edge", {"a": 1}, _write({"x.bin": b"abc", "sub/y.bin": b"hello"}, {"n": 3}))
    meta = json.loads((art.path / "meta.json").read_text())
    assert meta["format"] == cache.FORMAT_VERSION and meta["kind"] == "edge" and meta["key"] == art.key
    assert meta["config"] == {"a": 1} and meta["code_version"] == versions.BASE
    assert meta["files"]["x.bin"]["size"] == 3 and meta["files"]["sub/y.bin"]["size"] == 5
    assert meta["stats"]["n"] == 3 and meta["stats"]["wall_s"] >= 0
    from datetime import datetime

    assert datetime.fromisoformat(meta["created_utc"]).utcoffset().total_seconds() == 0
    assert art.key == config_hash({"a": 1}, versions.BASE, kind="edge") == store.key("edge", {"a": 1})
    assert art.files == ["sub/y.bin", "x.bin"] and art.config == {"a": 1} and art.stats["n"] == 3
    assert store.exists("edge", {"a": 1}) and not store.exists("edge", {"a": 2})
    assert not store.exists("edge", {"a": 1}, code_version="other")
    assert art.read_bytes("sub/y.bin") == b"hello"
    with pytest.raises(KeyError, match=f"artifact edge/{art.key[:12]} has no file 'z.bin'"):
        art.file("z.bin")
    entry = store.manifest()["artifacts"][f"edge/{art.key}"]
    assert set(entry["files"]) == {f"edge/{art.key}/{n}" for n in ("x.bin", "sub/y.bin", "meta.json")}
    assert entry["code_version"] == versions.BASE
    assert store.rebuild_manifest() == store.manifest()


def test_an_explicit_code_version_changes_the_key(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    a = store.get_or_compute("edge", {"a": 1}, _write({"x": b"1"}))
    b = store.get_or_compute("edge", {"a": 1}, _write({"x": b"2"}), code_version="v2")
    assert a.key != b.key and b.meta["code_version"] == "v2"
    assert store.load("edge", {"a": 1}, code_version="v2").read_bytes("x") == b"2"
    assert cache.load("edge", {"a": 1}, data_dir=tmp_path).read_bytes("x") == b"1"


@pytest.mark.parametrize(("files", "words"), [({}, "wrote no files"), ({"meta.json": b"{}"}, "meta.json")])
def test_compute_must_write_plain_files(tmp_path: Path, files: dict, words: str) -> None:
    with pytest.raises(CacheError, match=words):
        Cache(tmp_path).get_or_compute("edge", {"f": sorted(files)}, _write(files))
    assert not list(tmp_path.glob("edge/*/meta.json")), "a refused compute leaves no artifact"


def test_compute_must_not_write_symlinks(tmp_path: Path) -> None:
    def compute(out: Path) -> None:
        (out / "real").write_bytes(b"1")
        os.symlink(out / "real", out / "link")

    with pytest.raises(CacheError, match="non-regular"):
        Cache(tmp_path).get_or_compute("edge", {"s": 1}, compute)


@pytest.mark.parametrize("kind", ["a/b", "", ".hidden", "-x", "a b"])
def test_bad_kinds_are_refused(tmp_path: Path, kind: str) -> None:
    with pytest.raises(ValueError, match="kind"):
        Cache(tmp_path).key(kind, {})


@pytest.mark.parametrize("kind", ["a", "A1", "x_y.z-w", "0k"])
def test_good_kinds(tmp_path: Path, kind: str) -> None:
    assert len(Cache(tmp_path).key(kind, {})) == 64


def test_missing_artifact_and_malformed_meta(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    with pytest.raises(CacheMiss, match="'edge' artifact"):
        store.load("edge", {"a": 1})
    art = store.get_or_compute("edge", {"a": 1}, _write({"x": b"1"}))
    (art.path / "meta.json").write_text("{not json")
    with pytest.raises(CacheError, match="not valid JSON"):
        store.load_key("edge", art.key)
    (art.path / "meta.json").unlink()
    with pytest.raises(CacheError, match="no meta.json"):
        store.load_key("edge", art.key)
    assert store.exists("edge", {"a": 1}) is False


def test_each_artifact_defect_is_named(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    art = store.get_or_compute("edge", {"a": 1}, _write({"x": b"1"}))
    meta_path = art.path / "meta.json"
    good = json.loads(meta_path.read_text())

    def with_meta(**changes) -> list[str]:
        meta_path.write_text(json.dumps({**good, **changes}))
        return store.verify()

    assert any("size does not match" in p for p in with_meta(files={"x": {**good["files"]["x"], "size": 9}}))
    assert any("key does not match" in p for p in with_meta(config={"a": 2}))
    assert any(f"meta says other/{art.key}, stored as edge/{art.key}" in p for p in with_meta(kind="other"))
    meta_path.write_text(json.dumps({**good, "files": {"x": {**good["files"]["x"], "size": 9}}}))
    with pytest.raises(CacheError) as info:
        store.load_key("edge", art.key)
    assert not isinstance(info.value, ChecksumError), "a size defect is not a checksum error"
    meta_path.write_text(json.dumps({**good, "files": {"x": {**good["files"]["x"], "sha256": "0" * 64}}}))
    with pytest.raises(ArtifactChecksumError) as info:
        store.load_key("edge", art.key)
    assert isinstance(info.value, ChecksumError) and isinstance(info.value, CacheError)


def test_fresh_replaces_and_cached_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = Cache(tmp_path)
    store.get_or_compute("edge", {"a": 1}, _write({"x": b"1"}))
    again = store.get_or_compute("edge", {"a": 1}, _write({"x": b"2"}))
    assert again.read_bytes("x") == b"1"
    import tempfile

    with monkeypatch.context() as mp:
        mp.setattr(tempfile, "tempdir", str(tmp_path / "no-such-dir"))  # all staging stays inside data/.tmp
        fresh = store.get_or_compute("edge", {"a": 1}, _write({"x": b"2"}), fresh=True)
    assert fresh.read_bytes("x") == b"2" and store.verify() == []
    monkeypatch.setenv(cache.CACHED_ONLY_ENV, "0")
    assert not cache.cached_only()
    store.get_or_compute("edge", {"a": 2}, _write({"x": b"3"}))
    monkeypatch.setenv(cache.CACHED_ONLY_ENV, "1")
    assert cache.cached_only()
    assert store.get_or_compute("edge", {"a": 2}, _write({"x": b"4"})).read_bytes("x") == b"3"
    with pytest.raises(ArtifactMissing, match="edge"):
        store.get_or_compute("edge", {"a": 3}, _write({"x": b"5"}))
    monkeypatch.setenv(cache.CACHED_ONLY_ENV, "")
    assert not cache.cached_only()


def test_clean_tmp_removes_stale_staging_only(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    store.get_or_compute("edge", {"a": 1}, _write({"x": b"1"}))
    stale = store.tmp_dir / "edge-deadbeef-abc123"
    stale.mkdir(parents=True)
    (store.tmp_dir / "a-file").write_text("x")
    assert store.clean_tmp() == [stale]
    assert not stale.exists() and (store.tmp_dir / "locks").is_dir() and (store.tmp_dir / "a-file").exists()
    assert sorted(p.name for p in store.tmp_dir.iterdir() if p.is_dir()) == ["locks", "pending"]  # the cache's own
    assert store.verify() == []  # .tmp is never taken for an artifact kind


def test_empty_store(tmp_path: Path) -> None:
    store = Cache(tmp_path / "nothing")
    assert store.manifest() == {"format": cache.FORMAT_VERSION, "artifacts": {}}
    assert store.clean_tmp() == []
    for problems in (store.verify(), cache.verify(tmp_path / "nothing")):
        assert len(problems) == 1 and "does not exist" in problems[0] and "nothing" in problems[0]


def test_arrays_round_trip_via_the_shortcuts(tmp_path: Path) -> None:
    def compute(out: Path) -> None:
        cache.save_arrays(out / "a.npz", {"x": np.arange(4)})
        cache.save_json(out / "s.json", {"b": [1, 2]})

    art = cache.get_or_compute("edge", {"z": 1}, compute, data_dir=tmp_path)
    np.testing.assert_array_equal(art.arrays("a.npz")["x"], np.arange(4))
    assert art.json("s.json") == {"b": [1, 2]}


def test_a_compute_that_removed_its_own_staging_dir_still_reports_its_error(tmp_path: Path) -> None:
    import shutil

    def compute(out: Path) -> None:
        shutil.rmtree(out)
        raise RuntimeError("the producer's own error")

    with pytest.raises(RuntimeError, match="the producer's own error"):
        Cache(tmp_path).get_or_compute("edge", {"gone": 1}, compute)
