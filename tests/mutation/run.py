"""Mutation testing of dbsope's core modules with mutmut (issue 23; ``make mutation``, not part of ``make test``).

Each module is mutated in its own staging copy of the repository (``build/mutation/<module>/``) and run against only
the test files that cover it (``MODULE_TESTS``); within those, mutmut runs per mutant only the tests that call the
mutated function. ``--sample N`` runs a seeded random sample of N mutants per module instead of all of them.
Per-module scores are written to ``build/mutation/scores.json``; survivors are listed in ``docs/mutation.md``.

    python tests/mutation/run.py [--module dbsope/cache.py ...] [--sample N] [--seed 0] [--rerun scores.json]
"""

from __future__ import annotations

import argparse
import ast
import difflib
import json
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
STAGE = ROOT / "build" / "mutation"
SOURCE = ROOT
TESTS: list[str] | None = None
"""``--tests``: test files that replace ``MODULE_TESTS`` for the modules of this run."""
TEST_TIMEOUT_S: int | None = None
"""``--test-timeout``: pytest-timeout's per-test limit in the stage (default: pyproject's)."""
"""Where the mutated sources and the tests are copied from (``--source``: e.g. an older commit's export)."""

_CACHE_TESTS = [
    "tests/test_cache.py",
    "tests/test_no_pickle.py",
    "tests/test_cache_manifest_hashes.py",
    "tests/test_cache_edges.py",
    "tests/test_cache_store.py",
]
_ENV_TESTS = ["tests/test_envs.py", "tests/test_rewards_state_edges.py"]
MODULE_TESTS: dict[str, list[str]] = {
    "dbsope/ope/importance.py": ["tests/test_ope_importance.py", "tests/test_importance_edges.py"],
    "dbsope/ope/metrics.py": ["tests/test_ope_metrics.py", "tests/test_metrics_edges.py"],
    "dbsope/bgm/biomarkers.py": [
        "tests/test_biomarkers.py",
        "tests/test_ei_boundaries.py",
        "tests/test_biomarkers_edges.py",
    ],
    "dbsope/bgm/stimulus.py": [
        "tests/test_stimulus_statistics.py",
        "tests/test_bgm_kernel.py",
        "tests/test_bgm_api.py",
        "tests/test_stimulus_edges.py",
    ],
    "dbsope/envs/rewards.py": _ENV_TESTS,
    "dbsope/envs/state.py": _ENV_TESTS,
    "dbsope/cache.py": _CACHE_TESTS,
    "dbsope/cache_artifact.py": _CACHE_TESTS,
    "dbsope/cache_manifest.py": [t for t in _CACHE_TESTS if t != "tests/test_no_pickle.py"],
    "dbsope/data.py": ["tests/test_data.py", "tests/test_no_pickle.py", "tests/test_data_edges.py"],
}
"""The test files that cover each mutated module (missing files are left out, so the 'before' run works too).
``cache_artifact.py`` and ``cache_manifest.py`` were split out of ``cache.py`` (issue 17); a 'before' run of a tree
that predates the split has no such files and skips them."""
FORKSERVER_MODULES = {"dbsope/bgm/stimulus.py"}
"""Modules whose tests run the multi-threaded simulator kernel: workers are forked from a fork server that has only
collected the tests (mutmut's default forks from the process that ran them, and its kernel threads left forked
workers deadlocked on a futex)."""


def _slug(module: str) -> str:
    return module.removeprefix("dbsope/").removesuffix(".py").replace("/", ".")


def _stage(module: str, tests: list[str]) -> Path:
    d = STAGE / _slug(module)
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(SOURCE / "dbsope", d / "dbsope", ignore=ignore)
    shutil.copytree(SOURCE / "tests", d / "tests", ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "mutation"))
    cfg = (SOURCE / "pyproject.toml").read_text()
    cfg += (
        "\n[tool.mutmut]\n"
        + "\n".join(
            [
                'source_paths = ["dbsope"]',
                f"only_mutate = [{json.dumps(module)}]",
                f"pytest_add_cli_args_test_selection = {json.dumps(tests)}",
                # the shipped-data test needs data/, which the stage leaves out (55 MB per module)
                "pytest_add_cli_args = "
                + json.dumps(
                    ["-p", "no:cacheprovider", "-q", "-x", "-o", "addopts=", "-k", "not shipped_data"]
                    + (["-o", f"timeout={TEST_TIMEOUT_S}"] if TEST_TIMEOUT_S else [])
                ),
                "use_git_change_detection = false",
                f'process_isolation = "{"forkserver" if module in FORKSERVER_MODULES else "fork"}"',
                "timeout_multiplier = 5.0",
                "timeout_constant = 10.0",
            ]
        )
        + "\n"
    )
    (d / "pyproject.toml").write_text(cfg)
    return d


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)  # mutmut puts its mutants/ copy first on sys.path
    env.update(
        DBSOPE_QUIET="1",
        TQDM_DISABLE="1",
        MPLBACKEND="Agg",
        OMP_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        OPENBLAS_NUM_THREADS="1",
        NUMBA_NUM_THREADS="1",
    )
    return env


def _mutmut(d: Path, *args: str) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("mutmut")
    return subprocess.run([str(exe), *args], cwd=d, env=_env(), text=True, capture_output=True)


def _all_mutants(d: Path) -> list[str]:
    r = _mutmut(d, "results", "--all", "true")
    return [ln.split(":")[0].strip() for ln in r.stdout.splitlines() if ":" in ln]


def _results(d: Path) -> dict[str, str]:
    r = _mutmut(d, "results", "--all", "true")
    out = {}
    for ln in r.stdout.splitlines():
        if ":" in ln:
            name, status = ln.rsplit(":", 1)
            out[name.strip()] = status.strip()
    return out


def _diffs(d: Path, module: str, names: list[str]) -> dict[str, str]:
    """The unified diff of each named mutant against the original function, read from mutmut's ``mutants/`` copy
    (what ``mutmut show`` prints, without a process per mutant)."""
    src = (d / "mutants" / module).read_text()
    lines = src.splitlines()
    prefix = module.removesuffix(".py").replace("/", ".") + "."
    wanted = {n.removeprefix(prefix) for n in names}
    wanted |= {w.rsplit("__mutmut_", 1)[0] + "__mutmut_orig" for w in wanted}
    funcs = {
        n.name: "\n".join(lines[n.lineno - 1 : n.end_lineno])
        for n in ast.walk(ast.parse(src))
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef) and n.name in wanted
    }
    out = {}
    for name in names:
        local = name.removeprefix(prefix)
        orig = funcs.get(local.rsplit("__mutmut_", 1)[0] + "__mutmut_orig", "")
        diff = difflib.unified_diff(orig.splitlines(), funcs.get(local, "").splitlines(), module, module, lineterm="")
        out[name] = "\n".join(diff) + "\n"
    return out


def run_module(
    module: str, sample: int | None, seed: int, previous: dict | None = None, exclude: frozenset[str] = frozenset()
) -> dict:
    """Mutate ``module``: every mutant, a seeded sample of ``sample``, or (``previous``: that module's entry of an
    earlier scores file) only the earlier survivors, the earlier kills carried over (tests were only added)."""
    tests = [t for t in (TESTS or MODULE_TESTS[module]) if (SOURCE / t).exists()]
    d = _stage(module, tests)
    if sample is None and previous is None:
        r = _mutmut(d, "run", "--max-children", "1")
    else:
        gen = _mutmut(d, "run", "--max-children", "1", "__no_such_mutant__")  # only generates the mutants
        names = sorted(_all_mutants(d))
        if previous is not None:
            chosen = [n for n in previous["survived"] if n in names]
        else:
            pool = [n for n in names if n not in exclude]
            chosen = sorted(random.Random(f"{seed}:{module}").sample(pool, min(sample, len(pool))))
        r = _mutmut(d, "run", "--max-children", "1", *chosen) if chosen else gen
        r = subprocess.CompletedProcess(r.args, r.returncode, gen.stdout + r.stdout, gen.stderr + r.stderr)
    (d / "run.log").write_text(r.stdout[-20000:] + "\n--- stderr ---\n" + r.stderr[-20000:])
    res = _results(d)
    ran = {k: v for k, v in res.items() if v not in ("not checked",)}
    carried = 0
    if previous is not None:
        carried = previous["killed"]
        sample = previous.get("sample")
    killed = sum(v in ("killed", "timeout", "caught by type check", "segfault") for v in ran.values())
    survived = sorted(k for k, v in ran.items() if v in ("survived", "no tests"))
    killed += carried
    return {
        "module": module,
        "tests": tests,
        "n_mutants": len(res),
        "n_run": len(ran) + carried,
        "killed": killed,
        "survived": survived,
        "other": sorted(
            f"{k}: {v}"
            for k, v in ran.items()
            if v not in ("killed", "timeout", "survived", "no tests", "caught by type check", "segfault")
        ),
        "diffs": _diffs(d, module, survived),
        "mutants_run": sorted(ran),
        "sample": sample,
        "score": killed / (len(ran) + carried) if ran or carried else float("nan"),
        "seed": seed,
        "rerun_of_survivors": previous is not None,
    }


def main(argv: list[str] | None = None) -> int:
    global SOURCE, STAGE, TESTS, TEST_TIMEOUT_S
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--module", action="append", choices=sorted(MODULE_TESTS), help="default: all eight")
    ap.add_argument("--sample", type=int, default=None, help="mutants per module, seeded sample (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(STAGE / "scores.json"))
    ap.add_argument("--source", default=str(ROOT), help="tree to copy dbsope/, tests/ and pyproject.toml from")
    ap.add_argument("--stage", default=str(STAGE), help="staging directory (one subdirectory per module)")
    ap.add_argument(
        "--exclude",
        action="append",
        default=[],
        help="scores file of an earlier sample: draw the new sample from the mutants it did not run",
    )
    ap.add_argument(
        "--rerun",
        action="append",
        default=[],
        help="scores file of an earlier run: re-run only its survivors of the modules it holds",
    )
    ap.add_argument("--tests", nargs="+", help="test files to use instead of MODULE_TESTS (e.g. the fast ones only)")
    ap.add_argument("--test-timeout", type=int, help="per-test timeout in s in the stage (a looping mutant fails)")
    a = ap.parse_args(argv)
    TESTS, TEST_TIMEOUT_S = a.tests, a.test_timeout
    SOURCE, STAGE = Path(a.source).resolve(), Path(a.stage).resolve()
    previous = {e["module"]: e for f in a.rerun for e in json.loads(Path(f).read_text())}
    excluded = {}
    for f in a.exclude:
        for e in json.loads(Path(f).read_text()):
            excluded.setdefault(e["module"], set()).update(e.get("mutants_run", []))
    scores = []
    for module in a.module or list(MODULE_TESTS):
        if not (SOURCE / module).is_file():
            print(f"{module}: not in {SOURCE}, skipped", flush=True)
            continue
        s = run_module(module, a.sample, a.seed, previous.get(module), frozenset(excluded.get(module, ())))
        scores.append(s)
        print(
            f"{module}: {s['killed']}/{s['n_run']} killed (score {s['score']:.2f}; {s['n_mutants']} mutants), "
            f"{len(s['survived'])} survived",
            flush=True,
        )
        out = Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(scores, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
