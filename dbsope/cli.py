"""The ``dbsope`` command line (console script ``dbsope.cli:main``)::

    dbsope figures [--profile paper] [--only fig02 fig05 ...] [--timeout-s S]   # every notebooks/fig*.ipynb
    dbsope notebook fig02_neuron_activity [-p seed=3] [--profile smoke]             # one notebook
    dbsope simulate ...                                                          # the simulator (dbsope.bgm.cli)
    dbsope reproduce --profile {smoke,paper} [--fresh] [--only fig09] [--workers N | --scheduler ADDR]
    dbsope check-notebooks [--strip]                                             # source-notebook hygiene
    dbsope cache verify                                                          # re-hash every artifact in data/
    dbsope cache rebuild-manifest                                                # MANIFEST from the verified artifacts
    dbsope cache clean                                                           # stale data/.tmp staging directories

Notebooks run through ``dbsope.notebooks.run_notebook``. ``-p key=value`` values are Python literals
(``3``, ``2.5``, ``True``, ``None``, ``[1, 2]``); anything else is taken as a string. Every handler returns an exit
code: 0 success, 1 a failure while running, 2 a usage error.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dbsope.config import PROFILE_NAMES


def parse_assignment(text: str) -> tuple[str, Any]:
    """``"key=value"`` → ``(key, value)`` with ``value`` a Python literal when it parses as one, else the string."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip().isidentifier():
        raise argparse.ArgumentTypeError(f"expected key=value with a Python identifier as key, got {text!r}")
    try:
        value: Any = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    return key.strip(), value


def _add_run_options(p: argparse.ArgumentParser, default_timeout_s: float | None) -> None:
    p.add_argument("--profile", choices=PROFILE_NAMES, default="smoke", help="run profile (default: smoke)")
    p.add_argument(
        "--timeout-s",
        type=float,
        default=default_timeout_s,
        help="per-cell execution timeout in seconds (default: no limit)",
    )
    p.add_argument("--figures-dir", default=None, help="where figures and executed notebooks go (default: figures/)")
    p.add_argument("--data-dir", default=None, help="the artifact cache (default: data/)")
    p.add_argument("--log-output", action="store_true", help="stream each cell's output while it runs")


def _stream_cell_output(enabled: bool) -> bool:
    """Route papermill's cell-output log (``log_output=True``) to stderr; returns ``enabled``."""
    if enabled:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger = logging.getLogger("papermill")
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    return enabled


def _cmd_figures(args: argparse.Namespace) -> int:
    from dbsope.notebooks import NotebookError, NotebookSkipped, list_notebooks, run_notebook

    log_output = _stream_cell_output(args.log_output)
    notebooks = list_notebooks()
    if args.only:
        chosen, unknown = [], []
        for wanted in args.only:
            exact = [nb for nb in notebooks if nb.stem == wanted]
            matches = exact or [nb for nb in notebooks if nb.stem.startswith(wanted)]
            if not matches:
                unknown.append(wanted)
            chosen.extend(m for m in matches if m not in chosen)
        if unknown:
            print(
                f"dbsope figures: no notebook matches {unknown}; notebooks: {[nb.stem for nb in notebooks]}",
                file=sys.stderr,
            )
            return 2
        notebooks = chosen
    if not notebooks:
        print("dbsope figures: no notebooks/fig*.ipynb yet; nothing to run")
        return 0
    failures, skipped = [], []
    for nb in notebooks:
        print(f"[{args.profile}] {nb.stem} ...", flush=True)
        try:
            run = run_notebook(
                nb,
                profile=args.profile,
                figures_dir=args.figures_dir,
                data_dir=args.data_dir,
                timeout_s=args.timeout_s,
                log_output=log_output,
                cached_only=args.cached_only,
            )
        except NotebookSkipped as e:
            skipped.append(nb.stem)
            print(f"[{args.profile}] {nb.stem} SKIPPED (cached-only): {e}", flush=True)
            continue
        except (NotebookError, ValueError) as e:
            failures.append(nb.stem)
            print(f"[{args.profile}] {nb.stem} FAILED: {e}", flush=True)
            continue
        print(
            f"[{args.profile}] {nb.stem} ok in {run.wall_s:.1f} s: {', '.join(p.name for p in run.figures)}", flush=True
        )
    print(
        f"{len(notebooks) - len(failures) - len(skipped)}/{len(notebooks)} notebooks ok"
        + (f"; failed: {failures}" if failures else "")
        + (f"; skipped, their {args.profile}-profile artifacts are not in data/ yet: {skipped}" if skipped else "")
    )
    return 1 if failures else 0


def _cmd_notebook(args: argparse.Namespace) -> int:
    from dbsope.notebooks import NotebookError, run_notebook

    try:
        run = run_notebook(
            args.name,
            profile=args.profile,
            parameters=dict(args.parameter),
            figures_dir=args.figures_dir,
            data_dir=args.data_dir,
            output_dir=args.output_dir,
            timeout_s=args.timeout_s,
            log_output=_stream_cell_output(args.log_output),
        )
    except (FileNotFoundError, ValueError) as e:
        print(f"dbsope notebook: {e}", file=sys.stderr)
        return 2
    except NotebookError as e:
        print(f"dbsope notebook: {e}", file=sys.stderr)
        return 1
    print(
        f"{run.name} ok in {run.wall_s:.1f} s: executed notebook {run.executed}; "
        f"figures {', '.join(str(p) for p in run.figures)}"
    )
    return 0


def _cmd_check_notebooks(args: argparse.Namespace) -> int:
    from dbsope.notebooks import check_source_notebook, list_notebooks, strip_outputs

    notebooks = [Path(p) for p in args.paths] or list_notebooks()
    bad = 0
    for nb in notebooks:
        if args.strip and strip_outputs(nb):
            print(f"{nb}: outputs stripped")
        problems = check_source_notebook(nb)
        bad += bool(problems)
        for problem in problems:
            print(f"{nb}: {problem}")
    print(f"{len(notebooks) - bad}/{len(notebooks)} notebooks clean")
    return 1 if bad else 0


def _cmd_cache_verify(args: argparse.Namespace) -> int:
    from dbsope.cache import Cache, CacheError

    store = Cache(args.data_dir)
    problems = store.verify()
    for problem in problems:
        print(problem)
    try:
        listed = f"{len(store.manifest()['artifacts'])} artifacts in the MANIFEST"
    except CacheError:
        listed = "no readable MANIFEST"
    print(f"{store.root}: {listed}, {len(problems)} problems")
    return 1 if problems else 0


def _cmd_cache_rebuild(args: argparse.Namespace) -> int:
    from dbsope.cache import Cache

    store = Cache(args.data_dir)
    if not store.root.is_dir():
        print(f"dbsope cache rebuild-manifest: {store.root} is not a directory", file=sys.stderr)
        return 2
    manifest, left_out = store.rebuild_manifest_report()
    for problem in left_out:
        print(problem)
    print(f"{store.manifest_path}: {len(manifest['artifacts'])} verified artifacts recorded, {len(left_out)} left out")
    return 1 if left_out else 0


def _cmd_cache_clean(args: argparse.Namespace) -> int:
    from dbsope.cache import Cache

    removed = Cache(args.data_dir).clean_tmp()
    for path in removed:
        print(f"removed {path}")
    print(f"{len(removed)} stale staging directories removed")
    return 0


def _register_simulate(subparsers: argparse._SubParsersAction) -> None:
    """Let the simulator add ``dbsope simulate`` (dbsope/bgm/cli.py); skip quietly while that module is absent."""
    try:
        bgm_cli = importlib.import_module("dbsope.bgm.cli")
    except ModuleNotFoundError as e:
        if e.name == "dbsope.bgm.cli":
            return
        error: Exception = e
    except Exception as e:  # a broken simulator must not take the figure commands down with it
        error = e
    else:
        bgm_cli.register(subparsers)
        return
    p = subparsers.add_parser("simulate", help="run the basal-ganglia simulator (unavailable: import failed)")
    p.set_defaults(func=lambda _args: _report_import_error(error))


def _report_import_error(error: Exception) -> int:
    print(f"dbsope simulate: dbsope.bgm.cli failed to import: {type(error).__name__}: {error}", file=sys.stderr)
    return 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dbsope",
        description="Reproduce Gao et al. (ICCPS 2022): figures, notebooks and the basal-ganglia simulator.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("figures", help="run every notebooks/fig*.ipynb (or --only some) with papermill")
    _add_run_options(p, default_timeout_s=None)
    p.add_argument("--only", nargs="+", metavar="FIG", default=[], help="notebook names or prefixes, e.g. fig02")
    p.add_argument(
        "--cached-only",
        action="store_true",
        help="never compute a missing cached artifact: skip that notebook instead (make figures uses it)",
    )
    p.set_defaults(func=_cmd_figures)

    p = sub.add_parser("notebook", help="run one notebook with parameters")
    p.add_argument("name", help="a notebook name (fig02_neuron_activity) or path")
    p.add_argument(
        "-p",
        "--parameter",
        action="append",
        type=parse_assignment,
        default=[],
        metavar="KEY=VALUE",
        help="a notebook parameter (repeatable); values are Python literals or strings",
    )
    _add_run_options(p, default_timeout_s=None)
    p.add_argument("--output-dir", default=None, help="where the executed notebook goes (default: figures dir)")
    p.set_defaults(func=_cmd_notebook)

    p = sub.add_parser("check-notebooks", help="check source notebooks: no outputs, one parameters cell, title")
    p.add_argument("paths", nargs="*", help="notebooks to check (default: notebooks/fig*.ipynb)")
    p.add_argument("--strip", action="store_true", help="strip outputs first")
    p.set_defaults(func=_cmd_check_notebooks)

    p = sub.add_parser("cache", help="artifact cache maintenance")
    cache_sub = p.add_subparsers(dest="cache_command", metavar="ACTION", required=True)
    for action, func, text in (
        ("verify", _cmd_cache_verify, "re-hash every artifact and check the MANIFEST and the layout of data/"),
        ("rebuild-manifest", _cmd_cache_rebuild, "rewrite MANIFEST.json from the artifacts that verify"),
        ("clean", _cmd_cache_clean, "remove staging directories in data/.tmp left by killed processes"),
    ):
        q = cache_sub.add_parser(action, help=text)
        q.add_argument("--data-dir", default=None, help="the artifact cache (default: data/)")
        q.set_defaults(func=func)

    _register_simulate(sub)
    from dbsope.experiments import reproduce

    reproduce.register(sub)
    importlib.import_module("dbsope.evaluation.cli").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command. Bad input (``ValueError``/``TypeError``, e.g. a config field out of range) is a usage
    error, exit 2; a corrupted cache, an unreachable scheduler or a missing file exit 1; both print one line
    naming the problem instead of a traceback."""
    from dbsope.cache import CacheError

    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    name = " ".join(str(a) for a in (args.command, getattr(args, "cache_command", None)) if a)
    try:
        return int(args.func(args))
    except (ValueError, TypeError) as e:
        print(f"dbsope {name}: {e}", file=sys.stderr)
        return 2
    except (CacheError, OSError, MemoryError) as e:  # ConnectionError is an OSError
        print(f"dbsope {name}: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
