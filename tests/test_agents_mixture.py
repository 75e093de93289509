"""Synthetic mixture targets of paper eq. (26): exact probabilities c·π + (1 − c)·μ for both policy kinds."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from dbsope.agents import actor_critic as ac
from dbsope.agents import dqn
from dbsope.agents.mixture import MIXTURE_WEIGHTS, MixturePolicy, synthetic_targets
from dbsope.agents.open_loop import FixedPattern, PeriodicFrequency, evenly_spaced_pattern

torch.set_num_threads(1)
SCALE = (0.1, 10.0)


def states(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0, 0.4, (n, 20)), rng.uniform(0, 20, (n, 20))], axis=1).astype(np.float32)


def test_discrete_mixture_is_exact() -> None:
    q = dqn.make_agent(dqn.DQNConfig(), SCALE, np.random.SeedSequence(0))
    pi, mu = q.policy("target"), PeriodicFrequency(180.0)
    s = states(4)
    for c in MIXTURE_WEIGHTS:
        m = MixturePolicy(pi, mu, c)
        np.testing.assert_allclose(m.probs(s), c * pi.probs(s) + (1 - c) * mu.probs(s), rtol=1e-12)
        a, lp = m.act(s, np.random.default_rng(1))
        np.testing.assert_allclose(np.exp(lp), m.probs(s)[np.arange(4), a], rtol=1e-12)
        np.testing.assert_allclose(m.log_prob(s, a), lp)


def test_discrete_mixture_sampling_frequency() -> None:
    """c = 0.6 between two point masses: the share of π's action over 20 000 draws is 0.6 ± 0.015 (seed 3)."""
    m = MixturePolicy(PeriodicFrequency(45.0), PeriodicFrequency(180.0), 0.6)
    a, _ = m.act(np.zeros((20_000, 2, 20)), np.random.default_rng(3))
    assert abs(np.mean(a == 3) - 0.6) < 0.015 and set(np.unique(a)) == {3, 12}


def test_scores_mixture_density_is_the_mixture_of_gaussians() -> None:
    actor = ac.make_agent(ac.ActorCriticConfig(), SCALE, np.random.SeedSequence(0)).policy()
    fixed = FixedPattern(evenly_spaced_pattern(), sigma=0.1)
    s = states(3)
    m = MixturePolicy(actor, fixed, 0.4)
    assert m.kind == "scores"
    a, lp = m.act(s, np.random.default_rng(2))
    d_pi = stats.norm.pdf(a.astype(np.float64), actor.mean_scores(s), 0.1).prod(axis=1)
    d_mu = stats.norm.pdf(a.astype(np.float64), fixed.pattern.astype(np.float64), 0.1).prod(axis=1)
    # the product of 200 densities overflows float64 less than its log; compare logs of the mixture
    ref = np.log(0.4 * d_pi + 0.6 * d_mu)
    np.testing.assert_allclose(lp, ref, rtol=1e-9)
    with pytest.raises(TypeError, match="discrete"):
        m.probs(s)


def test_synthetic_targets_and_validation() -> None:
    pi, mu = PeriodicFrequency(45.0), PeriodicFrequency(0.0)
    targets = synthetic_targets(pi, mu, name="pi1")
    assert [t.c for t in targets] == [0.2, 0.4, 0.6, 0.8] and targets[0].name == "pi1_c0.2"
    with pytest.raises(ValueError, match="c must be in"):
        MixturePolicy(pi, mu, 1.2)
    with pytest.raises(ValueError, match="same kind"):
        MixturePolicy(pi, FixedPattern(evenly_spaced_pattern()), 0.5)
    m0, m1 = MixturePolicy(pi, mu, 0.0), MixturePolicy(pi, mu, 1.0)
    s = np.zeros((2, 2, 20))
    np.testing.assert_array_equal(m0.probs(s), mu.probs(s))
    np.testing.assert_array_equal(m1.log_prob(s, np.array([3, 3])), [0.0, 0.0])
