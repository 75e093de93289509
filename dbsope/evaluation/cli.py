"""``dbsope evaluate``: the command over ``dbsope.evaluate`` (docs/evaluate.md)::

    dbsope evaluate --problem frequency --policy mypkg.mymodule:make_policy [--data paper:12000 | --data PATH.npz]
                    [--estimators all | pdwis,fqe,...] [--ground-truth 50] [--ci 0.95] [--json out.json]

Bad input (an import path that does not resolve, a policy with actions of the wrong shape, data of the other
problem, an unknown estimator, missing behaviour log-probabilities) is one line on stderr naming the parameter,
exit code 2.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from dbsope.evaluation.policies import SPEC_FORMS, EvaluateInputError
from dbsope.problems import PROBLEM_NAMES

JSON_KEYS: tuple[str, ...] = (
    "problem",
    "profile",
    "policy",
    "data",
    "seed",
    "ci",
    "n_bootstrap",
    "refit_bootstrap",
    "horizon_T_gt",
    "support",
    "weight_diagnostics",
    "ground_truth",
    "units",
    "estimates",
)
"""Top-level keys of ``--json``; ``estimates`` is a list of rows with the DataFrame's columns."""


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser(
        "evaluate",
        help="every offline estimate of your controller (and, on request, the truth)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--problem", choices=list(PROBLEM_NAMES), required=True)
    p.add_argument("--policy", required=True, help=SPEC_FORMS)
    p.add_argument(
        "--data",
        default=None,
        help="paper:N (stored Exp. 5.1 data, N tuples) or PATH.npz (default: paper:12000, the largest stored size)",
    )
    p.add_argument("--repetition", type=int, default=0, help="which stored repetition for paper:N (default 0)")
    p.add_argument("--estimators", default="all", help="all, or method / family names, comma-separated")
    p.add_argument("--ground-truth", type=int, default=None, metavar="N", help="simulate N episodes for the truth")
    p.add_argument("--ci", type=float, default=0.95, help="confidence level of the bootstrap intervals")
    p.add_argument("--n-bootstrap", type=int, default=2000, help="resamples of the cheap (IS) intervals")
    p.add_argument(
        "--refit-ci",
        type=int,
        default=0,
        metavar="B",
        help="also refit the learned estimators B times for their intervals (B fits each)",
    )
    p.add_argument("--seed", type=int, default=None, help="estimator seed (default: Exp. 5.1's of the repetition)")
    p.add_argument(
        "--profile",
        choices=["paper", "smoke"],
        default="paper",
        help="Exp. 5.1 profile: environment, estimator sizes, T_gt (smoke: synthetic simulator)",
    )
    p.add_argument("--json", default=None, metavar="PATH", help="also write the table and the run's description")
    p.add_argument("--data-dir", default=None, help="the artifact cache (default: data/)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from dbsope.evaluation.core import evaluate

    data = args.data or ("paper:12000" if args.profile == "paper" else None)
    if data is None:
        print("dbsope evaluate: --data is required with --profile smoke (smoke:N or PATH.npz)", file=sys.stderr)
        return 2
    try:
        df = evaluate(
            args.policy,
            args.problem,
            data,
            estimators=args.estimators,
            ground_truth=args.ground_truth,
            ci=args.ci,
            n_bootstrap=args.n_bootstrap,
            refit_bootstrap=args.refit_ci,
            seed=args.seed,
            profile=args.profile,
            repetition=args.repetition,
            data_dir=args.data_dir,
        )
    except EvaluateInputError as e:
        print(f"dbsope evaluate: {e}", file=sys.stderr)
        return 2
    print(format_table(df))
    if args.json:
        from dbsope.io import atomic_write_json

        atomic_write_json(Path(args.json), to_document(df))
        print(f"wrote {args.json}")
    return 0


def to_document(df: Any) -> dict[str, Any]:
    """The JSON of a run (``JSON_KEYS``), NaN as null."""
    doc = {k: df.attrs.get(k) for k in JSON_KEYS if k != "estimates"}
    doc["estimates"] = [{k: _clean(v) for k, v in row.items()} for row in df.to_dict(orient="records")]
    return _clean(doc)  # type: ignore[no-any-return]


def format_table(df: Any) -> str:
    a = df.attrs
    lines = [
        f"{a['problem']} | policy {a['policy']} | data {a['data']['source']} ({a['data']['n_episodes']} "
        f"episodes, {a['data']['n_tuples']} tuples) | seed {a['seed']} | T_gt {a['horizon_T_gt']}"
    ]
    if a["support"].get("warning"):
        lines.append(f"SUPPORT WARNING: {a['support']['warning']}")
    elif a["support"].get("note"):
        lines.append(f"support: {a['support']['note']}")
    w = a["weight_diagnostics"]
    lines.append(
        f"IS weights: ESS {w['ess']:.1f} of {a['data']['n_episodes']}, top 1% of episodes hold "
        f"{w['top1pct_weight_share']:.0%} of the weight"
    )
    cols = ["method", "estimate", "ci_low", "ci_high", "stderr", "ess", "heldout_fit", "fit_s", "ci_method"]
    if "truth_mean" in df:
        g = a["ground_truth"]
        lines.append(f"truth: {g['mean']:.4f} +- {g['se']:.4f} (se; {g['n_episodes']} episodes, T_gt {g['T_gt']})")
        cols[5:5] = ["error"]
    lines.append(df[cols].to_string(index=False, float_format=lambda x: f"{x:.4f}"))
    lines.append(f"level {a['ci']:.0%}; {a['units']}")
    return "\n".join(lines)


def _clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _clean(u) for k, u in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(u) for u in v]
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
