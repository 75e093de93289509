"""The cost model's estimator fits (issue 21, item 4): CPU seconds per (problem, family, episodes per behaviour).

The shipped ``ope_estimates`` artifacts record their producer's **wall** seconds (``stats.wall_s``), measured when
they were made: two tasks at a time on 2 cores, other sessions' load, and for some families code that has become
faster since (bit-identically, e.g. FQE's action draws). So a stored wall second is not today's CPU second.
``--measure`` re-runs stored cells now (the exact stored task, one thread, into a temporary directory; the estimates
checked equal to the stored ones) and writes a baseline JSON: every cell's stored wall seconds scaled by its
(problem, family)'s measured CPU / stored-wall ratio. ``reproduce_cost.py --fit-cpu FILE`` reads it; families
without a re-measured cell keep their stored wall seconds (marked ``unmeasured``).

Speed-ups of newer estimator code multiply on top of that baseline (never on artifacts already recomputed by the
faster code): ``--estimator-speedup fqe=3 pattern/deis=6.2`` or a JSON file ``{"estimator_speedup": {...}}``
(keys: a family, ``problem/family``, or ``alg1_dlmdp`` for the per-step speed of Algorithm 1's DL-MDP refits).

    python benchmarks/reproduce_cost_fits.py --measure pattern/fqe/0/3 pattern/deis/0/3 --out fits.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

Cell = tuple[str, str, int]
"""(problem, family, episodes per behaviour)."""
SPEEDUP_KEYS_EXTRA = ("alg1_dlmdp",)
DEFAULT_BASELINE = Path(__file__).resolve().parent / "results" / "fit_cpu_baseline.json"


def cell_name(cell: Cell) -> str:
    return "/".join(map(str, cell))


def parse_cell(name: str) -> Cell:
    problem, family, k = name.split("/")
    return problem, family, int(k)


def stored_fits(data_dir: str | None = None) -> dict[Cell, dict[str, Any]]:
    """Per cell: the mean producer wall seconds of the shipped paper-profile (BGM) estimate artifacts, their number
    and code versions."""
    from dbsope import paths

    root = Path(paths.data_dir(data_dir)) / "ope_estimates"
    acc: dict[Cell, dict[str, Any]] = {}
    for meta in sorted(root.glob("*/meta.json")):
        d = json.loads(meta.read_text())
        c = d["config"]
        wall = d.get("stats", {}).get("wall_s")
        if wall is None or c["env"].get("simulator") != "bgm":
            continue
        cell = (c["targets"][0]["problem"], c["family"], int(c["episodes_per_behaviour"]))
        row = acc.setdefault(cell, {"walls": [], "versions": set()})
        row["walls"].append(float(wall))
        row["versions"].add(d["code_version"])
    return {
        k: {"wall_s": sum(v["walls"]) / len(v["walls"]), "n": len(v["walls"]), "versions": sorted(v["versions"])}
        for k, v in acc.items()
    }


def stored_fit_cpu(data_dir: str | None = None) -> dict[Cell, float]:
    """(problem, family, k) → mean producer wall seconds of the stored artifacts (the model's fallback source)."""
    return {k: v["wall_s"] for k, v in stored_fits(data_dir).items()}


def measure_cell(problem: str, family: str, repetition: int, k: int, data_dir: str | None = None) -> dict[str, Any]:
    """Re-run the stored estimate artifact of one cell now (one thread): CPU and wall seconds, its stored wall
    seconds, and whether the estimates equal the stored ones."""
    import os

    from dbsope import cache, paths
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_estimates as est
    from dbsope.experiments import ope_targets as tg

    os.environ["DBSOPE_THREADS"] = "1"
    root = str(paths.data_dir(data_dir))
    store = cache.Cache(root)
    cfg = ob.benchmark_config(problem, "paper")  # type: ignore[arg-type]
    targets, behaviours = ob.policy_specs(cfg, root)
    data_tasks = ob.behaviour_data_tasks(cfg, behaviours, root)
    version = tg.simulation_code_version(data_tasks[0].env)
    keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, version) for t in data_tasks]
    n_b = len(behaviours)
    tasks = ob.estimate_tasks(cfg, targets, [keys[r * n_b : (r + 1) * n_b] for r in range(cfg.n_repetitions)], root)
    task = next(t for t in tasks if (t.family, t.repetition, t.episodes_per_behaviour) == (family, repetition, k))
    stored = store.load(est.ESTIMATES_KIND, task, est.estimator_code_version(family))
    with tempfile.TemporaryDirectory(prefix="reproduce_cost_fits_") as tmp:
        c0, w0 = time.process_time(), time.perf_counter()
        est.produce_estimates(task, Path(tmp), data_dir=root)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        new = json.loads((Path(tmp) / est.ESTIMATES_FILE).read_text())["values"]
    old = stored.json(est.ESTIMATES_FILE)["values"]
    return {
        "cell": cell_name((problem, family, k)),
        "repetition": repetition,
        "cpu_s": cpu,
        "wall_s": wall,
        "stored_wall_s": float(stored.meta["stats"]["wall_s"]),
        "stored_code_version": stored.meta["code_version"],
        "identical": new == old,
    }


def baseline(measured: Sequence[Mapping[str, Any]], data_dir: str | None = None) -> dict[str, Any]:
    """Every stored cell's wall seconds × its (problem, family)'s mean CPU / stored-wall ratio of ``measured``."""
    fits = stored_fits(data_dir)
    ratios: dict[str, list[float]] = {}
    for m in measured:
        p, f, _ = parse_cell(m["cell"])
        ratios.setdefault(f"{p}/{f}", []).append(m["cpu_s"] / m["stored_wall_s"])
    ratio = {pf: sum(v) / len(v) for pf, v in ratios.items()}
    cells = {}
    for cell, row in sorted(fits.items()):
        r = ratio.get(f"{cell[0]}/{cell[1]}")
        cells[cell_name(cell)] = {
            "cpu_s": row["wall_s"] * (1.0 if r is None else r),
            "stored_wall_s": row["wall_s"],
            "source": "unmeasured" if r is None else "measured ratio",
            "versions": row["versions"],
        }
    return {"cpu_over_stored_wall": ratio, "measured": list(measured), "cells": cells}


def load_fit_cpu(source: str, data_dir: str | None = None) -> dict[Cell, float]:
    """``stored`` (the artifacts' wall seconds) or a baseline JSON of ``baseline``."""
    if source == "stored":
        return stored_fit_cpu(data_dir)
    path = Path(source)
    if not path.is_file():
        raise ValueError(f"--fit-cpu takes 'stored' or a baseline JSON file, got {source!r} (no such file)")
    doc = json.loads(path.read_text())
    return {parse_cell(k): float(v["cpu_s"]) for k, v in doc["cells"].items()}


def version_drift(source: str, data_dir: str | None = None) -> list[str]:
    """(problem, family) cells whose stored artifacts' code versions differ from those the baseline ``source`` was
    measured against: their estimators changed since, so a speed-up for them must be measured against the
    baseline's code (e.g. ``ope_speed.py --baseline``), never read off the new artifacts' times as well."""
    if source == "stored" or not Path(source).is_file():
        return []
    doc = json.loads(Path(source).read_text())
    then: dict[str, set[str]] = {}
    for k, v in doc["cells"].items():
        p, f, _ = parse_cell(k)
        then.setdefault(f"{p}/{f}", set()).update(v.get("versions", []))
    now: dict[str, set[str]] = {}
    for (p, f, _), v in stored_fits(data_dir).items():
        now.setdefault(f"{p}/{f}", set()).update(v["versions"])
    return sorted(pf for pf in then.keys() | now.keys() if then.get(pf, set()) != now.get(pf, set()))


def parse_speedups(items: Sequence[str]) -> dict[str, float]:
    """``FAMILY=X``, ``PROBLEM/FAMILY=X`` or ``alg1_dlmdp=X`` items, or a JSON file ``{"estimator_speedup": {...}}``
    (a path without ``=``); every factor > 0."""
    out: dict[str, float] = {}
    for item in items:
        if "=" not in item and Path(item).is_file():
            doc = json.loads(Path(item).read_text())
            table = doc.get("estimator_speedup", doc) if isinstance(doc, dict) else None
            if not isinstance(table, dict):
                raise ValueError(f"--estimator-speedup {item}: expected a JSON object of FAMILY: FACTOR")
            out.update(parse_speedups([f"{k}={v}" for k, v in table.items()]))
            continue
        name, sep, value = item.partition("=")
        try:
            factor = float(value)
        except ValueError:
            factor = float("nan")
        if not sep or not name or not factor > 0 or math.isinf(factor):
            raise ValueError(
                f"--estimator-speedup takes FAMILY=FACTOR, PROBLEM/FAMILY=FACTOR or a JSON file, with FACTOR > 0 "
                f"(e.g. fqe=3), got {item!r}"
            )
        out[name] = factor
    return out


def check_speedup_keys(speedups: Mapping[str, float], families: Sequence[str], problems: Sequence[str]) -> None:
    allowed = {*families, *SPEEDUP_KEYS_EXTRA, *(f"{p}/{f}" for p in problems for f in families)}
    unknown = sorted(set(speedups) - allowed)
    if unknown:
        raise ValueError(
            f"--estimator-speedup: unknown keys {unknown}; allowed: the families {list(families)}, "
            f"PROBLEM/FAMILY with PROBLEM in {list(problems)}, or {list(SPEEDUP_KEYS_EXTRA)}"
        )


def speedup_of(speedups: Mapping[str, float], problem: str, family: str) -> float:
    """``problem/family`` if given, else ``family``, else 1."""
    return speedups.get(f"{problem}/{family}", speedups.get(family, 1.0))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--measure", nargs="+", required=True, metavar="PROBLEM/FAMILY/REPETITION/K")
    ap.add_argument("--out", default=str(DEFAULT_BASELINE))
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    measured = []
    for item in args.measure:
        try:
            problem, family, rep, k = item.split("/")
            spec = (problem, family, int(rep), int(k))
        except ValueError:
            ap.error(f"--measure takes PROBLEM/FAMILY/REPETITION/K (e.g. pattern/fqe/0/3), got {item!r}")
        measured.append(measure_cell(*spec))
        print(f"measured {item}: {measured[-1]}", file=sys.stderr, flush=True)
    doc = baseline(measured)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    for m in measured:
        ratio = m["cpu_s"] / m["stored_wall_s"]
        print(
            f"{m['cell']} r{m['repetition']}: CPU {m['cpu_s']:.1f} s, wall {m['wall_s']:.1f} s now; stored wall "
            f"{m['stored_wall_s']:.1f} s ({ratio:.2f}×); estimates identical: {m['identical']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
