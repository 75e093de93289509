"""DQN frequency controller (paper §3.2, eqs. 14-15; mdp.md §5): configs, exact ε-greedy propensities, learning."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dbsope.agents import dqn
from dbsope.policy import DiscretePolicy

torch.set_num_threads(1)
SCALE = (0.1, 10.0)


def make(cfg: dqn.DQNConfig | None = None, seed: int = 0) -> dqn.DQNAgent:
    return dqn.make_agent(cfg or dqn.DQNConfig(), SCALE, np.random.SeedSequence(seed))


def states(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0, 0.4, (n, 20)), rng.uniform(0, 20, (n, 20))], axis=1).astype(np.float32)


def test_named_configs_are_the_papers_four_learning_rates() -> None:
    assert [c.alpha_q for c in dqn.CONFIGS.values()] == [1e-3, 1e-4, 5e-5, 1e-5]
    assert all(c.epsilon == 0.1 and c.n_actions == 13 for c in dqn.CONFIGS.values())
    with pytest.raises(ValueError, match="config_name must be one of"):
        dqn.get_config("dqn")


@pytest.mark.parametrize("field,value", [("alpha_q", 0.0), ("epsilon", 1.5), ("gamma", -0.1), ("n_actions", 1)])
def test_config_rejects_bad_values_naming_the_parameter(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        dqn.DQNConfig(**{field: value})


def test_epsilon_greedy_probabilities_are_exact() -> None:
    agent = make()
    beh, tgt = agent.policy("behaviour"), agent.policy("target")
    assert isinstance(beh, DiscretePolicy) and beh.kind == "discrete" and beh.n_actions == 13
    s = states(6)
    g = beh.greedy(s)
    np.testing.assert_array_equal(g, np.argmax(beh.q_values(s), axis=1))
    p = beh.probs(s)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(p[np.arange(6), g], 0.9 + 0.1 / 13, rtol=1e-12)
    assert np.all(np.isclose(p, 0.1 / 13) | np.isclose(p, 0.9 + 0.1 / 13))
    pt = tgt.probs(s)
    assert np.all(pt[np.arange(6), g] == 1.0) and pt.sum() == 6.0
    a, lp = beh.act(s, np.random.default_rng(0))
    np.testing.assert_array_equal(lp, beh.log_prob(s, a))
    np.testing.assert_array_equal(lp, np.log(p[np.arange(6), a]))
    assert np.all(tgt.log_prob(s, (g + 1) % 13) == -np.inf)
    with pytest.raises(ValueError, match="integer indices"):
        beh.log_prob(s, np.zeros(6))


def test_sampled_action_frequencies_match_probs() -> None:
    """20 000 draws at one state (seed 2): each action's frequency within 4.5 binomial standard errors."""
    pol = make().policy("behaviour")
    s = np.repeat(states(1), 20_000, axis=0)
    a, _ = pol.act(s, np.random.default_rng(2))
    freq = np.bincount(a, minlength=13) / a.size
    p = pol.probs(s[:1])[0]
    assert np.all(np.abs(freq - p) < 4.5 * np.sqrt(p * (1 - p) / a.size))


def test_eq_15_learns_the_best_frequency_of_a_bandit() -> None:
    """γ = 0, r = −|u − 5|/13: after 600 updates at α = 1e-3 (seed 0) argmax Q = 5 at 50 unseen states."""
    cfg = dataclasses.replace(dqn.DQNConfig(), alpha_q=1e-3, gamma=0.0, batch_size=64, hidden=(64, 64))
    agent = make(cfg)
    s = states(1300, 4)
    a = np.tile(np.arange(13), 100)
    agent.observe(s, a, -np.abs(a - 5) / 13.0, s)
    losses = [agent.update()["q_loss"] for _ in range(600)]
    assert np.mean(losses[-50:]) < 0.1 * np.mean(losses[:10])
    assert np.all(agent.policy("target").greedy(states(50, 8)) == 5)


def test_same_seed_same_agent_and_state_dict_round_trip() -> None:
    cfg = dataclasses.replace(dqn.DQNConfig(), batch_size=8, learning_starts=8, hidden=(16,))

    def run(seed: int) -> dqn.DQNAgent:
        agent = make(cfg, seed)
        rng = np.random.default_rng(1)
        s = states(16)
        a, _ = agent.act(s, rng)
        agent.observe(s, a, rng.normal(size=16), s)
        for _ in range(4):
            agent.update()
        return agent

    a1, a2, a3 = run(0), run(0), run(1)
    s = states(5, 3)
    np.testing.assert_array_equal(a1.policy().q_values(s), a2.policy().q_values(s))
    assert not np.array_equal(a1.policy().q_values(s), a3.policy().q_values(s))
    b = make(cfg, 9)
    b.load_state_dict(a1.state_dict())
    np.testing.assert_array_equal(b.policy().q_values(s), a1.policy().q_values(s))
