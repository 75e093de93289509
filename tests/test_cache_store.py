"""The store's protocol that the full mutation run of dbsope.cache (docs/mutation.md) showed untested by the cache
tests: healing an install interrupted between its rename and its MANIFEST record (and leaving it to whoever holds
the key lock), the MANIFEST lock, ``rebuild_manifest_report``, the module shortcuts and the error messages.

Locks are taken here directly with ``fcntl`` on the files the cache documents (``data/.tmp/locks/<name>.lock``,
the key lock ``<kind>-<key>``, the MANIFEST lock ``MANIFEST``), as another process would hold them.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from dbsope import cache
from dbsope.cache import Cache, CacheError, CacheMiss

WAIT_S = 1.0
"""How long a call must stay blocked on a held lock to count as waiting for it."""


def _write(payload: bytes, calls: list[int] | None = None):
    def compute(out: Path) -> None:
        if calls is not None:
            calls.append(1)
        (out / "x.bin").write_bytes(payload)

    return compute


@contextlib.contextmanager
def _held(store: Cache, name: str) -> Iterator[None]:
    path = store.root / ".tmp" / "locks" / f"{name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _manifest_on_disk(store: Cache) -> dict:
    return json.loads((store.root / "MANIFEST.json").read_text())


def _interrupt_record(store: Cache, kind: str, key: str) -> dict:
    """Make ``kind/key`` look like an install killed after its rename: no MANIFEST entry, a pending mark.
    Returns the entry it had."""
    manifest = _manifest_on_disk(store)
    entry = manifest["artifacts"].pop(f"{kind}/{key}")
    (store.root / "MANIFEST.json").write_text(json.dumps(manifest))
    mark = store.root / ".tmp" / "pending" / f"{kind}-{key}"
    mark.parent.mkdir(parents=True, exist_ok=True)
    mark.touch()
    return entry


def test_load_heals_an_interrupted_install_unless_another_process_holds_its_key(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    art = store.get_or_compute("heal", {"a": 1}, _write(b"1"))
    entry = _interrupt_record(store, "heal", art.key)
    mark = tmp_path / ".tmp" / "pending" / f"heal-{art.key}"
    with _held(store, f"heal-{art.key}"):
        loaded = store.load("heal", {"a": 1})  # the holder is installing it: served, not recorded behind its back
        assert loaded.read_bytes("x.bin") == b"1" and loaded.kind == "heal" and loaded.key == art.key
        assert f"heal/{art.key}" not in _manifest_on_disk(store)["artifacts"] and mark.exists()
    healed = store.load("heal", {"a": 1})
    assert healed.read_bytes("x.bin") == b"1"
    assert _manifest_on_disk(store)["artifacts"] == {f"heal/{art.key}": entry}
    assert not mark.exists() and store.verify() == []


def test_get_or_compute_heals_an_interrupted_install_without_recomputing(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    calls: list[int] = []
    art = store.get_or_compute("heal", {"a": 1}, _write(b"1", calls))
    entry = _interrupt_record(store, "heal", art.key)
    again = cache.get_or_compute("heal", {"a": 1}, _write(b"2", calls), data_dir=tmp_path)
    assert again.read_bytes("x.bin") == b"1" and calls == [1]
    assert _manifest_on_disk(store)["artifacts"] == {f"heal/{art.key}": entry} and store.verify() == []


def test_an_unlisted_artifact_without_a_pending_mark_is_an_error(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    art = store.get_or_compute("heal", {"a": 1}, _write(b"1"))
    _interrupt_record(store, "heal", art.key)
    (tmp_path / ".tmp" / "pending" / f"heal-{art.key}").unlink()
    with pytest.raises(CacheError, match=rf"{art.path} is not in {tmp_path / 'MANIFEST.json'} \(the MANIFEST was"):
        store.load("heal", {"a": 1})


def test_an_edited_manifest_entry_is_named(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    art = store.get_or_compute("heal", {"a": 1}, _write(b"1"))
    manifest = _manifest_on_disk(store)
    manifest["artifacts"][f"heal/{art.key}"]["code_version"] = "edited"
    (tmp_path / "MANIFEST.json").write_text(json.dumps(manifest))
    with pytest.raises(CacheError, match=rf"{art.path} does not match its entry in {tmp_path / 'MANIFEST.json'}"):
        store.load("heal", {"a": 1})


def _blocked_while_held(store: Cache, lock: str, call) -> tuple[bool, threading.Thread, list]:  # type: ignore[no-untyped-def]
    out: list = []
    thread = threading.Thread(target=lambda: out.append(call()), daemon=True)
    with _held(store, lock):
        thread.start()
        thread.join(WAIT_S)
        blocked = thread.is_alive()
    thread.join(60.0)
    return blocked, thread, out


def test_recording_waits_for_the_manifest_lock(tmp_path: Path) -> None:
    """A MANIFEST update made while another process holds the MANIFEST lock waits for it (no lost entries)."""
    store = Cache(tmp_path)
    store.get_or_compute("lock", {"a": 0}, _write(b"0"))  # creates the MANIFEST and the lock directory
    blocked, thread, out = _blocked_while_held(
        store, "MANIFEST", lambda: store.get_or_compute("lock", {"a": 1}, _write(b"1"))
    )
    assert blocked, f"get_or_compute finished within {WAIT_S} s while the MANIFEST lock was held"
    assert not thread.is_alive() and out[0].read_bytes("x.bin") == b"1" and store.verify() == []


def test_rebuild_waits_for_the_manifest_lock(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    store.get_or_compute("lock", {"a": 0}, _write(b"0"))
    blocked, thread, out = _blocked_while_held(store, "MANIFEST", store.rebuild_manifest_report)
    assert blocked, f"rebuild_manifest_report finished within {WAIT_S} s while the MANIFEST lock was held"
    assert not thread.is_alive() and out[0][1] == []


def test_rebuild_manifest_report(tmp_path: Path) -> None:
    """Two artifacts that do not verify (a corrupted file, a missing meta.json file entry) are left out, each
    named; every good one (sorted before, between and after them) is listed; the pending marks of the listed
    ones are removed, that of a left-out one is kept; the MANIFEST is written in its format."""
    store = Cache(tmp_path)
    arts = {name: store.get_or_compute(name, {"a": 1}, _write(name.encode())) for name in ("a", "b", "c", "d", "e")}
    (arts["b"].path / "x.bin").write_bytes(b"corrupted")
    (arts["d"].path / "x.bin").unlink()
    pending = tmp_path / ".tmp" / "pending"
    pending.mkdir(parents=True, exist_ok=True)
    for name in ("a", "b", "e"):
        (pending / f"{name}-{arts[name].key}").touch()
    manifest, problems = store.rebuild_manifest_report()
    assert sorted(manifest["artifacts"]) == [f"{n}/{arts[n].key}" for n in ("a", "c", "e")]
    assert len(problems) == 2
    assert problems[0].startswith(f"left out b/{arts['b'].key}: ") and "sha256" in problems[0]
    assert problems[1].startswith(f"left out d/{arts['d'].key}: ") and "x.bin" in problems[1]
    assert _manifest_on_disk(store) == manifest == {"format": cache.FORMAT_VERSION, "artifacts": manifest["artifacts"]}
    assert sorted(p.name for p in pending.iterdir()) == [f"b-{arts['b'].key}"]
    assert store.rebuild_manifest() == manifest


def test_two_defects_of_one_artifact_are_joined(tmp_path: Path) -> None:
    import hashlib

    store = Cache(tmp_path)

    def compute(out: Path) -> None:
        for name in ("x", "y"):
            (out / name).write_bytes(b"1")

    art = store.get_or_compute("two", {"a": 1}, compute)
    (art.path / "x").write_bytes(b"2")
    (art.path / "y").write_bytes(b"3")
    sha = {c: hashlib.sha256(c.encode()).hexdigest() for c in "123"}
    with pytest.raises(CacheError) as info:
        store.load_key("two", art.key)
    assert str(info.value) == (
        f"{art.path / 'x'}: sha256 {sha['2']} does not match the recorded {sha['1']}; "
        f"{art.path / 'y'}: sha256 {sha['3']} does not match the recorded {sha['1']} "
        f"(delete {art.path} or recompute it with fresh=True)"
    )


def test_a_miss_names_the_kind_key_and_what_to_do(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    key = store.key("miss", {"a": 1})
    message = f"no 'miss' artifact with key {key[:12]}… in {tmp_path} (compute it with get_or_compute, or run with "
    message += "fresh=True)"
    with pytest.raises(CacheMiss) as info:
        store.load("miss", {"a": 1})
    assert info.value.args[0] == message


def test_the_shortcuts_pass_every_argument_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DBSOPE_DATA_DIR", str(tmp_path / "elsewhere"))
    calls: list[int] = []
    art = cache.get_or_compute("cut", {"a": 1}, _write(b"1", calls), data_dir=tmp_path)
    assert art.path.parent.parent == tmp_path and calls == [1]
    assert cache.get_or_compute("cut", {"a": 1}, _write(b"2", calls), data_dir=tmp_path).read_bytes("x.bin") == b"1"
    assert calls == [1], "the default is fresh=False"
    fresh = cache.get_or_compute("cut", {"a": 1}, _write(b"3", calls), fresh=True, data_dir=tmp_path)
    assert fresh.read_bytes("x.bin") == b"3" and calls == [1, 1]
    v9 = cache.get_or_compute("cut", {"a": 1}, _write(b"9", calls), data_dir=tmp_path, code_version="v9")
    assert v9.meta["code_version"] == "v9" and v9.key != art.key
    assert cache.load("cut", {"a": 1}, data_dir=tmp_path, code_version="v9").read_bytes("x.bin") == b"9"
    assert cache.load("cut", {"a": 1}, data_dir=tmp_path).read_bytes("x.bin") == b"3"
    assert not (tmp_path / "elsewhere").exists()


def test_an_install_killed_before_its_record_leaves_its_pending_mark(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Between the rename and the MANIFEST record the install is marked ``data/.tmp/pending/<kind>-<key>``; a
    process dying there (``_record`` raising) leaves the mark, and the next hit heals; a finished install leaves
    no mark."""
    store = Cache(tmp_path)
    done = store.get_or_compute("mark", {"a": 0}, _write(b"0"))
    pending = tmp_path / ".tmp" / "pending"
    assert list(pending.iterdir()) == [] and f"mark/{done.key}" in _manifest_on_disk(store)["artifacts"]

    def die(self, kind: str, key: str, meta) -> None:  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt("killed between rename and record")

    with monkeypatch.context() as mp:
        mp.setattr(Cache, "_record", die)
        with pytest.raises(KeyboardInterrupt):
            store.get_or_compute("mark", {"a": 1}, _write(b"1"))
    key = store.key("mark", {"a": 1})
    assert [p.name for p in pending.iterdir()] == [f"mark-{key}"] and (tmp_path / "mark" / key / "meta.json").is_file()
    assert store.load("mark", {"a": 1}).read_bytes("x.bin") == b"1"
    assert list(pending.iterdir()) == [] and store.verify() == []


def test_wall_s_is_the_measured_compute_time(tmp_path: Path) -> None:
    """``wall_s`` is the compute's own duration in seconds, rounded to the microsecond."""
    import time

    def compute(out: Path) -> None:
        time.sleep(0.05)
        (out / "x.bin").write_bytes(b"1")

    t0 = time.perf_counter()
    art = Cache(tmp_path).get_or_compute("wall", {"a": 1}, compute)
    elapsed_s = time.perf_counter() - t0
    wall_s = art.stats["wall_s"]
    assert isinstance(wall_s, float) and 0.05 <= wall_s <= elapsed_s and round(wall_s, 6) == wall_s


def test_cached_only_message_names_the_artifact_and_its_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(cache.CACHED_ONLY_ENV, "1")
    store = Cache(tmp_path)
    key = store.key("gone", {"b": [1, 2], "a": 1})
    with pytest.raises(cache.ArtifactMissing) as info:
        store.get_or_compute("gone", {"b": [1, 2], "a": 1}, _write(b"1"))
    assert str(info.value) == (
        f"artifact gone/{key} is not in {tmp_path} and DBSOPE_CACHED_ONLY forbids computing it; produce it with "
        '`dbsope reproduce` or run without --cached-only (config {"a":1,"b":[1,2]})'
    )


def test_an_install_whose_rename_fails_leaves_no_pending_mark(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The rename of the sealed staging directory into place fails (a full disk, say): the error propagates, and
    neither an artifact, its staging directory nor a pending mark is left."""
    import os

    store = Cache(tmp_path)
    final = tmp_path / "ren" / store.key("ren", {"a": 1})
    real_replace = os.replace

    def replace(src, dst):  # type: ignore[no-untyped-def]
        if Path(dst) == final:
            raise OSError("no space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError, match="no space left on device"):
        store.get_or_compute("ren", {"a": 1}, _write(b"1"))
    monkeypatch.undo()
    assert not final.exists()
    assert sorted(p.name for p in (tmp_path / ".tmp").iterdir()) == ["locks", "pending"]
    assert list((tmp_path / ".tmp" / "pending").iterdir()) == []


def test_installed_directories_get_the_permissions_mkdir_gives(tmp_path: Path) -> None:
    """The artifact directory (a 0700 ``mkdtemp``) and a subdirectory compute made 0700 both get the mode ``mkdir``
    gives under the process umask, like every other directory of data/."""
    import os

    def compute(out: Path) -> None:
        (out / "sub").mkdir(mode=0o700)
        (out / "sub" / "x.bin").write_bytes(b"1")

    umask = os.umask(0)
    os.umask(umask)
    art = Cache(tmp_path).get_or_compute("mode", {"a": 1}, compute)
    for directory in (art.path, art.path / "sub"):
        assert directory.stat().st_mode & 0o777 == 0o777 & ~umask, directory


def test_verify_reports_every_artifact_after_a_malformed_meta_and_a_malformed_manifest(tmp_path: Path) -> None:
    """Artifacts a (meta.json not JSON) and b (a corrupted file), in that order: both are reported, each naming its
    path; then a MANIFEST that is not JSON is reported too, after them, instead of raising."""
    store = Cache(tmp_path)
    a = store.get_or_compute("a", {"i": 1}, _write(b"1"))
    b = store.get_or_compute("b", {"i": 1}, _write(b"1"))
    (a.path / "meta.json").write_text("{not json")
    (b.path / "x.bin").write_bytes(b"2")
    problems = store.verify()
    assert any(str(a.path / "meta.json") in p and "JSON" in p for p in problems), problems
    assert any(str(b.path / "x.bin") in p and "sha256" in p for p in problems), problems
    (tmp_path / "MANIFEST.json").write_text("{not json")
    again = cache.verify(tmp_path)
    assert again[: len(again) - 1] == [p for p in problems if "MANIFEST" not in p and "manifest" not in p.lower()]
    assert str(tmp_path / "MANIFEST.json") in again[-1]


def test_verify_names_symlinked_stray_and_private_directories_but_not_as_artifacts(tmp_path: Path) -> None:
    """A symlink to an artifact directory and a directory without meta.json are layout problems, each named once
    (neither is taken for an artifact: no MANIFEST or key problems); a private ``.stash/<key>/meta.json`` is none
    of the store's business."""
    import os

    store = Cache(tmp_path)
    art = store.get_or_compute("k", {"i": 1}, _write(b"1"))
    os.symlink(art.path, tmp_path / "k" / "link")
    (tmp_path / "k" / "empty").mkdir()
    (tmp_path / ".stash" / "abc").mkdir(parents=True)
    (tmp_path / ".stash" / "abc" / "meta.json").write_text("{}")
    assert store.verify() == [
        f"{tmp_path / 'k' / 'empty'}: stray directory (no meta.json, so not an artifact)",
        f"{tmp_path / 'k' / 'link'}: is a symlink; an artifact directory must be a plain directory",
    ]
    assert sorted(store.rebuild_manifest()["artifacts"]) == [f"k/{art.key}"]


def test_verify_names_an_artifact_file_missing_from_its_manifest_entry(tmp_path: Path) -> None:
    store = Cache(tmp_path)
    art = store.get_or_compute("k", {"i": 1}, _write(b"1"))
    manifest = _manifest_on_disk(store)
    del manifest["artifacts"][f"k/{art.key}"]["files"][f"k/{art.key}/x.bin"]
    (tmp_path / "MANIFEST.json").write_text(json.dumps(manifest))
    assert store.verify() == [f"{art.path / 'x.bin'}: in the artifact but not in its MANIFEST entry"]
