"""Actor-critic pattern controller (paper §3.1, eqs. 9-11; mdp.md §5): configs, propensities, learning, seeding."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy import stats

from dbsope.agents import actor_critic as ac
from dbsope.policy import Policy, project_scores

torch.set_num_threads(1)
SCALE = (0.1, 10.0)


def make(cfg: ac.ActorCriticConfig | None = None, seed: int = 0) -> ac.ActorCriticAgent:
    return ac.make_agent(cfg or ac.ActorCriticConfig(), SCALE, np.random.SeedSequence(seed))


def states(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0, 0.4, (n, 20)), rng.uniform(0, 20, (n, 20))], axis=1).astype(np.float32)


def test_named_configs_are_the_papers_four_pairs() -> None:
    pairs = [(c.alpha_u, c.alpha_c) for c in ac.CONFIGS.values()]
    assert pairs == [(5e-5, 5e-4), (1e-5, 1e-4), (5e-6, 5e-5), (1e-6, 1e-5)]
    assert all(c.sigma == 0.1 and c.n_pulses == 90 and c.n_slots == 200 and c.gamma == 0.5 for c in ac.CONFIGS.values())
    with pytest.raises(ValueError, match="config_name must be one of"):
        ac.get_config("nope")


@pytest.mark.parametrize(
    "field,value",
    [
        ("alpha_u", 0.0),
        ("alpha_c", -1.0),
        ("sigma", -0.1),
        ("gamma", 1.0),
        ("n_pulses", 201),
        ("batch_size", 0),
        ("hidden", ()),
    ],
)
def test_config_rejects_bad_values_naming_the_parameter(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        ac.ActorCriticConfig(**{field: value})


def test_policy_protocol_and_exact_gaussian_log_density() -> None:
    agent = make()
    pol = agent.policy("behaviour")
    assert isinstance(pol, Policy) and pol.kind == "scores" and pol.sigma == 0.1
    s = states(3)
    a, lp = pol.act(s, np.random.default_rng(1))
    assert a.shape == (3, 200) and a.dtype == np.float32 and lp.shape == (3,)
    np.testing.assert_allclose(pol.log_prob(s, a), lp, rtol=0, atol=1e-9)
    mean = pol.mean_scores(s)
    assert np.all((mean >= 0) & (mean <= 1))
    ref = stats.norm.logpdf(a.astype(np.float64), loc=mean, scale=0.1).sum(axis=1)
    np.testing.assert_allclose(lp, ref, rtol=1e-10)
    assert np.all(project_scores(a, 90).sum(axis=1) == 90)
    # the target form is the same Gaussian-smoothed actor (mdp.md §5); deterministic is a point density
    np.testing.assert_allclose(agent.policy("target").log_prob(s, a), lp)
    det = agent.policy("deterministic")
    a0, lp0 = det.act(s, np.random.default_rng(0))
    assert np.all(lp0 == 0) and np.all(det.log_prob(s, a0 + 0.01) == -np.inf)
    with pytest.raises(ValueError, match="form"):
        agent.policy("greedy")
    with pytest.raises(ValueError, match="states must have shape"):
        pol.act(np.zeros((2, 40)), np.random.default_rng(0))


def test_exploration_noise_has_sigma_point_one() -> None:
    """Sample std of (noisy − mean) scores over 3 × 200 × 200 draws within 2% of σ = 0.1 (seed 5)."""
    pol = make().policy()
    s = np.repeat(states(3), 200, axis=0)
    a, _ = pol.act(s, np.random.default_rng(5))
    resid = a - pol.mean_scores(s)
    assert abs(resid.std() - 0.1) < 0.002 and abs(resid.mean()) < 0.001


def test_updates_follow_eqs_9_to_11_on_a_bandit() -> None:
    """γ = 0, r = mean(a[:90]) − mean(a[90:]): the critic learns r and the actor (ascending Q) raises the first 90
    scores above the rest; 400 updates at α = 1e-3, seed 0."""
    cfg = dataclasses.replace(
        ac.ActorCriticConfig(),
        alpha_u=1e-3,
        alpha_c=1e-3,
        gamma=0.0,
        batch_size=32,
        learning_starts=32,
        hidden=(64, 64),
    )
    agent = make(cfg)
    rng = np.random.default_rng(0)
    s = states(512, 1)
    a = rng.uniform(0, 1, (512, 200)).astype(np.float32)
    r = a[:, :90].mean(axis=1) - a[:, 90:].mean(axis=1)
    agent.observe(s, a, r, s)
    mean0 = agent.policy().mean_scores(s)
    losses = [agent.update()["critic_loss"] for _ in range(400)]
    assert np.mean(losses[-50:]) < 0.2 * np.mean(losses[:10])
    mean1 = agent.policy().mean_scores(s)
    gap0 = mean0[:, :90].mean() - mean0[:, 90:].mean()
    gap1 = mean1[:, :90].mean() - mean1[:, 90:].mean()
    assert gap1 > gap0 + 0.05, (gap0, gap1)
    assert agent.n_updates == 400


def test_no_update_before_learning_starts() -> None:
    agent = make()
    agent.observe(states(10), np.zeros((10, 200), np.float32), np.zeros(10), states(10))
    assert agent.update() is None and agent.n_updates == 0


def test_same_seed_same_agent_and_state_dict_round_trip() -> None:
    cfg = dataclasses.replace(ac.ActorCriticConfig(), batch_size=8, learning_starts=8, hidden=(16, 16))

    def run(seed: int) -> ac.ActorCriticAgent:
        agent = make(cfg, seed)
        rng = np.random.default_rng(3)
        s = states(20)
        a, _ = agent.act(s, rng)
        agent.observe(s, a, rng.normal(size=20), s)
        for _ in range(5):
            agent.update()
        return agent

    a1, a2, a3 = run(0), run(0), run(1)
    for k, v in a1.actor.state_dict().items():
        assert torch.equal(v, a2.actor.state_dict()[k])
    assert not all(torch.equal(v, a3.actor.state_dict()[k]) for k, v in a1.actor.state_dict().items())
    b = make(cfg, 7)
    b.load_state_dict(a1.state_dict())
    s = states(4, 9)
    np.testing.assert_array_equal(b.policy().mean_scores(s), a1.policy().mean_scores(s))
    assert b.n_updates == 5 and torch.equal(b.generator.get_state(), a1.generator.get_state())


def test_replay_buffer_ring_order() -> None:
    buf = ac.ReplayBuffer(5, 2, (), np.int64)
    for k in range(3):
        buf.add(
            np.full((3, 2), k, np.float32),
            np.arange(3) + 10 * k,
            np.full(3, k, np.float32),
            np.zeros((3, 2), np.float32),
        )
    assert buf.size == 5 and buf.pos == 4
    assert sorted(buf.actions.tolist()) == [11, 12, 20, 21, 22]
    assert math.isclose(float(buf.rewards.sum()), 1 * 2 + 2 * 3)
