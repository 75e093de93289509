"""Metrics over targets (ope.md §6) on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from dbsope.ope import metrics as m
from dbsope.ope import tabular as tb


def test_rmse_mae_hand() -> None:
    est, tru = np.array([1.0, 2.0, 5.0]), np.array([1.0, 4.0, 2.0])  # errors 0, −2, 3
    assert m.rmse(est, tru) == pytest.approx(np.sqrt(13 / 3))
    assert m.mae(est, tru) == pytest.approx(5 / 3)


def test_spearman_with_ties() -> None:
    """est ranks with a tie: [1, 2.5, 2.5, 4]; truth ranks [1, 2, 3, 4]: ρ = Pearson of ranks = 0.9486833 (= 3/√10)."""
    rho, p = m.spearman(np.array([0.1, 0.5, 0.5, 0.9]), np.array([-3.0, -1.0, 0.0, 2.0]))
    assert rho == pytest.approx(3 / np.sqrt(10))
    assert 0 < p < 1
    assert m.spearman(np.array([3.0, 2.0, 1.0]), np.array([1.0, 2.0, 3.0]))[0] == pytest.approx(-1.0)
    assert np.isnan(m.spearman(np.ones(3), np.array([1.0, 2.0, 3.0]))[0])


def test_regret_with_negative_values() -> None:
    tru = np.array([-1.5, -0.2, 0.8, -0.9])  # max 0.8, min −1.5, span 2.3
    assert m.regret_at_1(np.array([0.0, 1.0, 0.5, -2.0]), tru) == pytest.approx((0.8 + 0.2) / 2.3)
    assert m.regret_at_1(np.array([0.0, 0.0, 1.0, 0.0]), tru) == 0.0
    assert m.regret_at_1(np.array([9.0, 0.0, 0.0, 0.0]), tru) == pytest.approx(1.0)
    # tie at the top of the estimates: mean regret of the tied picks (targets 0 and 2) = (1 + 0)/2
    assert m.regret_at_1(np.array([2.0, 0.0, 2.0, 0.0]), tru) == pytest.approx(0.5)
    assert m.regret_at_1(np.array([1.0, 2.0]), np.array([-1.0, -1.0])) == 0.0


def test_metric_table_and_errors() -> None:
    t = m.metric_table(np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.0]))
    assert t == {
        "rmse": 0.0,
        "mae": 0.0,
        "spearman": pytest.approx(1.0),
        "spearman_p": t["spearman_p"],
        "regret_at_1": 0.0,
    }
    with pytest.raises(ValueError, match="equal"):
        m.rmse(np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="finite"):
        m.mae(np.array([np.nan]), np.array([1.0]))
    with pytest.raises(ValueError, match="level"):
        m.bootstrap_ci(m.rmse, np.ones(3), np.ones(3), rng=np.random.default_rng(0), level=1.5)


def test_bootstrap_ci_over_targets() -> None:
    rng = np.random.default_rng(0)
    tru = rng.normal(size=20)
    est = tru + rng.normal(scale=0.3, size=20)
    lo, hi = m.bootstrap_ci(m.rmse, est, tru, rng=np.random.default_rng(1), n_boot=500)
    assert lo < m.rmse(est, tru) < hi and hi - lo < 0.3
    a = m.bootstrap_ci(m.rmse, est, tru, rng=np.random.default_rng(1), n_boot=500)
    assert a == (lo, hi)  # deterministic under the generator's seed
    assert m.bootstrap_ci(m.mae, tru, tru, rng=np.random.default_rng(2), n_boot=50) == (0.0, 0.0)


def test_bootstrap_ci_over_episodes_covers_truth() -> None:
    """MC mean of 400 on-policy episodes (seed 0): the 95% episode-bootstrap CI contains the exact value."""
    mdp = tb.random_mdp(10, 3, seed=0, reward_noise_std=0.1)
    pi = tb.random_policy(10, 3, seed=1)
    traj = tb.sample_trajectories(mdp, [pi, pi], 200, seed=0)
    lo, hi = m.bootstrap_ci_episodes(
        lambda d: float(d.episode_returns().mean()), traj, rng=np.random.default_rng(0), n_boot=300
    )
    assert lo < tb.exact_value(mdp, pi) < hi and hi - lo < 0.3


def test_mean_std() -> None:
    assert m.mean_std(np.array([1.0, 2.0, 3.0])) == (2.0, 1.0)
    assert m.mean_std(np.array([4.0])) == (4.0, 0.0)
