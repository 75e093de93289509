"""The RL rows of Figs. 5-6 and the partial-data behaviour of Figs. 5-7: trained controllers run on the open-loop
runs' PD brains, cached, deterministic; a controller that is not stored is named, not silently dropped."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dbsope import cache
from dbsope.envs.core import EnvConfig
from dbsope.envs.open_loop import run_open_loop
from dbsope.experiments import controlled_activity as ca
from dbsope.experiments.controller_runs import ARTIFACT_KIND, controller_rows, controller_series
from dbsope.experiments.open_loop_runs import OpenLoopFigConfig

torch.set_num_threads(1)
FIG = OpenLoopFigConfig(n_brains=2, n_windows=1)


@pytest.mark.parametrize("problem,name", [("frequency", "dqn_aq1e-3"), ("pattern", "ac_au5e-5_ac5e-4")])
def test_rl_rows_run_on_the_open_loop_brains_and_are_cached(problem: str, name: str, tmp_path: Path) -> None:
    series, info = controller_series(FIG, problem, name, "smoke", data_dir=tmp_path, train_if_missing=True)
    reference = run_open_loop(EnvConfig(), "pd", 0.0, FIG.n_brains, 1, FIG.seed)
    np.testing.assert_array_equal(series.seeds, reference.seeds)
    np.testing.assert_array_equal(series.warmup_states, reference.warmup_states)  # same brains, same warm-up
    assert series.states.shape == (2, 1, 2, 20) and np.all(np.isfinite(series.states))
    assert info["config_name"] == name and info["episode"] == 2 and info["training_profile"] == "smoke"
    if problem == "pattern":
        assert info["pulse_hz_mean"] == 45.0
    else:
        assert 0.0 <= info["pulse_hz_mean"] <= 180.0
    again, info2 = controller_series(FIG, problem, name, "smoke", data_dir=tmp_path)
    np.testing.assert_array_equal(again.states, series.states)
    assert info2 == info
    assert len(list((tmp_path / ARTIFACT_KIND).iterdir())) == 1


def test_missing_controllers_are_named_not_dropped(tmp_path: Path) -> None:
    rows, missing = controller_rows(FIG, "smoke", data_dir=tmp_path)
    assert rows == {} and set(missing) == {"pattern", "frequency"}
    assert "python -m dbsope.agents.training --profile smoke --problem pattern" in missing["pattern"]
    cfg = ca.ControlledActivityConfig(training_profile="smoke", train_if_missing=False, duration_ms=2000.0)
    with pytest.raises(cache.CacheMiss, match="no RL controller is stored"):
        ca.simulate_controlled_activity(cfg, data_dir=str(tmp_path))


def test_fig07_draws_the_rows_it_has(tmp_path: Path) -> None:
    from dbsope.agents import training as tr

    tr.train_controllers("frequency", "dqn_aq1e-4", "smoke", data_dir=tmp_path)
    cfg = ca.ControlledActivityConfig(
        training_profile="smoke", train_if_missing=False, duration_ms=2000.0, frequency_config="dqn_aq1e-4"
    )
    rows, missing = ca.simulate_controlled_activity(cfg, data_dir=str(tmp_path))
    assert set(rows) == {"frequency"} and set(missing) == {"pattern"}
    assert rows["frequency"]["config_name"] == "dqn_aq1e-4" and len(rows["frequency"]["window_e_bar"]) == 1


def test_training_summaries_give_every_curve_and_the_evaluation(tmp_path: Path) -> None:
    from dbsope.agents import training as tr
    from dbsope.experiments.controller_runs import CURVE_FIELDS, training_summaries

    empty, missing = training_summaries("smoke", data_dir=tmp_path)
    assert empty == {} and "--problem frequency" in missing["frequency"]
    tr.train_controllers("frequency", None, "smoke", data_dir=tmp_path)
    summaries, missing = training_summaries("smoke", data_dir=tmp_path)
    assert set(summaries) == {"frequency"} and set(missing) == {"pattern"}
    s = summaries["frequency"]
    assert set(s["curves"]) == set(tr.config_names("frequency")) and s["best"] in s["curves"]
    for curve in s["curves"].values():
        assert set(CURVE_FIELDS) <= set(curve) and all(len(v) == 2 for v in curve.values())
    assert set(s["evaluation"]) == {*tr.config_names("frequency"), *tr.baseline_policies()}
