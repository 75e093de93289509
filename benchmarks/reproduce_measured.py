"""A timed ``dbsope reproduce`` run from an empty data directory, against the cost model and against the stored
figures' verdicts (issue 21: "checked against ... real paper-profile stages run end to end").

The run (on an otherwise idle machine, into a scratch directory, never ``data/``)::

    /usr/bin/time -v -o time.txt dbsope reproduce --profile paper --precision float32 --workers 2 \\
        --data-dir SCRATCH/data --figures-dir SCRATCH/figures > log.txt 2>&1

then this report::

    python benchmarks/reproduce_measured.py --log log.txt --time time.txt --figures SCRATCH/figures \\
        [--reference figures] [--rates benchmarks/results/reproduce_cost_float32.json] \\
        [--estimator-speedup benchmarks/results/estimator_speedups_2026-12-16.json] [--out PREFIX]

It reads each stage's and notebook's wall seconds from the log (``dbsope reproduce`` prints them), the whole
command's wall and CPU from GNU time, predicts each stage's wall on the run's workers with the cost model
(``reproduce_cost.py``: the code's barrier schedule, ``--rates`` without measuring), and pairs every verdict row of
the run's figure sidecars with the reference figures' row of the same claim. ``--out PREFIX`` writes ``PREFIX.json``
and ``PREFIX.txt``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reproduce_cost import GOAL_WALL_S  # noqa: E402

_STAGE = re.compile(r"(?:^|\s)stage (\w+): ([\d.]+) s wall")
_NOTEBOOK = re.compile(r"(?:^|\s)(fig\w+): (ok in ([\d.]+) s|FAILED)")
_TOTAL = re.compile(r"dbsope reproduce: (\d+)/(\d+) notebooks ok in (\d+) s")
MODEL_STAGE_OF = {"calibration": "controllers"}
"""Cost-model stages that run inside another stage of ``dbsope reproduce`` (the first ξ_β calibration runs in the
controllers stage, which needs it first)."""


@dataclass
class RunLog:
    """What ``dbsope reproduce`` printed: wall seconds per stage and per notebook, and its own total."""

    stage_wall_s: dict[str, float] = field(default_factory=dict)
    notebook_wall_s: dict[str, float] = field(default_factory=dict)
    failed_notebooks: list[str] = field(default_factory=list)
    total_wall_s: float | None = None
    notebooks_ok: tuple[int, int] | None = None


def parse_log(text: str) -> RunLog:
    """The stage and notebook lines of a ``dbsope reproduce`` log (progress bars, written with carriage returns,
    are skipped, also where a bar's last state shares the line with a report)."""
    log = RunLog()
    for line in re.split(r"[\r\n]+", text):
        if m := _STAGE.search(line):
            log.stage_wall_s[m.group(1)] = float(m.group(2))
        elif m := _NOTEBOOK.search(line):
            if m.group(3) is None:
                log.failed_notebooks.append(m.group(1))
            else:
                log.notebook_wall_s[m.group(1)] = float(m.group(3))
        elif m := _TOTAL.search(line):
            log.notebooks_ok = (int(m.group(1)), int(m.group(2)))
            log.total_wall_s = float(m.group(3))
    return log


def parse_gnu_time(text: str) -> dict[str, float]:
    """``/usr/bin/time -v``: wall, user and system CPU seconds (the command and every worker process it waited
    for) and the largest resident set in GiB."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        key, _, value = line.strip().rpartition(": ")
        if key == "User time (seconds)":
            out["user_cpu_s"] = float(value)
        elif key == "System time (seconds)":
            out["system_cpu_s"] = float(value)
        elif key.startswith("Elapsed (wall clock) time"):
            parts = [float(p) for p in value.split(":")]
            out["wall_s"] = sum(p * 60**i for i, p in enumerate(reversed(parts)))
        elif key == "Maximum resident set size (kbytes)":
            out["max_rss_gib"] = float(value) / 2**20
    missing = {"user_cpu_s", "system_cpu_s", "wall_s"} - set(out)
    if missing:
        raise ValueError(f"not a GNU time -v report: no {sorted(missing)}")
    return out


def predicted_stage_wall_s(
    durations: Sequence[float], stages: Sequence[str], starts: Sequence[float]
) -> dict[str, float]:
    """Each stage's predicted wall on the barrier schedule: its last task's end minus its first task's start
    (cost-model stages folded into the ``dbsope reproduce`` stage they run in, ``MODEL_STAGE_OF``)."""
    spans: dict[str, list[float]] = {}
    for d, stage, s in zip(durations, stages, starts, strict=True):
        lo_hi = spans.setdefault(MODEL_STAGE_OF.get(stage, stage), [s, s + d])
        lo_hi[0], lo_hi[1] = min(lo_hi[0], s), max(lo_hi[1], s + d)
    return {k: hi - lo for k, (lo, hi) in spans.items()}


def model_prediction(rates_file: str, speedups: Sequence[str], workers: int) -> dict[str, Any]:
    """The cost model's per-stage wall on ``workers`` and its whole-run wall (``reproduce_cost.py --rates``)."""
    import reproduce_cost as rc

    rates = rc.rates_from_json(json.loads(Path(rates_file).read_text())["rates"])
    rates.estimator_speedup = rc.parse_speedups(list(speedups))
    tasks = rc.paper_plan("paper", False)
    durations = [sum(rates.task_cpu(t).values()) for t in tasks]
    makespan, starts = rc.list_schedule(durations, rc.predecessors(tasks, "barrier"), workers)
    return {
        "wall_s": makespan,
        "cpu_s": sum(durations),
        "stage_wall_s": predicted_stage_wall_s(durations, [t.stage for t in tasks], starts),
        "rates": rates_file,
        "estimator_speedup": list(speedups),
    }


@dataclass(frozen=True)
class VerdictPair:
    """One claim's status (and numbers) in the reference figures and in the run."""

    figure: str
    claim: str
    reference: str
    run: str
    reference_this_run: str
    run_this_run: str


def verdict_rows(sidecar: Mapping[str, Any]) -> list[dict[str, str]]:
    """A sidecar's verdict rows as ``claim`` / ``status`` / ``this_run``: under ``verdict`` (``VerdictTable``; the
    pattern search writes ``this run`` / ``verdict``) or, for Fig. 8, under ``claims``."""
    rows = sidecar.get("verdict") or sidecar.get("claims") or []
    return [
        {
            "claim": r["claim"],
            "status": r.get("status", r.get("verdict", "")),
            "this_run": r.get("this_run", r.get("this run", "")),
        }
        for r in rows
    ]


def claim_key(claim: str) -> str:
    """A claim with its numbers masked: a claim may quote the run's own calibrated threshold (ξ_β)."""
    return re.sub(r"\d[\d.,]*", "#", claim)


def compare_verdicts(reference_dir: Path, run_dir: Path) -> tuple[list[VerdictPair], list[str]]:
    """Every verdict row of the reference sidecars paired with the run's row of the same figure and claim (numbers
    masked, ``claim_key``); also the reference figures the run has no sidecar (or no row) for."""
    pairs: list[VerdictPair] = []
    missing: list[str] = []
    for ref_file in sorted(reference_dir.glob("*.json")):
        ref = verdict_rows(json.loads(ref_file.read_text()))
        if not ref:
            continue
        run_file = run_dir / ref_file.name
        if not run_file.is_file():
            missing.append(ref_file.stem)
            continue
        run_rows = {claim_key(r["claim"]): r for r in verdict_rows(json.loads(run_file.read_text()))}
        for row in ref:
            other = run_rows.get(claim_key(row["claim"]))
            if other is None:
                missing.append(f"{ref_file.stem}: {row['claim']}")
                continue
            pairs.append(
                VerdictPair(
                    ref_file.stem, row["claim"], row["status"], other["status"], row["this_run"], other["this_run"]
                )
            )
    return pairs, missing


def report(
    log: RunLog,
    gnu_time: Mapping[str, float],
    model: Mapping[str, Any] | None,
    pairs: Sequence[VerdictPair],
    missing: Sequence[str],
    workers: int,
) -> str:
    lines = ["| stage | measured wall s | predicted wall s | measured / predicted |", "|---|---|---|---|"]
    predicted = dict(model["stage_wall_s"]) if model else {}
    measured = dict(log.stage_wall_s)
    measured["notebooks"] = sum(log.notebook_wall_s.values())
    for stage, wall in measured.items():
        p = predicted.get(stage)
        lines.append(f"| {stage} | {wall:,.0f} | " + (f"{p:,.0f} | {wall / p:.3f} |" if p else "— | — |"))
    wall = gnu_time["wall_s"]
    cpu = gnu_time["user_cpu_s"] + gnu_time["system_cpu_s"]
    lines.append(
        f"| whole command | {wall:,.0f} ({wall / 3600:.2f} h) | "
        + (
            f"{model['wall_s']:,.0f} ({model['wall_s'] / 3600:.2f} h) | {wall / model['wall_s']:.3f} |"
            if model
            else "— | — |"
        )
    )
    lines.append("")
    lines.append(
        f"whole command: {wall / 3600:.2f} h wall on {workers} workers, {cpu / 3600:.2f} CPU-h "
        f"({cpu / wall:.2f} cores busy on average), largest resident set "
        f"{gnu_time.get('max_rss_gib', float('nan')):.1f} GiB; "
        f"3-h goal {'MET' if wall <= GOAL_WALL_S else 'missed'}"
    )
    if log.notebooks_ok:
        lines.append(
            f"notebooks ok: {log.notebooks_ok[0]}/{log.notebooks_ok[1]}; failed: {log.failed_notebooks or 'none'}"
        )
    same = [p for p in pairs if p.reference == p.run]
    lines.append(
        f"verdicts as in the reference figures: {len(same)} of {len(pairs)}; missing rows: {list(missing) or 'none'}"
    )
    for p in pairs:
        if p.reference != p.run:
            lines.append(
                f"- {p.figure}: {p.claim!r}: reference {p.reference} ({p.reference_this_run}); "
                f"this run {p.run} ({p.run_this_run})"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", required=True, help="the dbsope reproduce log (stdout and stderr)")
    ap.add_argument("--time", required=True, help="/usr/bin/time -v -o output of the same command")
    ap.add_argument("--figures", required=True, help="the run's figures directory")
    ap.add_argument("--reference", default="figures", help="the figures to compare verdicts with (default: figures)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rates", default="benchmarks/results/reproduce_cost_float32.json")
    ap.add_argument("--estimator-speedup", nargs="*", default=["benchmarks/results/estimator_speedups_2026-12-16.json"])
    ap.add_argument("--out", default="", help="write PREFIX.json and PREFIX.txt")
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error(f"--workers must be >= 1, got {args.workers}")
    for name in ("log", "time", "figures", "reference"):
        if not Path(getattr(args, name)).exists():
            ap.error(f"--{name}: {getattr(args, name)} does not exist")
    log = parse_log(Path(args.log).read_text(errors="replace"))
    try:
        gnu_time = parse_gnu_time(Path(args.time).read_text())
    except ValueError as e:
        ap.error(f"--time: {e}")
    model = model_prediction(args.rates, args.estimator_speedup, args.workers) if args.rates else None
    pairs, missing = compare_verdicts(Path(args.reference), Path(args.figures))
    text = report(log, gnu_time, model, pairs, missing, args.workers)
    print(text)
    if args.out:
        from dbsope.io import atomic_write_text

        payload = {
            "log": asdict(log),
            "gnu_time": gnu_time,
            "model": model,
            "workers": args.workers,
            "verdicts": [asdict(p) for p in pairs],
            "missing_verdicts": list(missing),
        }
        atomic_write_text(Path(args.out + ".json"), json.dumps(payload, indent=1, ensure_ascii=False) + "\n")
        atomic_write_text(Path(args.out + ".txt"), text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
