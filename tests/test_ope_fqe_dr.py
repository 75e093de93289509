"""FQE, DR and WDR (ope.md §5) against exact tabular values; determinism; score-vector actions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from dbsope.data import Trajectories
from dbsope.ope import importance as imp
from dbsope.ope import tabular as tb
from dbsope.ope.dr import DRConfig, doubly_robust, dr, wdr
from dbsope.ope.fqe import FQEConfig, fqe
from dbsope.policy import project_scores

torch.set_num_threads(1)
FAST = FQEConfig(n_iterations=15)


def _setup():
    mdp = tb.random_mdp(10, 3, gamma=0.5, horizon=20, seed=0, reward_noise_std=0.1)
    mus = [tb.random_policy(10, 3, seed=100 + k, temperature=2.0) for k in range(2)]
    targets = [tb.random_policy(10, 3, seed=s) for s in (7, 9, 11)]
    return mdp, mus, targets


def test_fqe_dr_wdr_consistent() -> None:
    """Random MDP (seed 0; 10 states, 3 actions, γ = 0.5, T = 20), 2 behaviours, 3 targets (seeds 7, 9, 11), data
    seed 1, estimator seed 0: at 2 000 episodes FQE, DR and WDR are within 0.05 of the exact value for every target,
    and their RMSE over the targets is less than half that at 10 episodes."""
    mdp, mus, targets = _setup()
    truth = np.array([tb.exact_value(mdp, t) for t in targets])
    errs: dict[int, dict[str, list[float]]] = {}
    for n in (10, 2000):
        traj = tb.sample_trajectories(mdp, mus, n // 2, seed=1)
        errs[n] = {"fqe": [], "dr": [], "wdr": []}
        for t, v in zip(targets, truth):
            f = fqe(traj, t, FAST, seed=0)
            errs[n]["fqe"].append(f.value - v)
            errs[n]["dr"].append(dr(traj, t, fqe_result=f).value - v)
            errs[n]["wdr"].append(wdr(traj, t, fqe_result=f).value - v)
    for name in ("fqe", "dr", "wdr"):
        big, small = np.array(errs[2000][name]), np.array(errs[10][name])
        assert np.all(np.abs(big) < 0.05), (name, big)
        assert np.sqrt(np.mean(big**2)) < 0.5 * np.sqrt(np.mean(small**2)), (name, big, small)


def test_fqe_q_matches_exact_q() -> None:
    """Fitted Q on the logged (s, u) pairs within 0.06 RMS of the exact Q_π (2 000 episodes, seeds as above)."""
    mdp, mus, targets = _setup()
    traj = tb.sample_trajectories(mdp, mus, 1000, seed=1)
    f = fqe(traj, targets[0], FAST, seed=0)
    s = tb.state_index(traj.states.reshape(-1, 10), 10)
    Q = tb.exact_q(mdp, targets[0])
    err = f.q_logged.ravel() - Q[s, traj.actions.ravel()]
    assert np.sqrt(np.mean(err**2)) < 0.06
    np.testing.assert_allclose(f.v_logged.ravel(), (targets[0].table * Q).sum(1)[s], atol=0.15)


def test_fqe_deterministic_under_seed() -> None:
    mdp, mus, targets = _setup()
    traj = tb.sample_trajectories(mdp, mus, 10, seed=2)
    cfg = FQEConfig(n_iterations=3, steps_per_iteration=20)
    a, b, c = (fqe(traj, targets[0], cfg, seed=s) for s in (5, 5, 6))
    assert a.value == b.value
    np.testing.assert_array_equal(a.q_logged, b.q_logged)
    assert a.value != c.value


def test_dr_reduces_to_is_with_zero_model() -> None:
    """Q̂ ≡ 0 ⇒ DR = PDIS and WDR = PDWIS exactly."""
    rng = np.random.default_rng(0)
    r = rng.normal(size=(30, 6))
    b, p = np.log(rng.uniform(0.1, 1, (30, 6))), np.log(rng.uniform(0.1, 1, (30, 6)))
    z = np.zeros_like(r)
    assert doubly_robust(r, b, p, z, z, 0.7) == pytest.approx(imp.pdis(r, b, p, 0.7), rel=1e-12)
    assert doubly_robust(r, b, p, z, z, 0.7, weighted=True) == pytest.approx(imp.pdwis(r, b, p, 0.7), rel=1e-12)


def test_dr_hand_computed_two_step() -> None:
    """n = 1, T = 2, γ = 0.5, ρ = [2, 0.5] (ρ_{0:t} = [2, 1]), r = [1, 3], Q̂ = [0.5, 1], V̂ = [0.25, 2]:
    DR = [2(1 − 0.5) + 0.25] + 0.5[1·(3 − 1) + 2·2] = 1.25 + 3 = 4.25."""
    r = np.array([[1.0, 3.0]])
    b = np.log(np.array([[0.5, 0.5]]))
    p = np.log(np.array([[1.0, 0.25]]))
    q, v = np.array([[0.5, 1.0]]), np.array([[0.25, 2.0]])
    assert doubly_robust(r, b, p, q, v, 0.5) == pytest.approx(4.25)
    # one episode: WDR's normalised weights are all 1 ⇒ [1 − 0.5 + 0.25] + 0.5[(3 − 1) + 2] = 2.75
    assert doubly_robust(r, b, p, q, v, 0.5, weighted=True) == pytest.approx(2.75)


def test_dr_with_exact_q_telescopes_on_deterministic_chain() -> None:
    """Deterministic chain, exact stationary Q: DR = V(s_0) − γ^T mean_i ρ_{0:T−1} V(s_T) exactly."""
    mdp = tb.chain_mdp(4, gamma=0.5, horizon=6)
    mu = tb.TabularPolicy(np.full((4, 2), 0.5))
    pi = tb.TabularPolicy(np.tile([0.2, 0.8], (4, 1)))
    traj = tb.sample_trajectories(mdp, [mu], 200, seed=0)
    Q = tb.exact_q(mdp, pi)
    V = (pi.table * Q).sum(1)
    s = tb.state_index(traj.states.reshape(-1, 4), 4).reshape(200, 6)
    s_T = tb.state_index(traj.next_states[:, -1], 4)
    tlp = imp.target_logp(traj, pi)
    est = doubly_robust(traj.rewards, traj.behavior_logp, tlp, Q[s, traj.actions], V[s], 0.5)
    rho_T = np.exp((tlp - traj.behavior_logp).sum(1))
    assert est == pytest.approx(V[0] - 0.5**6 * np.mean(rho_T * V[s_T]), abs=1e-10)


def test_dr_rejects_foreign_fit_and_bad_arrays() -> None:
    mdp, mus, targets = _setup()
    small = tb.sample_trajectories(mdp, mus, 3, seed=0)
    other = tb.sample_trajectories(mdp, mus, 4, seed=0)
    f = fqe(small, targets[0], FQEConfig(n_iterations=1, steps_per_iteration=1), seed=0)
    with pytest.raises(ValueError, match="fqe_result"):
        dr(other, targets[0], fqe_result=f)
    with pytest.raises(ValueError, match="q_taken"):
        doubly_robust(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 3)), np.zeros((2, 2)), 0.5)
    with pytest.raises(ValueError, match="n_iterations"):
        FQEConfig(n_iterations=0)
    assert isinstance(DRConfig().fqe, FQEConfig)


@dataclasses.dataclass(frozen=True)
class GaussianScores:
    """Score policy N(mean(s), σ² I) on R^D (the pattern controllers' smoothing, mdp.md §5)."""

    weight: np.ndarray  # (state_dim, D)
    sigma: float
    kind: str = "scores"

    def _mean(self, states: np.ndarray) -> np.ndarray:
        return 1 / (1 + np.exp(-states.reshape(len(states), -1) @ self.weight))

    def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        a = self._mean(states) + self.sigma * rng.standard_normal((len(states), self.weight.shape[1]))
        return a, self.log_prob(states, a)

    def log_prob(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        z = (actions - self._mean(states)) / self.sigma
        D = self.weight.shape[1]
        return -0.5 * (z**2).sum(1) - D * np.log(self.sigma) - 0.5 * D * np.log(2 * np.pi)


def test_score_actions_contextual_bandit() -> None:
    """γ = 0, T = 1, states in R^(2,2), scores in R^6, top-3 projection, reward = c·u + N(0, 0.1²); 3 000 episodes
    (seed 0). FQE and DR on the executed action within 0.1 of the Monte-Carlo truth (200 000 draws)."""
    rng = np.random.default_rng(0)
    c = np.array([1.0, 0.8, 0.0, 0.5, 0.2, 0.9])
    mu = GaussianScores(rng.normal(size=(4, 6)) * 0.3, 0.3)
    pi = GaussianScores(rng.normal(size=(4, 6)) * 0.3 + np.where(c > 0.6, 0.6, -0.6), 0.3)
    n = 3000
    s = rng.normal(size=(n, 1, 2, 2)).astype(np.float32)
    a, lp = mu.act(s[:, 0], rng)
    u = project_scores(a, 3)
    r = u @ c + 0.1 * rng.standard_normal(n)
    traj = Trajectories(
        states=s,
        actions=a[:, None].astype(np.float32),
        rewards=r[:, None],
        next_states=s,
        behavior_logp=lp[:, None],
        policy_ids=np.zeros(n, np.int64),
        seeds=np.arange(n),
        gamma=0.0,
        kind="scores",
        env_actions=u[:, None],
    )
    s_mc = rng.normal(size=(200_000, 2, 2))
    truth = float(np.mean(project_scores(pi.act(s_mc, rng)[0], 3) @ c))
    f = fqe(traj, pi, FQEConfig(n_iterations=2, steps_per_iteration=300), seed=0)
    assert abs(f.value - truth) < 0.1, (f.value, truth)
    assert abs(dr(traj, pi, fqe_result=f).value - truth) < 0.1
    assert (
        abs(imp.wis(traj.rewards, traj.behavior_logp, imp.target_logp(traj, pi), 0.0, log_density=True) - truth) < 0.3
    )
    with pytest.raises(ValueError, match="log_density=True"):  # score log-densities exceed 0: not probabilities
        imp.wis(traj.rewards, traj.behavior_logp, imp.target_logp(traj, pi), 0.0)


def _pattern_policies() -> list:
    """The policy shapes of the paper's pattern targets: an actor (σ = 0.1 and σ = 0), a fixed pattern with noise,
    eq.-26 mixtures, and a mixture whose behaviour is itself a mixture (periodic + actor)."""
    from dbsope.agents.actor_critic import Actor, ActorCriticConfig, ScoresPolicy
    from dbsope.agents.mixture import MixturePolicy
    from dbsope.agents.open_loop import FixedPattern, evenly_spaced_pattern

    cfg = ActorCriticConfig(hidden=(16,), n_slots=30, n_pulses=9, state_dim=8)
    torch.manual_seed(0)
    actor, other = ScoresPolicy(Actor(cfg), (2.0, 3.0), 0.1), ScoresPolicy(Actor(cfg), (1.0, 1.0), 0.1)
    periodic = FixedPattern(evenly_spaced_pattern(9, 30), sigma=0.1)
    behaviour = MixturePolicy(periodic, other, 0.3)
    deterministic = ScoresPolicy(actor.actor, (2.0, 3.0), 0.0)
    return [actor, deterministic, periodic, MixturePolicy(actor, other, 0.4), MixturePolicy(actor, behaviour, 0.6)]


def test_distribution_sampler_draws_acts_distribution() -> None:
    """For every pattern policy shape, ``policy.distribution_sampler`` on 40 states: 4 000 draws (seed 3) per state
    and slot have the mean and std of 4 000 ``act`` draws (seed 4) within 5 standard errors (per-slot mean: 5·σ/√n
    with σ the larger sample std; std: 5·σ/√(2n)), and the top-k projection's per-slot frequencies within 0.05; a
    draw at rows r equals the rows' own distribution (a row subset of a mixture keeps its component fraction); the
    same seed gives the same draws; a subclass overriding ``act`` falls back to ``act`` on the rows."""
    from dbsope.agents.actor_critic import ScoresPolicy
    from dbsope.policy import distribution_sampler, top_k

    n = 4000
    states = np.random.default_rng(1).normal(size=(40, 2, 4)).astype(np.float32)
    rows = np.arange(0, 40, 3)
    for pi in _pattern_policies():
        draw = distribution_sampler(pi, states)
        r = np.random.default_rng(3)
        got = np.stack([draw(r, rows) for _ in range(n)])
        assert got.dtype == np.float32 and got.shape == (n, len(rows), 30), pi
        got = got.astype(np.float64)
        r = np.random.default_rng(4)
        ref = np.stack([pi.act(states[rows], r)[0] for _ in range(n)]).astype(np.float64)
        sd = np.maximum(got.std(0), ref.std(0))
        assert np.all(np.abs(got.mean(0) - ref.mean(0)) <= 5 * sd / np.sqrt(n) + 1e-6), pi
        assert np.all(np.abs(got.std(0) - ref.std(0)) <= 5 * sd / np.sqrt(2 * n) + 1e-6), pi
        freq = lambda a: top_k(a.reshape(-1, 30), 9).reshape(a.shape).mean(0)  # noqa: E731
        assert np.abs(freq(got) - freq(ref)).max() <= 0.05, pi
        a, b = draw(np.random.default_rng(7), None), draw(np.random.default_rng(7), None)
        assert a.shape == (40, 30) and np.array_equal(a, b), pi

    class Shifted(ScoresPolicy):
        def act(self, states: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
            a, lp = super().act(states, rng)
            return a + 1, lp

    actor = _pattern_policies()[0]
    shifted = Shifted(actor.actor, actor.state_scale, actor.sigma)
    got = distribution_sampler(shifted, states)(np.random.default_rng(5), rows)
    assert np.array_equal(got, shifted.act(states[rows], np.random.default_rng(5))[0])


def test_top_k_equals_project_scores() -> None:
    """top_k = project_scores on 300 random (B, D, k) with many ties (integer scores, signed zeros, float32 and
    float64), on continuous scores, and on rows with NaN (handed to project_scores)."""
    from dbsope.policy import top_k

    rng = np.random.default_rng(0)
    for _ in range(300):
        D, B = int(rng.integers(1, 30)), int(rng.integers(1, 20))
        k = int(rng.integers(1, D + 1))
        x = rng.integers(-3, 3, size=(B, D)).astype(rng.choice([np.float32, np.float64]))
        x[x == 0] = rng.choice([0.0, -0.0])
        got = top_k(x, k)
        assert got.dtype == np.int8 and np.array_equal(got, project_scores(x, k)), (x, k)
    x = rng.normal(size=(400, 200)).astype(np.float32)
    assert np.array_equal(top_k(x, 90), project_scores(x, 90))
    x[3, 5] = np.nan
    assert np.array_equal(top_k(x, 90), project_scores(x, 90))


def test_fqe_many_fits_each_target_as_fqe_does() -> None:
    """Random MDP seed 0, 100 episodes (data seed 0), 4 backups × 30 steps, 5 targets with seeds 5..9: target j's
    fit in the batch of 5 equals ``fqe`` of target j alone with seed 5 + j and its fit in a batch of 2 or 3 other
    targets, bit for bit (value, Q and V on the logged data, loss history): same seed, same result, whatever the
    batch (issue 21)."""
    from dbsope.ope.fqe import fqe_many

    mdp = tb.random_mdp(10, 3, seed=0)
    traj = tb.sample_trajectories(mdp, [tb.random_policy(10, 3, seed=1)], 100, seed=0)
    pis = [tb.random_policy(10, 3, seed=s) for s in (2, 3, 4, 5, 6)]
    cfg = FQEConfig(n_iterations=4, steps_per_iteration=30)
    five = fqe_many(traj, pis, cfg, seeds=[5, 6, 7, 8, 9])
    two = fqe_many(traj, pis[:2], cfg, seeds=[5, 6])
    other = fqe_many(traj, [pis[4], pis[3], pis[2]], cfg, seeds=[9, 8, 7])
    pairs = [(five[0], two[0]), (five[1], two[1]), (five[2], other[2]), (five[4], other[0])]
    pairs += [(five[j], fqe(traj, pis[j], cfg, seed=5 + j)) for j in range(5)]
    for a, b in pairs:
        assert a.value == b.value
        np.testing.assert_array_equal(a.q_logged, b.q_logged)
        np.testing.assert_array_equal(a.v_logged, b.v_logged)
        np.testing.assert_array_equal(a.loss_history, b.loss_history)
    assert len({f.value for f in five}) == 5
    with pytest.raises(ValueError, match="seeds"):
        fqe_many(traj, pis, cfg, seeds=[1, 2])
    with pytest.raises(ValueError, match="targets"):
        fqe_many(traj, [], cfg, seeds=[])


def test_fqe_many_score_actions_fit_each_target_as_fqe_does() -> None:
    """Score actions (R^6 scores of 3 Gaussian score policies, top-3 executed; 40 episodes × T = 5, γ = 0.5, data
    seed 0; 3 backups × 10 steps, 3 action samples): each target's fit in a batch of 3 (seeds 3, 4, 5) equals
    ``fqe`` of that target alone with its seed, bit for bit."""
    from dbsope.ope.fqe import fqe_many

    rng = np.random.default_rng(0)
    mu, *pis = (GaussianScores(rng.normal(size=(4, 6)) * 0.5, 0.3) for _ in range(4))
    n, T = 40, 5
    s = rng.normal(size=(n, T + 1, 2, 2)).astype(np.float32)
    a, lp = mu.act(s[:, :T].reshape(n * T, 2, 2), rng)
    traj = Trajectories(
        states=s[:, :T],
        actions=a.reshape(n, T, 6).astype(np.float32),
        rewards=rng.normal(size=(n, T)),
        next_states=s[:, 1:],
        behavior_logp=lp.reshape(n, T),
        policy_ids=np.zeros(n, np.int64),
        seeds=np.arange(n),
        gamma=0.5,
        kind="scores",
        env_actions=project_scores(a, 3).reshape(n, T, 6),
    )
    cfg = FQEConfig(n_iterations=3, steps_per_iteration=10, batch_size=32, n_action_samples=3)
    many = fqe_many(traj, pis, cfg, seeds=[3, 4, 5])
    for j, pi in enumerate(pis):
        one = fqe(traj, pi, cfg, seed=3 + j)
        assert many[j].value == one.value
        np.testing.assert_array_equal(many[j].v_logged, one.v_logged)
        np.testing.assert_array_equal(many[j].q_logged, one.q_logged)
    assert len({f.value for f in many}) == 3


def test_evaluation_states_cover_every_next_state() -> None:
    """V̂ is evaluated at the logged states and the next states that are none of them: every next state is found
    at its row, a next state equal to the episode's following logged state reuses that row, and the others (the
    last step of each episode, plus a next state perturbed at (1, 2)) get rows of their own."""
    from dbsope.ope.fqe import _evaluation_states

    mdp = tb.random_mdp(10, 3, seed=0)
    traj = tb.sample_trajectories(mdp, [tb.random_policy(10, 3, seed=1)], 6, seed=0)
    next_states = traj.next_states.copy()
    next_states[1, 2] = next_states[1, 2] + 0.5
    traj = dataclasses.replace(traj, next_states=next_states)
    n, T = traj.n_episodes, traj.horizon
    states, row = _evaluation_states(traj)
    flat_next = traj.next_states.reshape(n * T, -1)
    np.testing.assert_array_equal(states.reshape(len(states), -1)[row], flat_next)
    np.testing.assert_array_equal(states[: n * T], traj.states.reshape(n * T, *traj.states.shape[2:]))
    follows = row.reshape(n, T) == np.arange(n * T).reshape(n, T) + 1
    assert follows[:, :-1].sum() == n * (T - 1) - 1 and not follows[1, 2] and not follows[:, -1].any()
    assert len(states) == n * T + n + 1
