"""FQE's paper-profile artifacts after the change of issue 21 (15 backups, π's distribution with float32 noise;
estimator version ``fqe`` ``batched2``): recompute them, compare them with the old ones, and measure the new
estimator's own seed-to-seed spread, the yardstick of "the same estimates".

    python benchmarks/fqe_backups.py --recompute
    python benchmarks/fqe_backups.py --against REV [--old-iterations 25] [--old-version batched1]
    python benchmarks/fqe_backups.py --seed-spread pattern:1:12 frequency:0:3 ... [--offset 1]

``--recompute``: every paper-profile FQE estimate artifact (both problems, 3 repetitions × 5 sizes) with the current
defaults, in this process on one thread, into ``data/``; stored ones are loaded, so an interrupted run resumes.
``--against REV``: the stored new artifacts against the old ones as committed at git revision ``REV`` (before the
orphans were deleted): per problem × method, mean / max |new − old| over the cells × 20 targets, and per cell.
``--seed-spread``: the cell re-estimated with its seed + ``--offset`` (a temporary directory), against its stored
artifact: the estimator's own spread between two seeds, mean / max over the 20 targets, and the CPU seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dlmdp_stopping import paper_tasks  # noqa: E402

FAMILY = "fqe"
PROBLEMS = ("frequency", "pattern")


def recompute() -> None:
    """Every paper-profile FQE artifact with the current defaults (``dlmdp_stopping.recompute`` of this family)."""
    from dlmdp_stopping import recompute as recompute_families

    recompute_families((FAMILY,))


def _old_settings(iterations: int):  # noqa: ANN202 — EstimatorSettings, imported late
    from dbsope.experiments import ope_estimates as est

    return dataclasses.replace(est.EstimatorSettings(), fqe_iterations=iterations)


def against(rev: str, old_iterations: int, old_version: str) -> None:
    """Stored new FQE/DR/WDR estimates against those at ``rev`` (module docstring)."""
    from dbsope import cache, paths, versions
    from dbsope.experiments import ope_estimates as est

    root = paths.repo_root()
    store = cache.Cache(root / "data")
    new_version = est.estimator_code_version(FAMILY)
    old_code = f"{versions.BASE}+{versions.ESTIMATOR_STAGE}+{old_version}"
    print(f"new {new_version} (current defaults) vs old {old_code} ({old_iterations} backups) at {rev}")
    print(f"{'problem':<10}{'method':<6}{'cells':>6}{'mean |Δ|':>10}{'max |Δ|':>9}   per cell mean |Δ| (rep, k)")
    for problem in PROBLEMS:
        olds = paper_tasks(problem, (FAMILY,), _old_settings(old_iterations))
        news = paper_tasks(problem, (FAMILY,))
        per_method: dict[str, list[np.ndarray]] = {}
        cells: list[str] = []
        for o, n in zip(olds, news, strict=True):
            key = store.key(est.ESTIMATES_KIND, o, old_code)
            show = ["git", "show", f"{rev}:data/{est.ESTIMATES_KIND}/{key}/{est.ESTIMATES_FILE}"]
            d_old = json.loads(subprocess.run(show, cwd=root, capture_output=True, check=True, text=True).stdout)
            d_new = store.load(est.ESTIMATES_KIND, n, new_version).json(est.ESTIMATES_FILE)
            for m, v in d_new["values"].items():
                per_method.setdefault(m, []).append(np.abs(np.asarray(v) - np.asarray(d_old["values"][m])))
            cells.append(f"({n.repetition},{n.episodes_per_behaviour})")
        for m, diffs in per_method.items():
            dd = np.concatenate(diffs)
            cell_means = " ".join(f"{c}{d.mean():.3f}" for c, d in zip(cells, diffs, strict=True))
            print(f"{problem:<10}{m:<6}{len(diffs):>6}{dd.mean():>10.4f}{dd.max():>9.4f}   {cell_means}")


def seed_spread(cells: list[str], offset: int) -> None:
    """Each cell re-estimated with seed + ``offset`` against its stored artifact (module docstring)."""
    from dbsope import cache, paths
    from dbsope.experiments import ope_estimates as est

    root = str(paths.repo_root() / "data")
    store = cache.Cache(root)
    version = est.estimator_code_version(FAMILY)
    for cell in cells:
        problem, rep, eps = cell.split(":")
        if problem not in PROBLEMS:
            raise SystemExit(f"--seed-spread: problem must be one of {list(PROBLEMS)}, got {problem!r}")
        task = next(
            t
            for t in paper_tasks(problem, (FAMILY,))
            if t.repetition == int(rep) and t.episodes_per_behaviour == int(eps)
        )
        stored = store.load(est.ESTIMATES_KIND, task, version).json(est.ESTIMATES_FILE)["values"]
        with tempfile.TemporaryDirectory() as tmp:
            c0 = time.process_time()
            est.produce_estimates(dataclasses.replace(task, seed=task.seed + offset), Path(tmp), data_dir=root)
            cpu = time.process_time() - c0
            values = json.loads((Path(tmp) / est.ESTIMATES_FILE).read_text())["values"]
        parts = []
        for m, v in values.items():
            d = np.abs(np.asarray(v) - np.asarray(stored[m]))
            parts.append(f"{m} {d.mean():.4f} / {d.max():.4f}")
        print(f"{cell:<16} seed +{offset}: mean / max |Δ| " + ", ".join(parts) + f"  ({cpu:.1f} CPU-s)", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recompute", action="store_true", help="(re)compute every paper-profile FQE artifact")
    ap.add_argument("--against", metavar="REV", help="compare with the old artifacts at this git revision")
    ap.add_argument("--old-iterations", type=int, default=25, help="the old artifacts' fqe_iterations")
    ap.add_argument("--old-version", default="batched1", help="the old artifacts' estimator version literal")
    ap.add_argument("--seed-spread", nargs="+", default=[], metavar="PROBLEM:REP:K")
    ap.add_argument("--offset", type=int, default=1, help="seed offset of --seed-spread (>= 1)")
    args = ap.parse_args()
    if args.offset < 1:
        ap.error(f"--offset must be >= 1, got {args.offset}")
    if args.old_iterations < 1:
        ap.error(f"--old-iterations must be >= 1, got {args.old_iterations}")
    import torch

    torch.set_num_threads(1)
    if args.recompute:
        recompute()
    if args.against:
        against(args.against, args.old_iterations, args.old_version)
    if args.seed_spread:
        seed_spread(args.seed_spread, args.offset)
    if not (args.recompute or args.against or args.seed_spread):
        ap.error("give --recompute, --against REV or --seed-spread CELL ...")


if __name__ == "__main__":
    main()
