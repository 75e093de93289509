"""Fault injection (issue 18): every way a stored artifact or the MANIFEST can be damaged is a non-zero exit naming
the file, from ``dbsope cache verify`` and from ``dbsope figures`` (``--cached-only`` and not), never a recompute
or a skip; an install killed between its rename and its MANIFEST record is healed on the next hit; nothing the
runs start listens beyond 127.0.0.1.

The data directory holds small synthetic artifacts of two kinds made through ``parallel.map_cached`` (the path the
figure notebooks use): ``fault_arrays`` (one ``.npz``) and ``fault_tables`` (a JSON file and a nested text file).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import nbformat
import numpy as np
import pytest

from dbsope import cache, parallel
from dbsope.cli import main
from dbsope.notebooks import remove_stale_running

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[1]
CONFIGS = [{"i": 0}, {"i": 1}]


def produce_arrays(cfg: dict, out: Path) -> dict:
    cache.save_arrays(out / "x.npz", {"x": np.arange(64, dtype=np.float64) * (cfg["i"] + 1)})
    return {"n": 64}


def produce_tables(cfg: dict, out: Path) -> None:
    cache.save_json(out / "table.json", {"i": cfg["i"], "values": list(range(40))})
    (out / "sub").mkdir()
    (out / "sub" / "note.txt").write_text(f"nested file of artifact {cfg['i']}\n")


def build(data: Path) -> dict[str, list[cache.Artifact]]:
    with parallel.make_executor("inprocess") as ex:
        return {
            "fault_arrays": parallel.map_cached(ex, "fault_arrays", produce_arrays, CONFIGS, data_dir=data),
            "fault_tables": parallel.map_cached(ex, "fault_tables", produce_tables, CONFIGS, data_dir=data),
        }


NOTEBOOK_CODE = """import matplotlib.pyplot as plt
from pathlib import Path
from dbsope import cache, parallel, plotting

def produce_arrays(cfg, out):
    raise RuntimeError("recomputed fault_arrays: a stored artifact must never be recomputed")

def produce_tables(cfg, out):
    raise RuntimeError("recomputed fault_tables: a stored artifact must never be recomputed")

configs = [{"i": 0}, {"i": 1}]
with parallel.make_executor("inprocess") as ex:
    arrays = parallel.map_cached(ex, "fault_arrays", produce_arrays, configs, data_dir=data_dir or None)
    tables = parallel.map_cached(ex, "fault_tables", produce_tables, configs, data_dir=data_dir or None)
total = sum(float(a.arrays("x.npz")["x"].sum()) for a in arrays) + sum(t.json("table.json")["i"] for t in tables)
fig, ax = plt.subplots(figsize=(1, 1))
ax.bar([0], [total])
plotting.save_figure(fig, "fig99_fault", {"total": total}, figures_dir)
"""


def write_notebook(directory: Path) -> None:
    nb = nbformat.v4.new_notebook()
    nb.metadata["dbsope"] = {"figures": ["fig99_fault"]}
    nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
    nb.cells = [
        nbformat.v4.new_markdown_cell("# Fault-injection fixture (Gao et al., ICCPS 2022 companion)"),
        nbformat.v4.new_code_cell(
            'profile: str = "smoke"  # profile\nfigures_dir: str = ""  # figures\ndata_dir: str = ""  # data',
            metadata={"tags": ["parameters"]},
        ),
        nbformat.v4.new_code_cell(NOTEBOOK_CODE),
    ]
    directory.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, str(directory / "fig99_fault.ipynb"))


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list[str]]]:
    data = tmp_path_factory.mktemp("pristine") / "data"
    arts = build(data)
    assert cache.verify(data) == []
    return data, {kind: [a.key for a in found] for kind, found in arts.items()}


# ---------------------------------------------------------------------------------------------------- corruptions
def _flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def _edit_manifest(data: Path, edit: Callable[[dict], object]) -> None:
    """Apply ``edit`` to the parsed MANIFEST in place and write it back."""
    manifest = json.loads((data / "MANIFEST.json").read_text())
    edit(manifest)
    (data / "MANIFEST.json").write_text(json.dumps(manifest))


def _symlink_to_copy(path: Path) -> None:
    copy = path.parent.parent / f"{path.name}.copy"
    shutil.copy(path, copy)
    path.unlink()
    path.symlink_to(copy)


def _lose_one_file(manifest: dict, name: str) -> None:
    files = manifest["artifacts"][name]["files"]
    del files[sorted(f for f in files if f.endswith("note.txt"))[0]]


# (case, corrupt(data, keys) -> the text the error must contain)
CORRUPTIONS: dict[str, Callable[[Path, dict[str, list[str]]], str]] = {
    "flipped byte": lambda d, k: (_flip(d / "fault_arrays" / k["fault_arrays"][0] / "x.npz"), "x.npz")[1],
    "truncation": lambda d, k: (
        os.truncate(d / "fault_tables" / k["fault_tables"][1] / "table.json", 10),
        "table.json",
    )[1],
    "deleted file": lambda d, k: (
        (d / "fault_tables" / k["fault_tables"][0] / "sub" / "note.txt").unlink(),
        "note.txt",
    )[1],
    "symlink": lambda d, k: (_symlink_to_copy(d / "fault_arrays" / k["fault_arrays"][1] / "x.npz"), "x.npz")[1],
    "dropped MANIFEST entry": lambda d, k: (
        _edit_manifest(d, lambda m: m["artifacts"].pop(f"fault_tables/{k['fault_tables'][1]}")),
        k["fault_tables"][1],
    )[1],
    "MANIFEST invalid JSON": lambda d, k: ((d / "MANIFEST.json").write_text('{"format": 1, "artif'), "MANIFEST.json")[
        1
    ],
    "MANIFEST []": lambda d, k: ((d / "MANIFEST.json").write_text("[]"), "MANIFEST.json")[1],
    "MANIFEST {}": lambda d, k: ((d / "MANIFEST.json").write_text("{}"), "MANIFEST.json")[1],
    "MANIFEST entry without files": lambda d, k: (
        _edit_manifest(d, lambda m: m["artifacts"][f"fault_arrays/{k['fault_arrays'][0]}"].pop("files")),
        "MANIFEST.json",
    )[1],
    "MANIFEST entry lost a file": lambda d, k: (
        _edit_manifest(d, lambda m: _lose_one_file(m, f"fault_tables/{k['fault_tables'][0]}")),
        k["fault_tables"][0],
    )[1],
    "meta []": lambda d, k: (
        (d / "fault_arrays" / k["fault_arrays"][0] / "meta.json").write_text("[]"),
        f"{k['fault_arrays'][0]}/meta.json",
    )[1],
    "meta without config": lambda d, k: (
        (d / "fault_tables" / k["fault_tables"][1] / "meta.json").write_text(
            json.dumps(
                {
                    kk: v
                    for kk, v in json.loads(
                        (d / "fault_tables" / k["fault_tables"][1] / "meta.json").read_text()
                    ).items()
                    if kk != "config"
                }
            )
        ),
        f"{k['fault_tables'][1]}/meta.json",
    )[1],
    "meta invalid JSON": lambda d, k: (
        (d / "fault_arrays" / k["fault_arrays"][1] / "meta.json").write_text("{"),
        f"{k['fault_arrays'][1]}/meta.json",
    )[1],
}
VERIFY_ONLY: dict[str, Callable[[Path, dict[str, list[str]]], str]] = {
    "stray file in data/": lambda d, k: ((d / "notes.txt").write_text("?"), "notes.txt")[1],
    "stray file in a kind dir": lambda d, k: ((d / "fault_arrays" / "README").write_text("?"), "README")[1],
    "stray directory": lambda d, k: ((d / "fault_arrays" / "half-copied").mkdir(), "half-copied")[1],
    "stray empty dir in an artifact": lambda d, k: (
        (d / "fault_tables" / k["fault_tables"][0] / "extra").mkdir(),
        "extra",
    )[1],
    "symlinked artifact dir": lambda d, k: (
        shutil.move(d / "fault_arrays" / k["fault_arrays"][0], d / "moved"),
        (d / "fault_arrays" / k["fault_arrays"][0]).symlink_to(d / "moved"),
        k["fault_arrays"][0],
    )[2],
}
FIGURE_CASES = (
    "flipped byte",
    "truncation",
    "deleted file",
    "symlink",
    "dropped MANIFEST entry",
    "MANIFEST invalid JSON",
    "meta without config",
)


def _damaged(tmp_path: Path, pristine: tuple[Path, dict[str, list[str]]], case: str) -> tuple[Path, str]:
    data = tmp_path / "data"
    shutil.copytree(pristine[0], data, symlinks=True)
    shutil.rmtree(data / ".tmp", ignore_errors=True)
    corrupt = {**CORRUPTIONS, **VERIFY_ONLY}[case]
    return data, corrupt(data, pristine[1])


@pytest.mark.parametrize("case", [*CORRUPTIONS, *VERIFY_ONLY])
def test_cache_verify_fails_naming_the_file(case: str, tmp_path: Path, pristine, capsys) -> None:  # type: ignore[no-untyped-def]
    data, named = _damaged(tmp_path, pristine, case)
    assert main(["cache", "verify", "--data-dir", str(data)]) == 1
    out = capsys.readouterr().out
    problems = [line for line in out.splitlines() if named in line]
    assert problems, out
    assert "Traceback" not in out


@pytest.mark.parametrize("case", ["MANIFEST []", "meta []", "symlinked artifact dir"])
def test_cache_verify_in_a_subprocess_has_no_traceback(case: str, tmp_path: Path, pristine) -> None:  # type: ignore[no-untyped-def]
    """One subprocess per class of damage (the in-process test covers every case)."""
    data, named = _damaged(tmp_path, pristine, case)
    res = subprocess.run(
        [sys.executable, "-m", "dbsope.cli", "cache", "verify", "--data-dir", str(data)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert res.returncode == 1 and named in res.stdout and "Traceback" not in res.stderr, (res.stdout, res.stderr)


@pytest.mark.parametrize("where", ["missing", "a file"])
def test_cache_verify_of_a_data_dir_that_is_not_a_directory(where: str, tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    data = tmp_path / "data"
    if where == "a file":
        data.write_text("not a directory")
    assert main(["cache", "verify", "--data-dir", str(data)]) == 1
    assert str(data) in capsys.readouterr().out


@pytest.mark.parametrize("case", ["pristine", *FIGURE_CASES, "flipped byte, without --cached-only"])
def test_figures_fail_naming_the_file(
    case: str,
    tmp_path: Path,
    pristine,
    capsys,  # type: ignore[no-untyped-def]
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    write_notebook(tmp_path / "nbs")
    monkeypatch.setenv("DBSOPE_NOTEBOOKS_DIR", str(tmp_path / "nbs"))
    damage = case.split(",")[0]
    if damage == "pristine":
        data = tmp_path / "data"
        shutil.copytree(pristine[0], data, symlinks=True)
        named = ""
    else:
        data, named = _damaged(tmp_path, pristine, damage)
    argv = ["figures", "--only", "fig99", "--data-dir", str(data), "--figures-dir", str(tmp_path / "figs")]
    if "without" not in case:
        argv.append("--cached-only")
    code = main(argv)
    out = capsys.readouterr().out
    if damage == "pristine":
        assert code == 0 and "fig99_fault ok" in out, out
        return
    assert code == 1, out
    failed = [line for line in out.splitlines() if "FAILED" in line]
    assert failed and named in failed[0], out
    assert "SKIPPED" not in out and "recomputed" not in out, out


# ---------------------------------------------------------------------------------------------------- healing
def _install_and_die(data: str) -> None:
    """Compute an artifact and SIGKILL this process between its rename into place and its MANIFEST record."""

    def die(*_args: object) -> None:
        os.kill(os.getpid(), signal.SIGKILL)

    cache.Cache._record = die  # type: ignore[method-assign]
    cache.get_or_compute("fault_arrays", {"i": 7}, lambda out: produce_arrays({"i": 7}, out), data_dir=data)


@pytest.mark.parametrize("hit", ["get_or_compute", "map_cached"])
def test_kill_between_rename_and_record_is_healed_on_the_next_hit(hit: str, tmp_path: Path, pristine) -> None:  # type: ignore[no-untyped-def]
    data = tmp_path / "data"
    shutil.copytree(pristine[0], data, symlinks=True)
    proc = mp.get_context("fork").Process(target=_install_and_die, args=(str(data),))
    proc.start()
    proc.join(60)
    assert proc.exitcode == -signal.SIGKILL
    store = cache.Cache(data)
    key = store.key("fault_arrays", {"i": 7})
    assert (store.artifact_dir("fault_arrays", key) / "meta.json").is_file()
    assert any(f"{key} is not in the MANIFEST" in p for p in store.verify())

    def never(out: Path) -> None:
        raise AssertionError("a stored artifact was recomputed")

    if hit == "get_or_compute":
        art = store.get_or_compute("fault_arrays", {"i": 7}, never)
    else:
        with parallel.make_executor("inprocess") as ex:
            (art,) = parallel.map_cached(ex, "fault_arrays", produce_never, [{"i": 7}], data_dir=data)
    assert art.key == key and store.verify() == []
    assert not list((data / ".tmp" / "pending").iterdir())


def produce_never(cfg: dict, out: Path) -> None:
    raise AssertionError("a stored artifact was recomputed")


def test_rebuild_manifest_command_keeps_only_verified_artifacts(tmp_path: Path, pristine, capsys) -> None:  # type: ignore[no-untyped-def]
    data, _ = _damaged(tmp_path, pristine, "MANIFEST invalid JSON")
    _flip(data / "fault_arrays" / pristine[1]["fault_arrays"][1] / "x.npz")
    assert main(["cache", "rebuild-manifest", "--data-dir", str(data)]) == 1
    out = capsys.readouterr().out
    assert f"left out fault_arrays/{pristine[1]['fault_arrays'][1]}" in out and "3 verified artifacts recorded" in out
    assert sorted(cache.Cache(data).manifest()["artifacts"]) == sorted(
        [f"fault_arrays/{pristine[1]['fault_arrays'][0]}", *(f"fault_tables/{k}" for k in pristine[1]["fault_tables"])]
    )
    shutil.rmtree(data / "fault_arrays" / pristine[1]["fault_arrays"][1])
    assert main(["cache", "rebuild-manifest", "--data-dir", str(data)]) == 0
    assert main(["cache", "verify", "--data-dir", str(data)]) == 0


def test_invalid_manifest_fails_before_computing_or_installing(tmp_path: Path) -> None:
    store = cache.Cache(tmp_path / "data")
    store.get_or_compute("fault_arrays", {"i": 0}, lambda out: produce_arrays({"i": 0}, out))
    store.manifest_path.write_text("[]")
    calls: list[int] = []

    def compute(out: Path) -> None:
        calls.append(1)
        produce_arrays({"i": 1}, out)

    with pytest.raises(cache.CacheError, match="MANIFEST.json"):
        store.get_or_compute("fault_arrays", {"i": 1}, compute)
    assert calls == [] and not store.artifact_dir("fault_arrays", store.key("fault_arrays", {"i": 1})).exists()


# ---------------------------------------------------------------------------------------------------- leftovers
def _hold_lock(data: str, name: str, ready: mp.synchronize.Event, release: mp.synchronize.Event) -> None:
    with cache.Cache(data)._lock(name):
        ready.set()
        release.wait(30)


def test_stale_staging_dirs_are_removed_live_ones_kept(tmp_path: Path) -> None:
    store = cache.Cache(tmp_path / "data")
    store.tmp_dir.mkdir(parents=True)
    stale = store.tmp_dir / "fault_arrays-deadbeef-abc123"
    live = store.tmp_dir / "fault_arrays-cafe-xyz789"
    for d in (stale, live):
        d.mkdir()
        (d / "half.npz").write_bytes(b"partial")
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(str(store.root), "fault_arrays-cafe", ready, release))
    holder.start()
    try:
        assert ready.wait(30)
        store.get_or_compute("fault_arrays", {"i": 0}, lambda out: produce_arrays({"i": 0}, out))
        assert not stale.exists() and live.exists()
    finally:
        release.set()
        holder.join(30)
    assert main(["cache", "clean", "--data-dir", str(store.root)]) == 0
    assert not live.exists()


def test_running_notebooks_of_dead_processes_are_removed(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".fig02_neuron_activity.{dead.pid}.running.ipynb"
    mine = tmp_path / f".fig02_neuron_activity.{os.getpid()}.running.ipynb"
    other = tmp_path / ".notes.running.ipynb"
    for p in (stale, mine, other):
        p.write_text("{}")
    assert remove_stale_running(tmp_path) == [stale]
    assert mine.exists() and other.exists() and not stale.exists()


def test_artifact_directories_get_the_permissions_of_their_files(tmp_path: Path) -> None:
    umask = os.umask(0)
    os.umask(umask)
    art = cache.get_or_compute("fault_tables", {"i": 0}, lambda out: produce_tables({"i": 0}, out), data_dir=tmp_path)
    for directory in (art.path, art.path / "sub"):
        assert directory.stat().st_mode & 0o777 == 0o777 & ~umask, oct(directory.stat().st_mode)
    for f in (art.path / "table.json", art.path / "sub" / "note.txt", art.path / "meta.json"):
        assert f.stat().st_mode & 0o777 == 0o666 & ~umask, (f, oct(f.stat().st_mode))


# ---------------------------------------------------------------------------------------------------- network
def _listening(pids: list[int]) -> list[tuple[int, str, int]]:
    import psutil

    found = []
    for pid in pids:
        for conn in psutil.Process(pid).net_connections(kind="inet"):
            if conn.status == psutil.CONN_LISTEN:
                found.append((pid, conn.laddr.ip, conn.laddr.port))
    return found


def test_dask_local_cluster_listens_on_127_0_0_1_only() -> None:
    """Scheduler, its HTTP routes (the dashboard's /info and /json pages), nannies and workers: every listening
    socket of this process and of the cluster's processes is on 127.0.0.1."""
    import psutil

    before = {(ip, port) for _, ip, port in _listening([os.getpid()])}
    with parallel.make_executor("dask", workers=1) as ex:
        scheduler = ex._cluster.scheduler  # type: ignore[attr-defined]
        http_port = scheduler.http_server.port
        children = [p.pid for p in psutil.Process().children(recursive=True)]
        sockets = [s for s in _listening([os.getpid(), *children]) if (s[1], s[2]) not in before]
        assert scheduler.address.startswith("tcp://127.0.0.1:")
        assert any(port == http_port for _, _, port in sockets), (http_port, sockets)
        assert len({pid for pid, _, _ in sockets}) >= 2, sockets  # the scheduler's process and the worker's
        assert all(ip == "127.0.0.1" for _, ip, _ in sockets), sockets
        worker_addrs = list(ex.client.scheduler_info()["workers"])
        assert worker_addrs and all(a.startswith("tcp://127.0.0.1:") for a in worker_addrs), worker_addrs
