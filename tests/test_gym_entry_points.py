"""``gym.make("dbsope/...")`` from an installed package, in processes that never import dbsope themselves.

The shared virtual environment holds an editable install of another checkout, so these tests install *this*
checkout the way a user gets it: the wheel is built from a copy of the sources and unpacked into a fresh
directory that stands for site-packages (first on ``PYTHONPATH``); its ``.dist-info`` carries the entry points.

gymnasium 0.26-0.29 called every ``gymnasium.envs`` entry point inside ``namespace(name)`` on ``import gymnasium``
(``load_plugin_envs``); gymnasium 1.0 removed that plugin system, and imports the module of a module-qualified id
(``"dbsope.envs:dbsope/Pattern-v0"``) instead. Both routes are exercised with the installed gymnasium.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from dbsope import paths

REPO = paths.repo_root()
ENTRY = "dbsope.envs.gym_envs:register"


def test_pyproject_declares_the_gymnasium_plugin() -> None:
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert meta["project"]["entry-points"]["gymnasium.envs"] == {"dbsope": ENTRY}
    assert "numba" not in " ".join(meta["project"]["dependencies"]), "numba is never imported"


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """This checkout built as a wheel (offline, no build isolation) and unpacked into a fresh directory."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(REPO / "dbsope", src / "dbsope", ignore=shutil.ignore_patterns("__pycache__", "_build"))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "-q",
            "-w",
            str(tmp / "dist"),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (wheel,) = (tmp / "dist").glob("dbsope-*.whl")
    out = tmp / "site-packages"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(out)
    return out


def _run(code: str, site: Path, home: Path) -> subprocess.CompletedProcess[str]:
    """``code`` in a fresh interpreter: the unpacked wheel first on the path, cwd and HOME in ``home``, no
    ``DBSOPE_*`` settings, no bytecode written (so any file under ``site`` afterwards is dbsope's own write)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DBSOPE_", "XDG_", "PYTHON"))}
    env.update(PYTHONPATH=str(site), HOME=str(home), PYTHONDONTWRITEBYTECODE="1", TQDM_DISABLE="1")
    home.mkdir(parents=True, exist_ok=True)
    return subprocess.run([sys.executable, "-c", code], cwd=home, env=env, capture_output=True, text=True, timeout=600)


PRELUDE = """
import json, sys
import gymnasium as gym
assert not [m for m in sys.modules if m == "dbsope" or m.startswith("dbsope.")], "dbsope imported too early"
"""
EPILOGUE = """
env = gym.make(ENV_ID, simulator="synthetic", horizon=2)
obs, _ = env.reset(seed=0)
_, reward, _, truncated, _ = env.step(env.action_space.sample())
step2 = env.step(env.action_space.sample())
import dbsope, dbsope.paths
print(json.dumps({"file": dbsope.__file__, "data_dir": str(dbsope.paths.data_dir()), "obs": list(obs.shape),
                  "truncated": bool(step2[3]), "reward": float(reward)}))
"""


def _files(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*") if p.is_file()}


@pytest.mark.parametrize("route", ["entry_point", "module_qualified_id"])
def test_gym_make_without_importing_dbsope(route: str, site: Path, tmp_path: Path) -> None:
    """The env is made and stepped; the first make calibrates ξ_β into the user cache (not site-packages) and
    says where on stderr."""
    if route == "entry_point":
        load = f"""
import importlib.metadata as md
from gymnasium.envs.registration import namespace
eps = [e for e in md.entry_points(group="gymnasium.envs") if e.name == "dbsope"]
assert len(eps) == 1 and eps[0].value == {ENTRY!r}, eps
with namespace(eps[0].name):  # what gymnasium < 1.0 runs on import (load_plugin_envs)
    eps[0].load()()
ENV_ID = "dbsope/Frequency-v0"
"""
    else:
        load = 'ENV_ID = "dbsope.envs:dbsope/Pattern-v0"\n'
    before = _files(site)
    home = tmp_path / "home"
    proc = _run(PRELUDE + load + EPILOGUE, site, home)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert Path(out["file"]).resolve() == (site / "dbsope" / "__init__.py").resolve()
    data = home / ".cache" / "dbsope" / "data"
    assert Path(out["data_dir"]) == data.resolve()
    assert out["truncated"] and len(out["obs"]) == 2
    assert f"storing the result in {data.resolve()}" in proc.stderr, proc.stderr
    assert any(p.startswith("xi_beta_calibration/") for p in _files(data))
    assert _files(site) == before, sorted(_files(site) - before)


def test_a_checkout_keeps_its_data_dir(tmp_path: Path) -> None:
    assert paths.is_checkout(REPO) and paths.default_root(REPO) == REPO
    assert not paths.is_checkout(tmp_path) and paths.default_root(tmp_path) == paths.user_cache_dir()
