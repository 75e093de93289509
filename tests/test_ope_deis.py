"""DEIS (ope.md §4): the kernel loss term by term, the learned ratio against the flow equations, consistency."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dbsope.ope import tabular as tb
from dbsope.ope.deis import DEISConfig, deis, kernel_loss, median_bandwidth

torch.set_num_threads(1)


def test_kernel_loss_is_the_six_term_expansion() -> None:
    """vᵀKv equals ope.md §4's expansion (γ² on K(s', s'), w_i w_j products, one batch) plus the constant."""
    g = torch.Generator().manual_seed(0)
    B, M, D, gamma, h = 7, 5, 3, 0.5, 1.3
    x, xn, x0 = (torch.randn(k, D, generator=g, dtype=torch.float64) for k in (B, B, M))
    w = torch.rand(B, generator=g, dtype=torch.float64) + 0.5
    beta = torch.rand(B, generator=g, dtype=torch.float64) * 2
    k = lambda a, b: torch.exp(-(torch.cdist(a, b) ** 2) / (2 * h**2))  # noqa: E731
    p = torch.full((B,), 1.0 / B, dtype=torch.float64)
    wb, pw = p * w * beta, p * w
    expected = (
        gamma**2 * wb @ k(xn, xn) @ wb
        + pw @ k(x, x) @ pw
        - 2 * gamma * wb @ k(xn, x) @ pw
        + 2 * gamma * (1 - gamma) * wb @ k(xn, x0).mean(1)
        - 2 * (1 - gamma) * pw @ k(x, x0).mean(1)
        + (1 - gamma) ** 2 * k(x0, x0).mean()
    )
    got = kernel_loss(w, w * beta, x, xn, x0, gamma, h)
    assert float(got) == pytest.approx(float(expected), rel=1e-10)
    assert float(got) >= 0.0
    # w ≡ 0 leaves only the initial-state constant: not a minimiser when the flow equation can be satisfied
    zero = kernel_loss(torch.zeros(B, dtype=torch.float64), torch.zeros(B, dtype=torch.float64), x, xn, x0, gamma, h)
    assert float(zero) == pytest.approx(float((1 - gamma) ** 2 * k(x0, x0).mean()))


def test_kernel_loss_zero_at_true_ratio_on_exact_distributions() -> None:
    """On a tabular MDP with every (s, u, s') weighted by its exact probability under d_μ and s0 by d0, the exact
    ratio makes the population discrepancy (ope.md §4, γ = 0.5, unit bandwidth) vanish and w ≡ 1 does not."""
    mdp = tb.random_mdp(6, 2, seed=3, dirichlet_alpha=0.3)
    mu, pi = tb.random_policy(6, 2, seed=1), tb.random_policy(6, 2, seed=2, temperature=0.5)
    d_mu = tb.discounted_visitation(mdp, mu)
    w_true = tb.exact_density_ratio(mdp, pi, [mu])
    eye = torch.eye(6, dtype=torch.float64)
    # enumerate (s, a, s') with probability d_μ(s) μ(a|s) P(s'|s, a): weights enter as p_i
    S, A, S2 = np.meshgrid(np.arange(6), np.arange(2), np.arange(6), indexing="ij")
    S, A, S2 = S.ravel(), A.ravel(), S2.ravel()
    prob = d_mu[S] * mu.table[S, A] * mdp.P[S, A, S2]
    beta = pi.table[S, A] / mu.table[S, A]

    def loss(w_state: np.ndarray) -> float:
        wp = torch.as_tensor(prob * w_state[S])
        wbp = torch.as_tensor(prob * w_state[S] * beta)
        x, xn = eye[S], eye[S2]
        K = lambda a, b: torch.exp(-(torch.cdist(a, b) ** 2) / 2)  # noqa: E731
        d0 = torch.as_tensor(mdp.d0)
        term = (
            0.25 * wbp @ K(xn, xn) @ wbp
            + wp @ K(x, x) @ wp
            - 2 * 0.5 * wbp @ K(xn, x) @ wp
            + 2 * 0.5 * 0.5 * wbp @ K(xn, eye) @ d0
            - 2 * 0.5 * wp @ K(x, eye) @ d0
            + 0.25 * d0 @ K(eye, eye) @ d0
        )
        return float(term)

    assert abs(loss(w_true)) < 1e-12
    assert loss(np.ones(6)) > 1e-6


def test_median_bandwidth() -> None:
    x = torch.tensor([[0.0], [1.0], [3.0]])
    assert median_bandwidth(x) == pytest.approx(2.0)  # distances 1, 3, 2
    assert median_bandwidth(torch.zeros(4, 2)) == 1.0
    same = torch.tensor([[0.0], [0.0], [0.0], [2.0]])  # distances 0, 0, 0, 2, 2, 2 → median 1 > 0
    assert median_bandwidth(same) == pytest.approx(1.0)


def test_learned_ratio_matches_flow_equations() -> None:
    """Sparse random MDP (seed 0, Dirichlet α = 0.1; 10 states, 3 actions, γ = 0.5, T = 20), behaviours softmax
    seeds 100, 101 at temperature 3, near-deterministic targets (seeds 7, 9, temperature 0.3), 2 000 episodes (data
    seed 1), DEIS seed 0 with default config: corr(w(s), exact d_π/d_mix) ≥ 0.95 on the 10 one-hot states."""
    mdp = tb.random_mdp(10, 3, seed=0, reward_noise_std=0.1, dirichlet_alpha=0.1)
    mus = [tb.random_policy(10, 3, seed=100 + k, temperature=3.0) for k in range(2)]
    traj = tb.sample_trajectories(mdp, mus, 1000, seed=1)
    for s in (7, 9):
        pi = tb.random_policy(10, 3, seed=s, temperature=0.3)
        w_exact = tb.exact_density_ratio(mdp, pi, mus)
        res = deis(traj, pi, seed=0)
        w = res.ratio(tb.one_hot(np.arange(10), 10))
        assert np.corrcoef(w, w_exact)[0, 1] >= 0.95, (w.round(2), w_exact.round(2))
        assert np.ptp(w_exact) > 0.4  # the ratio is far from constant, so the correlation is informative
        assert res.w_logged.shape == (2000, 20) and np.all(res.loss_history >= 0)


def test_deis_consistent() -> None:
    """Random MDP seed 0 (α = 0.5), behaviours seeds 100, 101 at temperature 2, targets seeds 7, 9, 11, data seed 1,
    DEIS seed 0, 500 steps of batch 128: within 0.05 of the exact value at 2 000 episodes for every target; RMSE over
    targets
    at 2 000 episodes below half the RMSE at 100 episodes."""
    mdp = tb.random_mdp(10, 3, gamma=0.5, horizon=20, seed=0, reward_noise_std=0.1)
    mus = [tb.random_policy(10, 3, seed=100 + k, temperature=2.0) for k in range(2)]
    targets = [tb.random_policy(10, 3, seed=s) for s in (7, 9, 11)]
    truth = np.array([tb.exact_value(mdp, t) for t in targets])
    cfg = DEISConfig(n_steps=500, batch_size=128, n_initial=32)
    err = {}
    for n in (100, 2000):
        traj = tb.sample_trajectories(mdp, mus, n // 2, seed=1)
        err[n] = np.array([deis(traj, t, cfg, seed=0).value for t in targets]) - truth
    assert np.all(np.abs(err[2000]) < 0.05), err
    assert np.sqrt(np.mean(err[2000] ** 2)) < 0.5 * np.sqrt(np.mean(err[100] ** 2)), err


def test_deis_deterministic_under_seed() -> None:
    mdp = tb.random_mdp(10, 3, seed=0)
    mus = [tb.random_policy(10, 3, seed=1)]
    traj = tb.sample_trajectories(mdp, mus, 20, seed=0)
    pi = tb.random_policy(10, 3, seed=2)
    cfg = DEISConfig(n_steps=30, batch_size=64, n_initial=16)
    a, b, c = (deis(traj, pi, cfg, seed=s) for s in (3, 3, 4))
    assert a.value == b.value
    np.testing.assert_array_equal(a.w_logged, b.w_logged)
    assert a.value != c.value


def test_deis_bad_inputs() -> None:
    with pytest.raises(ValueError, match="batch_size"):
        DEISConfig(batch_size=0)
    with pytest.raises(ValueError, match="log_ratio_clip"):
        DEISConfig(log_ratio_clip=-1.0)
    mdp = tb.random_mdp(4, 2, seed=0)
    pi = tb.TabularPolicy(np.array([[0.5, 0.5]] * 4))
    traj = tb.sample_trajectories(mdp, [pi], 5, seed=0)
    forced = dataclasses.replace(traj, behavior_logp=np.full(traj.rewards.shape, np.log(1e-40)))
    with pytest.raises(ValueError, match="log_ratio_clip"):
        deis(forced, pi, DEISConfig(n_steps=1))


def test_deis_many_target_does_not_depend_on_the_other_targets() -> None:
    """Random MDP seed 0, 100 episodes (data seed 0), 50 steps of batch 64, seed 5: target j's ratio fitted in a
    batch of 5 targets equals its fit in a batch of 2 or 3 other ones (same j), bit for bit; ``deis`` of one target
    equals its fit as j = 0 of a batch to 1e-6 (a batch of one may take other matrix kernels: float rounding only);
    the targets share the bandwidth."""
    from dbsope.ope.deis import deis_many

    mdp = tb.random_mdp(10, 3, seed=0)
    traj = tb.sample_trajectories(mdp, [tb.random_policy(10, 3, seed=1)], 100, seed=0)
    pis = [tb.random_policy(10, 3, seed=s) for s in (2, 3, 4, 5, 6)]
    cfg = DEISConfig(n_steps=50, batch_size=64, n_initial=16)
    five = deis_many(traj, pis, cfg, seed=5)
    two = deis_many(traj, pis[:2], cfg, seed=5)
    other = deis_many(traj, [pis[4], pis[3], pis[2]], cfg, seed=5)
    for a, b in ((five[0], two[0]), (five[1], two[1]), (five[2], other[2])):
        assert a.value == b.value
        np.testing.assert_array_equal(a.w_logged, b.w_logged)
        np.testing.assert_array_equal(a.loss_history, b.loss_history)
    assert deis(traj, pis[0], cfg, seed=5).value == pytest.approx(five[0].value, rel=1e-6)
    assert len({r.bandwidth for r in five}) == 1 and len({r.value for r in five}) == 5
    with pytest.raises(ValueError, match="targets"):
        deis_many(traj, [], cfg)
