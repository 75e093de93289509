"""Every notebooks/fig*.ipynb: clean as a source file, and runs at profile ``smoke`` writing its declared figures.

Parametrised over ``dbsope.notebooks.list_notebooks()``, so notebooks are picked up as they are added; skipped when
there are none yet. Runs write into per-test temporary figures/ and data/ directories, never the repository's.

After the run, ``NUMBER_CHECKS`` compares at least one plotted quantity per notebook, read from its JSON sidecar,
with the same quantity computed here directly through the API at the smoke profile (the stages the notebook
stored in the test's data/ are loaded, the rest recomputed). The sidecar value is looked up by *content*: some
numeric array or number of the sidecar must equal the API's (``_find``), so renaming keys or restyling the
sidecar does not break the check, while a wrong, stale or mislabelled number does.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dbsope.notebooks import check_source_notebook, declared_figures, figure_files, list_notebooks, run_notebook

SMOKE_CELL_TIMEOUT_S = 600.0
NOTEBOOKS = list_notebooks()
CASES = [pytest.param(nb, id=nb.stem) for nb in NOTEBOOKS] or [
    pytest.param(None, id="none", marks=pytest.mark.skip(reason="no notebooks/fig*.ipynb yet"))
]


@pytest.mark.parametrize("notebook", CASES)
def test_source_notebook_is_clean(notebook: Path) -> None:
    assert check_source_notebook(notebook) == []


@pytest.mark.timeout(1800)
@pytest.mark.parametrize("notebook", CASES)
def test_notebook_runs_at_smoke_profile(notebook: Path, tmp_path: Path) -> None:
    figures = tmp_path / "figures"
    run = run_notebook(
        notebook, profile="smoke", figures_dir=figures, data_dir=tmp_path / "data", timeout_s=SMOKE_CELL_TIMEOUT_S
    )
    assert run.executed == figures / f"{notebook.stem}.ipynb" and run.executed.is_file()
    expected = figure_files(notebook, figures)
    assert len(expected) == 3 * len(declared_figures(notebook))
    for path in expected:
        assert path.is_file() and path.stat().st_size > 0, f"{notebook.stem} did not write {path.name}"
    sidecars = {}
    for name in declared_figures(notebook):
        sidecars[name] = sidecar = json.loads((figures / f"{name}.json").read_text())
        assert sidecar["figure"] == name
    assert check_source_notebook(notebook) == [], "running must not modify the source notebook"
    check = NUMBER_CHECKS.get(notebook.stem)
    assert check is not None, f"{notebook.stem}: add a number check (NUMBER_CHECKS) comparing a plotted quantity"
    n_checked = check(sidecars)
    assert n_checked >= 1


# ------------------------------------------------------------------------------------------------ number checks
def _numbers(node: Any, path: str = "") -> Iterator[tuple[str, np.ndarray]]:
    """Every number and every (nested) numeric list of a sidecar, with its JSON path."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(node, list):
        try:
            arr = np.asarray(node, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and arr.size:
            yield path, arr
        else:
            for i, v in enumerate(node):
                yield from _numbers(v, f"{path}[{i}]")
    elif isinstance(node, (int, float)) and not isinstance(node, bool):
        yield path, np.asarray(float(node))


def _find(sidecar: dict, want: Any, what: str, rtol: float = 1e-6, atol: float = 1e-9) -> str:
    """The path of a sidecar number/array equal to ``want`` (NaN equal to NaN); fails naming ``what``."""
    want = np.asarray(want, dtype=np.float64)
    for path, arr in _numbers(sidecar):
        if arr.shape == want.shape and np.allclose(arr, want, rtol=rtol, atol=atol, equal_nan=True):
            return path
    raise AssertionError(f"no number in the sidecar equals the API's {what} ({np.round(want, 6).ravel()[:8]} ...)")


def _check_fig02(sidecars: dict) -> int:
    from dbsope.config import resolve
    from dbsope.experiments.neuron_activity import PROFILES, NeuronActivityConfig, simulate_neuron_activity

    side = sidecars["fig02_neuron_activity"]
    panels = simulate_neuron_activity(resolve(NeuronActivityConfig, PROFILES, "smoke"))
    for key, p in panels.items():
        _find(side, p["ei"], f"{key} EI")
        _find(side, p["beta_mv2"], f"{key} beta")
        for n, r in p["rates_hz"].items():
            _find(side, r, f"{key} {n} rate")
    return len(panels)


def _check_open_loop(row: int, name: str) -> Callable[[dict], int]:
    def check(sidecars: dict) -> int:
        from dbsope.config import resolve
        from dbsope.experiments.open_loop_runs import (
            FIG_PROFILES,
            OpenLoopFigConfig,
            open_loop_figure_runs,
            with_warmup_series,
        )

        runs = open_loop_figure_runs(resolve(OpenLoopFigConfig, FIG_PROFILES, "smoke"))
        for key in ("healthy", "pd"):
            y = with_warmup_series(runs[key])[1 + row]
            _find(sidecars[name], y.mean(axis=0), f"{key} mean curve")
            _find(sidecars[name], y.std(axis=0), f"{key} std curve")
        return 2

    return check


def _check_fig07(sidecars: dict) -> int:
    from dbsope.config import resolve
    from dbsope.experiments.controlled_activity import PROFILES, ControlledActivityConfig, simulate_controlled_activity

    rows, _ = simulate_controlled_activity(resolve(ControlledActivityConfig, PROFILES, "smoke"))
    side = sidecars["fig07_controlled_activity"]
    for key, r in rows.items():
        _find(side, r["window_e_bar"], f"{key} window ē")
        _find(side, r["window_beta_bar_mv2"], f"{key} window β̄")
        _find(side, np.asarray(r["dbs_onsets_ms"]), f"{key} DBS onsets")
    return len(rows)


def _check_fig08(sidecars: dict) -> int:
    import torch

    from dbsope.ope.dlmdp import DLMDP, ActionEncoding, DLMDPConfig

    model = DLMDP(
        DLMDPConfig(action=ActionEncoding.top_k(k=90, dim=200), latent_dim=16),
        (2, 20),
        torch.Generator().manual_seed(0),
    )
    _find(sidecars["fig08_dlmdp_architecture"], sum(p.numel() for p in model.parameters()), "DL-MDP parameter count")
    return 1


def _check_benchmark(problem: str, name: str) -> Callable[[dict], int]:
    def check(sidecars: dict) -> int:
        from dbsope.experiments.ope_benchmark import benchmark_config, run_benchmark

        result = run_benchmark(benchmark_config(problem, "smoke"))
        _find(sidecars[name], result.truths, "ground-truth values of the targets")
        _find(sidecars[name], result.behaviour_truths, "ground-truth values of the behaviours")
        for method, est in result.estimates.items():
            _find(sidecars[name], est, f"{method} estimates")
        return 2 + len(result.estimates)

    return check


def _check_fig11(sidecars: dict) -> int:
    from dbsope.config import resolve
    from dbsope.experiments import ope_rl

    cfg = resolve(ope_rl.OpeRLConfig, ope_rl.PROFILES, "smoke")
    curves = ope_rl.curves(ope_rl.run_experiment(cfg))
    for method, c in curves.items():
        _find(sidecars["fig11_ope_enriched_dqn"], np.asarray(c["values"]).mean(axis=0), f"{method} mean return curve")
    return len(curves)


def _check_fig05_pattern_search(sidecars: dict) -> int:
    """The held-out PD-without-DBS reference recomputed from scratch (a fresh data dir), and the count of patterns."""
    import tempfile

    from dbsope.config import resolve
    from dbsope.experiments.pattern_search_plan import PROFILES, PatternSearchConfig, run_plan, validate

    cfg = resolve(PatternSearchConfig, PROFILES, "smoke")
    side = sidecars["fig05_pattern_search"]
    with tempfile.TemporaryDirectory() as fresh:
        pd = validate(cfg, {"dbs_hz": 0.0}, fresh)
    _find(side, pd["e_bar"]["mean"], "held-out ē of PD without DBS")
    _find(side, pd["beta_bar"]["mean"], "held-out β̄ of PD without DBS")
    _find(side, run_plan(cfg)["n_patterns_evaluated"], "number of patterns evaluated")
    return 3


NUMBER_CHECKS: dict[str, Callable[[dict], int]] = {
    "fig02_neuron_activity": _check_fig02,
    "fig05_error_index": _check_open_loop(0, "fig05_error_index"),
    "fig05_pattern_search": _check_fig05_pattern_search,
    "fig06_beta_power": _check_open_loop(1, "fig06_beta_power"),
    "fig07_controlled_activity": _check_fig07,
    "fig08_dlmdp_architecture": _check_fig08,
    "fig09_ope_pattern": _check_benchmark("pattern", "fig09_ope_pattern"),
    "fig10_ope_frequency": _check_benchmark("frequency", "fig10_ope_frequency"),
    "fig11_ope_enriched_dqn": _check_fig11,
}
"""notebook stem → check(sidecars by figure name) → number of quantities compared."""
