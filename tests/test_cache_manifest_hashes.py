"""``Cache.verify`` checks the MANIFEST's own hashes (issue 23: a verify() that ignored them went unnoticed).

The tampering here is *consistent* with the artifact: the file and its meta.json are rewritten together (new bytes,
new sha256 and size in meta), and meta.json's own new hash is recorded too, so every per-artifact check passes and
only the MANIFEST's record of the old hashes can tell.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dbsope import cache
from dbsope.io import sha256_file


def _artifact(store: cache.Cache) -> cache.Artifact:
    def compute(out: Path) -> None:
        cache.save_arrays(out / "x.npz", {"x": np.arange(5)})
        cache.save_json(out / "summary.json", {"n": 5})

    return store.get_or_compute("manifest_probe", {"n": 5}, compute)


def test_verify_reports_a_file_whose_meta_was_rewritten_but_not_its_manifest_entry(tmp_path: Path) -> None:
    store = cache.Cache(tmp_path)
    art = _artifact(store)
    assert store.verify() == []
    target = art.path / "summary.json"
    target.write_text(json.dumps({"n": 6}))
    meta = json.loads((art.path / "meta.json").read_text())
    meta["files"]["summary.json"] = {"sha256": sha256_file(target), "size": target.stat().st_size}
    (art.path / "meta.json").write_text(json.dumps(meta))
    problems = store.verify()
    rel = f"manifest_probe/{art.key}"
    for name in ("summary.json", "meta.json"):
        assert any(p.endswith(f"{rel}/{name}: sha256 does not match the MANIFEST") for p in problems), problems
    assert len(problems) == 2, problems
    assert cache.Cache(tmp_path).load_key("manifest_probe", art.key).json("summary.json") == {"n": 6}


def test_verify_reports_a_manifest_entry_whose_file_is_gone(tmp_path: Path) -> None:
    store = cache.Cache(tmp_path)
    art = _artifact(store)
    manifest = store.manifest()
    entry = manifest["artifacts"][f"manifest_probe/{art.key}"]["files"]
    entry[f"manifest_probe/{art.key}/extra.bin"] = {"sha256": "0" * 64, "size": 1}
    store.manifest_path.write_text(json.dumps(manifest))
    problems = store.verify()
    assert len(problems) == 1 and problems[0].startswith(
        f"MANIFEST lists manifest_probe/{art.key}/extra.bin, which does not exist"
    ), problems


def test_shipped_data_verifies() -> None:
    """``dbsope cache verify`` of the repository's data/ (also run by .ci/run after the suite)."""
    root = Path(__file__).resolve().parents[1] / "data"
    problems = cache.Cache(root).verify()
    assert problems == [], problems[:10]
    assert len(cache.Cache(root).manifest()["artifacts"]) > 0
