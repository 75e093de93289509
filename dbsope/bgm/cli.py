"""``dbsope simulate``: run B brains for one window and report whole-run biomarkers (issue 2, CLI)::

    dbsope simulate --condition pd --dbs-hz 130 --duration-ms 1000 --brains 8 --seed 1 --json

Per brain: the whole-run EI (bgm.md §7.1), firing rates per nucleus from 200 ms on (as the reference statistics),
GPi beta power over the same span (bgm.md §7.2), plus the wall time and the implementation used.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from dbsope.bgm.batch import (
    IMPLS,
    MAX_DBS_HZ,
    MAX_THREADS,
    THREADS_ENV,
    BrainBatch,
    SimulationError,
    check_threads_env,
)
from dbsope.bgm.biomarkers import beta_power, error_index
from dbsope.bgm.params import CONDITIONS, DT_MS, N_CELLS, NUCLEI

SKIP_MS = 200.0
"""Rates and beta skip the first 200 ms, like the EI's scored pulses and the reference statistics."""


def simulate(
    condition: str,
    duration_ms: float,
    n_brains: int,
    seed: int,
    dbs_hz: float = 0.0,
    impl: str = "kernel",
    n_threads: int | None = None,
) -> dict[str, Any]:
    """Run ``n_brains`` brains of ``seed`` and return the CLI's JSON object."""
    sim = BrainBatch.from_seed(condition, seed=seed, n_brains=n_brains, impl=impl, n_threads=n_threads)
    t0 = time.perf_counter()
    rec = sim.run(duration_ms, dbs_hz=dbs_hz)
    wall_s = time.perf_counter() - t0
    skip_ms = SKIP_MS if duration_ms > 2 * SKIP_MS else 0.0
    span_s = (duration_ms - skip_ms) / 1000.0
    rates = {
        nuc: [float((rec.spike_times(nuc, b)[0] >= skip_ms).sum() / N_CELLS / span_s) for b in range(n_brains)]
        for nuc in NUCLEI
    }
    first_ms = int(skip_ms)
    beta = [
        beta_power(rec.gpi_v_1khz[b, first_ms:]) if rec.gpi_v_1khz.shape[1] - first_ms >= 100 else float("nan")
        for b in range(n_brains)
    ]
    ei = [error_index(*rec.spike_times("th", b), rec.smc_onsets_ms[b], duration_ms) for b in range(n_brains)]
    return {
        "condition": condition,
        "dbs_hz": dbs_hz,
        "duration_ms": duration_ms,
        "brains": n_brains,
        "seed": seed,
        "ei": [_finite_or_none(v) for v in ei],
        "rates_hz": rates,
        "beta_mv2": [_finite_or_none(v) for v in beta],
        "wall_s": wall_s,
        "implementation": impl,
        "rates_from_ms": skip_ms,
    }


def _finite_or_none(value: float) -> float | None:
    """JSON has no NaN: an undefined biomarker (e.g. EI with no scored pulse) is reported as null."""
    return float(value) if np.isfinite(value) else None


def _duration_ms(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--duration-ms must be a number, got {text!r}") from None
    if not np.isfinite(value) or value < DT_MS:
        raise argparse.ArgumentTypeError(
            f"--duration-ms must be > 0: a finite number >= {DT_MS:g} ms (one Euler step), got {text}"
        )
    return value


def _dbs_hz(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--dbs-hz must be a number, got {text!r}") from None
    if not 0 <= value < MAX_DBS_HZ:
        raise argparse.ArgumentTypeError(f"--dbs-hz must be in [0, {MAX_DBS_HZ:g}) Hz, got {text}")
    return value


def _integer(name: str, low: int, high: int | None = None):  # type: ignore[no-untyped-def]
    """An argparse type: an integer in [low, high] (high None: no bound), errors naming ``name``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value < low or (high is not None and value > high):
            bound = f">= {low}" if high is None else f"in [{low}, {high}]"
            raise argparse.ArgumentTypeError(f"{name} must be {bound} (an integer), got {text}")
        return value

    return parse


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser(
        "simulate",
        help="simulate B brains (healthy or PD, optional periodic DBS)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--condition", required=True, choices=CONDITIONS)
    p.add_argument("--dbs-hz", type=_dbs_hz, default=0.0, help="periodic DBS frequency, 0 = off (default 0)")
    p.add_argument("--duration-ms", type=_duration_ms, required=True)
    p.add_argument("--brains", type=_integer("--brains", 1), default=1)
    p.add_argument("--seed", type=_integer("--seed", 0), default=0)
    p.add_argument("--impl", choices=IMPLS, default="kernel")
    p.add_argument(
        "--threads",
        type=_integer("--threads", 1, MAX_THREADS),
        default=None,
        help=f"kernel threads, 1..{MAX_THREADS} (default: {THREADS_ENV} or all cores)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    try:
        check_threads_env()
        out = simulate(args.condition, args.duration_ms, args.brains, args.seed, args.dbs_hz, args.impl, args.threads)
    except ValueError as e:  # a size beyond the machine, or a bad DBSOPE_THREADS: a usage error
        print(f"dbsope simulate: {e}", file=sys.stderr)
        return 2
    except SimulationError as e:
        print(f"dbsope simulate: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"{out['condition']}  DBS {out['dbs_hz']:g} Hz  {out['duration_ms']:g} ms  seed {out['seed']}  "
        f"{out['implementation']}  wall {out['wall_s']:.2f} s"
    )
    header = f"{'brain':>5} {'EI':>6} " + " ".join(f"{n + ' Hz':>8}" for n in NUCLEI) + f" {'beta mV²':>9}"
    print(header)
    for b in range(out["brains"]):
        rates = " ".join(f"{out['rates_hz'][n][b]:8.2f}" for n in NUCLEI)
        print(f"{b:>5} {_fmt(out['ei'][b], 6, 3)} {rates} {_fmt(out['beta_mv2'][b], 9, 3)}")
    if out["brains"] > 1:
        rates = " ".join(f"{np.mean(out['rates_hz'][n]):8.2f}" for n in NUCLEI)
        ei = [v for v in out["ei"] if v is not None]
        beta = [v for v in out["beta_mv2"] if v is not None]
        print(
            f"{'mean':>5} {_fmt(np.mean(ei) if ei else None, 6, 3)} {rates} "
            f"{_fmt(np.mean(beta) if beta else None, 9, 3)}"
        )
    return 0


def _fmt(value: float | None, width: int, digits: int) -> str:
    return f"{'n/a':>{width}}" if value is None else f"{value:{width}.{digits}f}"
