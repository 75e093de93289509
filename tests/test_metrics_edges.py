"""Edges of dbsope.ope.metrics that its mutation run (docs/mutation.md) showed untested: exact bootstrap
quantiles (reproduced from the same generator), the smallest valid sizes and levels, float64 arithmetic,
constant inputs without warnings, and exact messages; plus a seed-independent coverage test of the bootstrap."""

from __future__ import annotations

import dataclasses
import re
import warnings

import numpy as np
import pytest

from dbsope.data import Trajectories
from dbsope.ope import metrics as m
from dbsope.ope import tabular as tb


def test_bootstrap_ci_is_the_percentile_interval_of_its_resamples() -> None:
    est, tru = np.array([0.1, 0.5, 0.2, 0.9, 0.4]), np.array([0.0, 0.6, 0.1, 1.0, 0.2])
    for level in (0.9, 0.5):
        got = m.bootstrap_ci(m.mae, est, tru, rng=np.random.default_rng(3), n_boot=300, level=level)
        idx = np.random.default_rng(3).integers(0, 5, size=(300, 5))
        vals = np.array([m.mae(est[i], tru[i]) for i in idx])
        a = (1 - level) / 2
        assert got == (float(np.quantile(vals, a)), float(np.quantile(vals, 1 - a)))
    default = m.bootstrap_ci(m.mae, est, tru, rng=np.random.default_rng(4))
    assert default == m.bootstrap_ci(m.mae, est, tru, rng=np.random.default_rng(4), n_boot=2000, level=0.95)
    calls = []
    m.bootstrap_ci(lambda e, t: calls.append(1) or m.mae(e, t), est, tru, rng=np.random.default_rng(4))
    assert len(calls) == 2000  # the default n_boot


def test_bootstrap_ci_resamples_every_target() -> None:
    """Two targets, errors 0 and 10: a quarter of the resamples hold only the first, so the 2.5 % quantile is 0."""
    lo, hi = m.bootstrap_ci(m.mae, np.array([0.0, 10.0]), np.zeros(2), rng=np.random.default_rng(0), n_boot=400)
    assert (lo, hi) == (0.0, 10.0)


def test_bootstrap_ci_of_an_always_nan_metric() -> None:
    lo, hi = m.bootstrap_ci(
        lambda e, t: m.spearman(e, t)[0], np.ones(4), np.arange(4.0), rng=np.random.default_rng(0), n_boot=20
    )
    assert np.isnan(lo) and np.isnan(hi)


def _two_policy_data(n0: int, n1: int) -> Trajectories:
    mdp = tb.random_mdp(4, 2, seed=0, horizon=3)
    traj = tb.sample_trajectories(mdp, [tb.random_policy(4, 2, seed=1)], n0 + n1, seed=0)
    return dataclasses.replace(traj, policy_ids=np.concatenate([np.zeros(n0, np.int64), np.ones(n1, np.int64)]))


def test_bootstrap_ci_episodes_resamples_within_each_policy() -> None:
    traj = _two_policy_data(3, 7)
    seen = []

    def estimator(d) -> float:
        seen.append(np.bincount(d.policy_ids, minlength=2).tolist())
        return float(d.episode_returns().mean())

    level = 0.8
    got = m.bootstrap_ci_episodes(estimator, traj, rng=np.random.default_rng(5), n_boot=50, level=level)
    assert all(c == [3, 7] for c in seen)
    rng = np.random.default_rng(5)
    vals = []
    for _ in range(50):
        idx = np.concatenate([g[rng.integers(0, len(g), size=len(g))] for g in (np.arange(3), np.arange(3, 10))])
        vals.append(float(traj.select(idx).episode_returns().mean()))
    assert got == pytest.approx((float(np.quantile(vals, 0.1)), float(np.quantile(vals, 0.9))), rel=1e-12)
    seen.clear()
    m.bootstrap_ci_episodes(estimator, traj, rng=np.random.default_rng(5))
    assert len(seen) == 200  # the default n_boot


def test_ci_arguments() -> None:
    e = np.arange(3.0)
    assert m.bootstrap_ci(m.mae, e, e, rng=np.random.default_rng(0), n_boot=1) == (0.0, 0.0)
    with pytest.raises(ValueError, match=r"^n_boot must be >= 1, got 0$"):
        m.bootstrap_ci(m.mae, e, e, rng=np.random.default_rng(0), n_boot=0)
    for level in (0.0, 1.0):
        with pytest.raises(ValueError, match=re.escape(f"level must be in (0, 1), got {level}")):
            m.bootstrap_ci(m.mae, e, e, rng=np.random.default_rng(0), level=level)


def test_spearman_edges() -> None:
    assert m.spearman(np.array([1.0, 2.0]), np.array([3.0, 5.0]))[0] == pytest.approx(1.0)
    assert m.spearman(np.array([0.0, 1.0, 0.5]), np.array([0.0, 1.0, 0.5]))[0] == pytest.approx(1.0)  # ptp 1
    assert m.spearman(np.array([0.0, 0.5, 0.25]), np.array([0.0, 1.0, 0.5]))[0] == pytest.approx(1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a constant side is answered here, never handed to scipy
        for e, t in [(np.ones(3), np.arange(3.0)), (np.arange(3.0), np.ones(3)), (np.ones(1), np.ones(1))]:
            rho, p = m.spearman(e, t)
            assert np.isnan(rho) and np.isnan(p)


def test_float64_arithmetic_and_messages() -> None:
    big = np.array([2**40], dtype=np.int64)
    assert m.rmse(big, np.zeros(1, np.int64)) == float(2**40)  # int64 squares would overflow
    assert m.mae(np.zeros(1, np.int64), big) == float(2**40)
    with pytest.raises(ValueError, match=r"^estimates and truths must be finite$"):
        m.rmse(np.array([np.inf]), np.array([0.0]))
    x = np.random.default_rng(0).random(1000).astype(np.float32)
    assert m.mean_std(x) == (float(x.astype(np.float64).mean()), float(x.astype(np.float64).std(ddof=1)))
    assert m.mean_std([1.0, 3.0]) == (2.0, float(np.sqrt(2.0)))
    with pytest.raises(ValueError, match=r"^values must be non-empty$"):
        m.mean_std([])


def test_bootstrap_coverage_over_many_seeds() -> None:
    """Seed-independent coverage: 200 independent data sets (seeds 0..199) of 100 on-policy episodes from a random
    MDP (seed 0; γ 0.5, T 20); the 90 % episode-bootstrap interval (200 resamples, generator seed 1000 + data seed)
    of the mean return must cover the exact value in 180 ± 3·sqrt(200·0.9·0.1) ≈ 180 ± 12.7 of the 200 (the
    binomial tolerance; the percentile bootstrap of a mean is close to nominal at n = 100)."""
    mdp = tb.random_mdp(6, 2, seed=0, reward_noise_std=0.1)
    pi = tb.random_policy(6, 2, seed=1)
    truth = tb.exact_value(mdp, pi)
    n_sets, level = 200, 0.9
    covered = 0
    for s in range(n_sets):
        traj = tb.sample_trajectories(mdp, [pi], 100, seed=s)
        lo, hi = m.bootstrap_ci_episodes(
            lambda d: float(d.episode_returns().mean()),
            traj,
            rng=np.random.default_rng(1000 + s),
            n_boot=200,
            level=level,
        )
        covered += lo <= truth <= hi
    tol = 3 * np.sqrt(n_sets * level * (1 - level))
    assert abs(covered - n_sets * level) <= tol, (
        f"coverage {covered}/{n_sets}, expected {n_sets * level:.0f} ± {tol:.1f}"
    )
