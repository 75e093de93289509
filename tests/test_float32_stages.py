"""``benchmarks/float32_stages.py``: the statistics and the tolerance rule that compare a float32 stage task with its
stored float64 artifact, on inputs with known answers; the stage list matches the cost model's tasks."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import float32_stages as f32  # noqa: E402


def test_stat_is_mean_and_standard_error_over_units() -> None:
    s = f32.Stat.of(np.array([1.0, 2.0, 3.0, 6.0]))
    assert (s.mean, s.n) == (3.0, 4)
    assert s.se == pytest.approx(np.std([1, 2, 3, 6], ddof=1) / 2.0)


def test_compare_passes_within_and_fails_beyond_the_tolerance() -> None:
    a, b = f32.Stat(1.0, 0.3, 10), f32.Stat(0.0, 0.4, 10)  # combined se 0.5: z = 2
    row = f32.compare(a, b)
    assert row["z"] == pytest.approx(2.0) and row["diff"] == 1.0 and row["pass"]
    assert not f32.compare(f32.Stat(1.6, 0.3, 10), b)["pass"]  # z = 3.2
    assert f32.compare(f32.Stat(-1.4, 0.3, 10), b)["z"] == pytest.approx(-2.8)
    assert f32.compare(a, b, tolerance_se=1.5)["pass"] is False
    assert f32.compare(f32.Stat(0.2, 0.0, 5), f32.Stat(0.2, 0.0, 5))["pass"]
    assert not f32.compare(f32.Stat(0.2, 0.0, 5), f32.Stat(0.3, 0.0, 5))["pass"]


def test_compare_false_alarm_rate_on_two_samples_of_one_distribution() -> None:
    # 2 000 pairs of independent samples (n = 8 brains each, the smallest n the benchmark uses) of the same
    # distribution, seed 0: the 3-SE rule (a t-like statistic with ~14 degrees of freedom) flags ≈ 1 % of them;
    # the bound 3 % leaves room for the sampling error of the rate itself (±0.5 %).
    rng = np.random.default_rng(0)
    flagged = sum(
        not f32.compare(f32.Stat.of(rng.normal(1.0, 0.2, 8)), f32.Stat.of(rng.normal(1.0, 0.2, 8)))["pass"]
        for _ in range(2000)
    )
    assert flagged / 2000 < 0.03
    shifted = sum(
        not f32.compare(f32.Stat.of(rng.normal(1.5, 0.2, 8)), f32.Stat.of(rng.normal(1.0, 0.2, 8)))["pass"]
        for _ in range(200)
    )
    assert shifted / 200 > 0.9  # a shift of 5 combined standard errors (0.5 against se 0.1) is found


def test_calibration_xi_beta_propagates_both_groups_errors() -> None:
    healthy = np.array([[2.0, 2.2, 2.4], [3.0, 3.0, 3.0], [2.5, 2.5, 2.5]])
    pd = np.array([[16.0, 16.0, 16.0], [18.0, 18.0, 18.0], [20.0, 20.0, 20.0]])
    e = np.full((3, 3), 0.1)
    stats = f32.calibration_stats(healthy, pd, e, e)
    h, p = f32.Stat.of(healthy.mean(-1)), f32.Stat.of(pd.mean(-1))
    assert stats["xi_beta_mv2"].mean == pytest.approx(0.5 * (h.mean + p.mean))
    assert stats["xi_beta_mv2"].se == pytest.approx(0.5 * math.hypot(h.se, p.se))
    assert stats["pd_beta_bar_mv2"] == p and stats["healthy_e_bar"].se == 0.0


def test_open_loop_and_behaviour_statistics() -> None:
    from dbsope.data import Trajectories

    states = np.zeros((4, 3, 2, 20), dtype=np.float32)
    states[:, :, 0] = np.arange(4.0)[:, None, None] / 10
    states[:, :, 1] = 5.0
    ol = f32.open_loop_stats({"pd": states})
    assert ol["pd/e_bar"].mean == pytest.approx(0.15) and ol["pd/beta_bar_mv2"] == f32.Stat(5.0, 0.0, 4)
    n, T = 4, 3
    traj = Trajectories(
        states=states,
        actions=np.array([[0, 1, 2]] * n),
        rewards=np.tile([1.0, 0.0, 1.0], (n, 1)),
        next_states=states,
        behavior_logp=np.zeros((n, T)),
        policy_ids=np.zeros(n, dtype=np.int64),
        seeds=np.arange(n),
        gamma=0.5,
        kind="discrete",
    )
    b = f32.behaviour_stats(traj, freqs_hz=(0.0, 15.0, 30.0))
    assert b["return_discounted"].mean == pytest.approx(1.25) and b["mean_reward"].mean == pytest.approx(2 / 3)
    assert b["freq_hz"] == f32.Stat(15.0, 0.0, 4) and b["e_bar"].mean == pytest.approx(0.15)
    assert "freq_hz" not in f32.behaviour_stats(traj)
    gt = f32.ground_truth_stats(traj.rewards, traj.episode_returns())
    assert gt["value"].mean == pytest.approx(1.25) and gt["mean_reward"].n == 4


def test_stages_are_tasks_of_the_cost_model() -> None:
    for name, stage in f32.STAGES.items():
        task = stage.task()
        assert task.brain_s > 0, name
    assert f32.STAGES["gt_frequency_0"].task().name == "ope_frequency/gt_0"
    assert f32.STAGES["data_pattern_r0_b0"].task().brain_s == 15 * 201 * 2.0


def test_run_stages_refuses_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="scratch must not be the stored data directory"):
        f32.run_stages(["calibration"], str(tmp_path), str(tmp_path))
    with pytest.raises(ValueError, match="unknown"):
        f32.run_stages(["training"], str(tmp_path / "scratch"), str(tmp_path))
