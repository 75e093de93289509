"""The small-MDP toolkit: exact values, visitation, policies and the sampler (ope.md §7)."""

from __future__ import annotations

import numpy as np
import pytest

from dbsope.data import Trajectories
from dbsope.ope import tabular as tb


def test_chain_closed_form_matches_bellman() -> None:
    for n, T in ((5, 20), (3, 4), (6, 3)):
        mdp = tb.chain_mdp(n, gamma=0.5, horizon=T)
        right = tb.TabularPolicy(np.tile([0.0, 1.0], (n, 1)))
        assert tb.exact_value(mdp, right) == pytest.approx(tb.chain_value_always_right(n, 0.5, T), abs=1e-12)
    left = tb.TabularPolicy(np.tile([1.0, 0.0], (5, 1)))
    assert tb.exact_value(tb.chain_mdp(5), left) == 0.0


def test_exact_value_matches_monte_carlo() -> None:
    """On-policy MC mean of 4 000 episodes within 4 standard errors of the Bellman value (seed 3)."""
    mdp = tb.random_mdp(10, 3, seed=3, reward_noise_std=0.2)
    pi = tb.random_policy(10, 3, seed=4)
    traj = tb.sample_trajectories(mdp, [pi], 4000, seed=5)
    G = traj.episode_returns()
    se = G.std(ddof=1) / np.sqrt(len(G))
    assert abs(G.mean() - tb.exact_value(mdp, pi)) < 4 * se


def test_exact_q_is_bellman_fixed_point() -> None:
    mdp = tb.random_mdp(12, 3, seed=1)
    pi = tb.random_policy(12, 3, seed=2)
    Q = tb.exact_q(mdp, pi)
    V = (pi.table * Q).sum(1)
    np.testing.assert_allclose(Q, mdp.R + mdp.gamma * mdp.P @ V, atol=1e-12)
    # the stationary value equals the T-step value up to γ^T max|Q|
    assert abs(mdp.d0 @ V - tb.exact_value(mdp, pi)) < mdp.gamma**mdp.horizon * np.abs(Q).max() * 1.01


def test_visitation_solves_flow_equations_and_matches_truncation() -> None:
    mdp = tb.random_mdp(10, 3, seed=0)
    pi = tb.random_policy(10, 3, seed=1)
    d = tb.discounted_visitation(mdp, pi)
    P_pi, _ = tb.policy_transition(mdp, pi)
    np.testing.assert_allclose(d, (1 - mdp.gamma) * mdp.d0 + mdp.gamma * P_pi.T @ d, atol=1e-12)
    assert d.sum() == pytest.approx(1.0) and (d >= 0).all()
    np.testing.assert_allclose(tb.discounted_visitation(mdp, pi, horizon=20), d, atol=1e-5)
    # V = Σ_s d(s) r_π(s) / (1 − γ) for the infinite-horizon value
    _, r_pi = tb.policy_transition(mdp, pi)
    assert d @ r_pi / (1 - mdp.gamma) == pytest.approx(tb.exact_value(mdp, pi, horizon=200), abs=1e-10)


def test_density_ratio_reweights_behaviour_visitation() -> None:
    mdp = tb.random_mdp(10, 3, seed=0)
    pi, mu1, mu2 = (tb.random_policy(10, 3, seed=s) for s in (1, 2, 3))
    w = tb.exact_density_ratio(mdp, pi, [mu1, mu2])
    d_mu = 0.5 * (tb.discounted_visitation(mdp, mu1) + tb.discounted_visitation(mdp, mu2))
    np.testing.assert_allclose(w * d_mu, tb.discounted_visitation(mdp, pi), atol=1e-12)
    np.testing.assert_allclose(tb.exact_density_ratio(mdp, mu1, [mu1]), 1.0, atol=1e-12)


def test_tabular_policy_protocol() -> None:
    pi = tb.random_policy(4, 3, seed=0)
    s = tb.one_hot(np.array([0, 1, 2, 3, 3]), 4)
    np.testing.assert_allclose(pi.probs(s), pi.table[[0, 1, 2, 3, 3]])
    a, lp = pi.act(s, np.random.default_rng(0))
    np.testing.assert_allclose(lp, pi.log_prob(s, a))
    np.testing.assert_allclose(np.exp(lp), pi.table[[0, 1, 2, 3, 3], a])
    mix = tb.mixture_policy(pi, tb.TabularPolicy(np.full((4, 3), 1 / 3)), 0.25)
    np.testing.assert_allclose(mix.table, 0.25 * pi.table + 0.75 / 3)
    with pytest.raises(ValueError, match="one-hot"):
        pi.probs(np.full((2, 4), 0.25, dtype=np.float32))
    with pytest.raises(ValueError, match="table"):
        tb.TabularPolicy(np.array([[0.5, 0.6]]))
    with pytest.raises(ValueError, match="c must be"):
        tb.mixture_policy(pi, pi, 1.5)


def test_sampler_schema_and_logged_propensities() -> None:
    mdp = tb.random_mdp(10, 3, seed=0, reward_noise_std=0.1)
    mus = [tb.random_policy(10, 3, seed=s) for s in (1, 2)]
    traj = tb.sample_trajectories(mdp, mus, 7, seed=9)
    assert isinstance(traj, Trajectories)
    assert traj.states.shape == (14, 20, 10) and traj.actions.shape == (14, 20) and traj.kind == "discrete"
    np.testing.assert_array_equal(traj.policy_ids, np.repeat([0, 1], 7))
    np.testing.assert_array_equal(traj.states[:, 1:], traj.next_states[:, :-1])
    s = tb.state_index(traj.states.reshape(-1, 10), 10).reshape(14, 20)
    for i in range(14):
        mu = mus[traj.policy_ids[i]]
        np.testing.assert_allclose(traj.behavior_logp[i], np.log(mu.table[s[i], traj.actions[i]]))
        assert (mdp.P[s[i, :-1], traj.actions[i, :-1], s[i, 1:]] > 0).all()


def test_sampler_deterministic_and_nested() -> None:
    mdp = tb.random_mdp(10, 3, seed=0)
    mus = [tb.random_policy(10, 3, seed=s) for s in (1, 2)]
    a = tb.sample_trajectories(mdp, mus, 5, seed=1)
    b = tb.sample_trajectories(mdp, mus, 5, seed=1)
    big = tb.sample_trajectories(mdp, mus, 9, seed=1)
    c = tb.sample_trajectories(mdp, mus, 5, seed=2)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(big.first_k_per_policy(5).actions, a.actions)
    np.testing.assert_array_equal(big.first_k_per_policy(5).seeds, a.seeds)
    assert not np.array_equal(a.actions, c.actions)


def test_empirical_visitation_matches_exact() -> None:
    """γ^t-weighted state frequencies of 3 000 episodes match d_π (truncated at T) within 0.01 (seed 11)."""
    mdp = tb.random_mdp(10, 3, seed=2)
    pi = tb.random_policy(10, 3, seed=3)
    traj = tb.sample_trajectories(mdp, [pi], 3000, seed=11)
    p = np.broadcast_to(mdp.gamma ** np.arange(mdp.horizon), traj.rewards.shape)
    emp = (traj.states * p[..., None]).sum((0, 1)) / p.sum()
    np.testing.assert_allclose(emp, tb.discounted_visitation(mdp, pi, horizon=mdp.horizon), atol=0.01)


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="gamma"):
        tb.random_mdp(gamma=1.0)
    with pytest.raises(ValueError, match="n_states"):
        tb.chain_mdp(1)
    mdp = tb.random_mdp(4, 2, seed=0)
    with pytest.raises(ValueError, match="behaviour table"):
        tb.sample_trajectories(mdp, [tb.random_policy(5, 2, seed=0)], 3, seed=0)
    with pytest.raises(ValueError, match="n_episodes_per_policy"):
        tb.sample_trajectories(mdp, [tb.random_policy(4, 2, seed=0)], 0, seed=0)
