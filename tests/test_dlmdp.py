"""Tests of the DL-MDP (paper §4.1, eqs. 16–25), its feed-forward ablation and the synthetic linear-Gaussian MDP."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr

from dbsope.ope import linear_gaussian as lg
from dbsope.ope.dlmdp import (
    DLMDP,
    TRAINING_PROFILES,
    ActionEncoding,
    DLMDPConfig,
    RolloutConfig,
    evaluate_policies,
    fit_dlmdp,
    gaussian_nll,
    kl_to_standard_normal,
    load_checkpoint,
    rollout,
    save_checkpoint,
    transitions,
    truncation_horizon,
)
from dbsope.ope.feedforward import FeedForwardConfig, FeedForwardMDP, fit_feedforward
from dbsope.policy import project_scores

torch.set_num_threads(1)

TRUTH_EPISODES = 4000  # Monte-Carlo episodes per target for the true values (standard error ≈ 0.015)


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def discrete_problem() -> dict:
    """Frequency-like synthetic MDP: 3 behaviour policies × 160 episodes × T = 20 (9 600 tuples; paper: 12 000), 10
    targets."""
    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="discrete"))
    behaviour = [lg.frequency_policy(mdp, o, g, width=0.4) for o, g in [(0.2, 0.5), (0.5, 0.5), (0.8, 1.0)]]
    targets = [
        lg.frequency_policy(mdp, o, g)
        for o, g in [(0.0, 0.0), (0.3, 0.0), (0.6, 0.0), (0.9, 0.0), (1.0, 0.0), (0.5, 1.0), (0.7, 1.5), (0.4, 2.0)]
    ]
    targets += [lg.MixturePolicy(targets[3], behaviour[0], 0.5), lg.MixturePolicy(targets[0], behaviour[2], 0.6)]
    truth, truth_se, horizon = lg.monte_carlo_values(mdp, targets, TRUTH_EPISODES, seed=11)
    traj = lg.sample(mdp, behaviour, 160, 20, seed=12)
    cfg = DLMDPConfig(action=mdp.action_encoding, n_steps=1000, batch_size=256, eval_every=100, seed=3)
    fit = fit_dlmdp(traj, cfg, progress=False)
    return dict(
        mdp=mdp,
        behaviour=behaviour,
        targets=targets,
        truth=truth,
        truth_se=truth_se,
        horizon=horizon,
        traj=traj,
        cfg=cfg,
        fit=fit,
    )


@pytest.fixture(scope="module")
def scores_problem() -> dict:
    """Pattern-like synthetic MDP with 20 slots, top-9 execution: 2 behaviour policies × 10 episodes × T = 10."""
    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="scores", action_dim=20, k=9))
    behaviour = [lg.pattern_policy(mdp, a, g, sigma=0.3) for a, g in [(0.2, 0.5), (0.8, 1.0)]]
    traj = lg.sample(mdp, behaviour, 10, 10, seed=5)
    return dict(mdp=mdp, behaviour=behaviour, traj=traj)


# ------------------------------------------------------------------------------------------------ building blocks
def test_truncation_horizon_matches_mdp_rule() -> None:
    assert truncation_horizon(0.5, 1.0, 1e-4) == 15  # mdp.md §6
    for gamma, bound, tol in [(0.5, 1.36, 1e-4), (0.9, 1.0, 1e-3), (0.99, 2.0, 1e-2), (0.3, 5.0, 1e-6)]:
        T = truncation_horizon(gamma, bound, tol)
        assert gamma**T * bound / (1 - gamma) <= tol < gamma ** (T - 1) * bound / (1 - gamma)
    assert truncation_horizon(0.0, 1.0) == 1
    with pytest.raises(ValueError, match="gamma"):
        truncation_horizon(1.0, 1.0)


def test_action_encoding_one_hot_and_top_k() -> None:
    enc = ActionEncoding.one_hot(13)
    np.testing.assert_array_equal(enc.encode(np.array([0, 12])), np.eye(13, dtype=np.float32)[[0, 12]])
    with pytest.raises(ValueError, match=r"\[0, 13\)"):
        enc.encode(np.array([13]))
    with pytest.raises(ValueError, match="integer"):
        enc.encode(np.array([0.5]))
    enc = ActionEncoding.top_k(k=90, dim=200)
    scores = np.random.default_rng(0).random((4, 200))
    binary = project_scores(scores, 90)
    np.testing.assert_array_equal(enc.encode(scores), binary)  # policy scores -> executed slots
    np.testing.assert_array_equal(enc.encode(binary), binary)  # logged executed slots map to themselves
    assert enc.encode(scores).sum(axis=1).tolist() == [90] * 4
    with pytest.raises(ValueError, match="last dimension 200"):
        enc.encode(scores[:, :10])
    with pytest.raises(ValueError, match="kind"):
        ActionEncoding("onehot", 3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="k must be in"):
        ActionEncoding.top_k(k=0, dim=200)


def test_config_validation_names_the_parameter() -> None:
    enc = ActionEncoding.one_hot(3)
    with pytest.raises(ValueError, match="heldout_fraction"):
        DLMDPConfig(action=enc, heldout_fraction=0.0)
    with pytest.raises(ValueError, match="latent_dim"):
        DLMDPConfig(action=enc, latent_dim=0)
    with pytest.raises(TypeError, match="ActionEncoding"):
        DLMDPConfig(action="one_hot")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_episodes"):
        RolloutConfig(n_episodes=1)


def test_loss_terms_match_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    mean, std, y = torch.randn(5, 4, generator=g), torch.rand(5, 4, generator=g) + 0.1, torch.randn(5, 4, generator=g)
    normal = torch.distributions.Normal(mean, std)
    torch.testing.assert_close(gaussian_nll(y, mean, std), -normal.log_prob(y).sum(-1))
    ref = torch.distributions.kl_divergence(normal, torch.distributions.Normal(0.0, 1.0)).sum(-1)
    torch.testing.assert_close(kl_to_standard_normal(mean, std), ref)


def test_architecture_has_paper_sizes() -> None:
    cfg = DLMDPConfig(action=ActionEncoding.top_k(k=90, dim=200))
    model = DLMDP(cfg, (2, 20), torch.Generator().manual_seed(0))
    arch = {b["name"]: b for b in model.architecture()["blocks"]}
    assert arch["encoder"]["layers"] == [40, 384, 128, 2 * 16]  # s_j (40) -> (μ_φ, σ_φ) of z (16)
    assert arch["decoder"]["layers"] == [16 + 200, 384, 128, 2 * 41]  # (z_j, u_j) -> (μ_ψ, σ_ψ) of [s_{j+1}, r_j]
    assert arch["prior"]["distribution"] == "N(0, I_16)"


def test_model_construction_leaves_global_rng_alone() -> None:
    torch.manual_seed(123)
    before = torch.get_rng_state()
    DLMDP(DLMDPConfig(action=ActionEncoding.one_hot(3)), (4,), torch.Generator().manual_seed(0))
    assert torch.equal(before, torch.get_rng_state())


# ------------------------------------------------------------------------------------------------ the synthetic MDP
def test_linear_gaussian_sampler_logs_consistent_data(discrete_problem: dict, scores_problem: dict) -> None:
    for prob in (discrete_problem, scores_problem):
        mdp, traj = prob["mdp"], prob["traj"]
        for pid, pi in enumerate(prob["behaviour"]):
            sel = traj.select(np.flatnonzero(traj.policy_ids == pid))
            s = sel.states.reshape(-1, *mdp.state_shape)
            a = sel.actions.reshape(sel.n_transitions, *sel.actions.shape[2:])
            np.testing.assert_allclose(pi.log_prob(s, a), sel.behavior_logp.ravel(), rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(traj.states[:, 1:], traj.next_states[:, :-1])
        u = mdp.action_encoding.encode(traj.executed_actions)
        np.testing.assert_allclose(traj.rewards, mdp.reward(traj.next_states, u.astype(np.float64)))
    env = scores_problem["traj"].env_actions
    assert env is not None and set(np.unique(env.sum(axis=-1))) == {9}


def test_linear_gaussian_transition_mean_and_covariance() -> None:
    """Sample mean and covariance of s' at one (s, u) match A s + B u + c and Σ (n = 200 000, 5-sigma tolerances)."""
    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="discrete"))
    n = 200_000
    s = np.repeat(mdp.initial_states(1, np.random.default_rng(0)), n, axis=0)
    a = np.full(n, 7)
    nxt, _ = mdp.step(s, a, np.random.default_rng(1))
    x = nxt.reshape(n, -1).astype(np.float64)
    mean = s[0].ravel() @ mdp.A.T + np.eye(13)[7] @ mdp.B.T + mdp.c
    np.testing.assert_allclose(x.mean(axis=0), mean, atol=5 * math.sqrt(mdp.cov.max() / n))
    np.testing.assert_allclose(np.cov(x.T), mdp.cov, atol=5 * mdp.cov.max() * math.sqrt(2 / n))


def test_mixture_policy_is_eq26() -> None:
    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="discrete"))
    p, q = lg.frequency_policy(mdp, 0.0, 0.0), lg.frequency_policy(mdp, 1.0, 0.0)
    mix = lg.MixturePolicy(p, q, 0.3)
    s = mdp.initial_states(3, np.random.default_rng(0))
    a = np.array([0, 6, 12])
    expected = np.log(0.3 * p.probs(s)[np.arange(3), a] + 0.7 * q.probs(s)[np.arange(3), a])
    np.testing.assert_allclose(mix.log_prob(s, a), expected)
    with pytest.raises(ValueError, match="c must be"):
        lg.MixturePolicy(p, q, 1.0)


# ------------------------------------------------------------------------------------------------ must-show 1
def test_dlmdp_estimates_target_values(discrete_problem: dict) -> None:
    """DL-MDP trained on 9 600 behaviour tuples (1 000 steps, batch 256, seed 3), 50 model rollouts per target:
    RMSE ≤ 0.3 and Spearman ≥ 0.9 over 10 targets whose true values (4 000 MC episodes, seed 11) span ≈ 1.7.

    The DL-MDP under-estimates the better targets (mean bias ≈ −0.1 to −0.25 across data seeds): their states lie
    at the edge of the behaviour data and the model regresses toward it."""
    p = discrete_problem
    est = evaluate_policies(
        p["fit"].model,
        p["targets"],
        p["traj"],
        RolloutConfig(n_episodes=50, reward_bound=p["mdp"].reward_bound, seed=4),
    )
    values = np.array([e.value for e in est])
    rmse = float(np.sqrt(np.mean((values - p["truth"]) ** 2)))
    rho = float(spearmanr(values, p["truth"])[0])
    print(
        f"\nDL-MDP synthetic OPE: RMSE {rmse:.3f}, Spearman {rho:.3f}, true range "
        f"[{p['truth'].min():.2f}, {p['truth'].max():.2f}], truth s.e. ≤ {p['truth_se'].max():.3f}"
    )
    assert all(e.horizon == p["horizon"] == 15 for e in est)
    assert all(0 < e.stderr < 0.3 and e.returns.shape == (50,) for e in est)
    assert rho >= 0.9, f"Spearman {rho:.3f} < 0.9 (values {values.round(3)}, truth {p['truth'].round(3)})"
    assert rmse <= 0.3, f"RMSE {rmse:.3f} > 0.3 (values {values.round(3)}, truth {p['truth'].round(3)})"


# ------------------------------------------------------------------------------------------------ must-show 2
def test_heldout_elbo_improves_and_terms_are_logged(discrete_problem: dict) -> None:
    fit = discrete_problem["fit"]
    h = fit.history
    assert h.step[0] == 0 and h.step[-1] == 1000 and len(h.step) == 11
    assert np.isnan(h.train_loss[0]) and np.all(np.isfinite(h.train_loss[1:]))
    np.testing.assert_allclose(h.heldout_elbo, -(h.heldout_kl + h.heldout_nll))
    np.testing.assert_array_equal(h.heldout_objective, h.heldout_elbo)  # κ = 1
    assert np.all(h.heldout_kl >= 0) and np.all(h.train_kl[1:] >= 0)
    np.testing.assert_allclose(h.train_loss[1:], h.train_kl[1:] + h.train_nll[1:], rtol=1e-5)  # κ = 1
    best = int(np.argmax(h.heldout_elbo))
    assert fit.best_step == h.step[best] > 0
    assert h.heldout_elbo[best] > h.heldout_elbo[0] + 1.0, f"held-out ELBO {h.heldout_elbo.round(2)}"
    assert len(np.intersect1d(fit.train_episodes, fit.heldout_episodes)) == 0
    assert len(fit.heldout_episodes) == round(0.2 * discrete_problem["traj"].n_episodes)


def test_seeded_training_and_rollouts_reproduce_exactly(discrete_problem: dict) -> None:
    traj = discrete_problem["traj"].select(slice(0, 40))
    cfg = dataclasses.replace(discrete_problem["cfg"], n_steps=60, eval_every=20, hidden_units=(64, 32))
    a, b = fit_dlmdp(traj, cfg, progress=False), fit_dlmdp(traj, cfg, progress=False)
    c = fit_dlmdp(traj, dataclasses.replace(cfg, seed=cfg.seed + 1), progress=False)
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k
    np.testing.assert_array_equal(a.history.heldout_elbo, b.history.heldout_elbo)
    assert not np.array_equal(a.history.heldout_elbo, c.history.heldout_elbo)
    targets = discrete_problem["targets"][:3]
    ro = RolloutConfig(n_episodes=8, seed=9)
    r1 = rollout(a.model, targets, traj.states[:, 0], traj.gamma, ro)
    r2 = rollout(b.model, targets, traj.states[:, 0], traj.gamma, ro)
    np.testing.assert_array_equal(r1.rewards, r2.rewards)
    # common random numbers: a target's rollouts do not depend on the other targets in the batch
    alone = rollout(a.model, targets[1:2], traj.states[:, 0], traj.gamma, ro)
    np.testing.assert_allclose(alone.rewards[0], r1.rewards[1], rtol=1e-5, atol=1e-6)
    H = truncation_horizon(0.5, float(a.model.reward_bound))
    assert r1.states.shape == (3, 8, H + 1, 2, 4) and r1.actions.shape == (3, 8, H)
    logged = r1.to_trajectories(2)  # a target's model rollouts as logged data, propensities exact
    np.testing.assert_allclose(
        targets[2].log_prob(logged.states.reshape(-1, 2, 4), logged.actions.ravel()),
        logged.behavior_logp.ravel(),
        rtol=1e-6,
    )
    np.testing.assert_array_equal(logged.episode_returns(), r1.returns[2])


def test_training_profiles_resolve() -> None:
    from dbsope.config import resolve

    action = {"kind": "top_k", "dim": 200, "k": 90}
    paper = resolve(DLMDPConfig, TRAINING_PROFILES, "paper", overrides={"action": action})
    assert (paper.n_steps, paper.learning_rate, paper.hidden_units) == (80_000, 1e-3, (384, 128))  # paper §5.1
    smoke = resolve(FeedForwardConfig, TRAINING_PROFILES, "smoke", overrides={"action": action})
    assert smoke.action == ActionEncoding.top_k(k=90, dim=200) and smoke.n_steps < paper.n_steps


def test_model_selection_uses_the_kappa_weighted_objective(discrete_problem: dict) -> None:
    traj = discrete_problem["traj"].select(slice(0, 40))
    cfg = dataclasses.replace(discrete_problem["cfg"], n_steps=80, eval_every=20, hidden_units=(64, 32), kappa=0.25)
    fit = fit_dlmdp(traj, cfg, progress=False)
    h = fit.history
    np.testing.assert_allclose(h.heldout_objective, -(0.25 * h.heldout_kl + h.heldout_nll))
    np.testing.assert_allclose(h.train_loss[1:], 0.25 * h.train_kl[1:] + h.train_nll[1:], rtol=1e-5)
    assert fit.best_step == h.step[int(np.argmax(h.heldout_objective))]


def test_patience_stops_early_on_the_same_path(discrete_problem: dict) -> None:
    """Early stopping follows the full run's exact path (same minibatch stream) and stops at the first point where
    ``patience`` evaluations in a row have not beaten the best; the kept model is the best seen."""
    traj = discrete_problem["traj"].select(slice(0, 20))
    cfg = dataclasses.replace(discrete_problem["cfg"], n_steps=2000, eval_every=20, hidden_units=(64, 32))
    full = fit_dlmdp(traj, cfg, progress=False)
    early = fit_dlmdp(traj, dataclasses.replace(cfg, patience=2), progress=False)
    n = len(early.history.step)
    last = int(early.history.step[-1])
    assert last < cfg.n_steps, "the held-out objective never stalled for 2 evaluations in 2000 steps"
    np.testing.assert_array_equal(early.history.heldout_objective, full.history.heldout_objective[:n])
    assert early.best_step == early.history.step[int(np.argmax(early.history.heldout_objective))]
    assert last - early.best_step == 2 * cfg.eval_every
    with pytest.raises(ValueError, match="patience"):
        dataclasses.replace(cfg, patience=0)


def test_patience_keeps_the_best_model_and_stops_after_exactly_patience_evaluations(discrete_problem: dict) -> None:
    """The stopping rule of ``train_model`` (``DLMDPConfig.patience``, ``EstimatorSettings.dlmdp_patience``): the run
    ends at the first evaluation that is ``patience`` evaluations past the best, every evaluation after the best is
    no better, and the returned parameters are those of the best step (bit-identical to a run of best_step steps)."""
    traj = discrete_problem["traj"].select(slice(0, 20))
    cfg = dataclasses.replace(discrete_problem["cfg"], n_steps=2000, eval_every=20, hidden_units=(64, 32))
    checked = 0
    for fit_fn, config in ((fit_dlmdp, cfg), (fit_feedforward, FeedForwardConfig(**feedforward_fields(cfg)))):
        for patience in (1, 3):
            early = fit_fn(traj, dataclasses.replace(config, patience=patience), progress=False)
            h, best = early.history, early.best_step
            after = h.step > best
            assert int(h.step[-1]) < config.n_steps and int(h.step[-1]) - best == patience * config.eval_every
            assert after.sum() == patience and np.all(h.heldout_objective[after] <= h.heldout_objective[h.step == best])
            assert np.all(h.heldout_objective[h.step < best] < h.heldout_objective[h.step == best])
            if best == 0:
                continue
            prefix = fit_fn(traj, dataclasses.replace(config, n_steps=best, patience=None), progress=False)
            assert prefix.best_step == best
            for (name, a), b in zip(early.model.state_dict().items(), prefix.model.state_dict().values(), strict=True):
                assert torch.equal(a, b), name
            checked += 1
    assert checked >= 2, "the best was the untrained model in most fits: the parameter check did not run"


def feedforward_fields(cfg: DLMDPConfig) -> dict:
    names = {f.name for f in dataclasses.fields(FeedForwardConfig)}
    return {k: v for k, v in dataclasses.asdict(cfg).items() if k in names} | {"action": cfg.action}


def test_checkpoint_roundtrip_is_exact(discrete_problem: dict, tmp_path) -> None:
    fit = discrete_problem["fit"]
    path = save_checkpoint(fit, tmp_path / "dlmdp.pt")
    loaded = load_checkpoint(path)
    assert isinstance(loaded.model, DLMDP) and loaded.model.config == fit.model.config
    assert loaded.best_step == fit.best_step
    np.testing.assert_array_equal(loaded.heldout_episodes, fit.heldout_episodes)
    np.testing.assert_array_equal(loaded.history.heldout_elbo, fit.history.heldout_elbo)
    traj, targets = discrete_problem["traj"], discrete_problem["targets"][:2]
    ro = RolloutConfig(n_episodes=5, horizon=4)
    np.testing.assert_array_equal(
        rollout(fit.model, targets, traj.states[:, 0], 0.5, ro).rewards,
        rollout(loaded.model, targets, traj.states[:, 0], 0.5, ro).rewards,
    )
    torch.save({"format": "something else"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="format"):
        load_checkpoint(tmp_path / "bad.pt")


# ------------------------------------------------------------------------------------------------ ablation, kinds
def test_feedforward_ablation_same_interface(discrete_problem: dict, tmp_path) -> None:
    """Feed-forward model, 600 steps (seed 3): held-out log-likelihood improves and Spearman ≥ 0.9 on the 10 targets."""
    p = discrete_problem
    cfg = FeedForwardConfig(action=p["mdp"].action_encoding, n_steps=600, batch_size=256, eval_every=100, seed=3)
    fit = fit_feedforward(p["traj"], cfg, progress=False)
    assert np.all(fit.history.heldout_kl == 0) and fit.history.heldout_elbo.max() > fit.history.heldout_elbo[0]
    est = evaluate_policies(fit.model, p["targets"], p["traj"], RolloutConfig(reward_bound=p["mdp"].reward_bound))
    values = np.array([e.value for e in est])
    assert spearmanr(values, p["truth"])[0] >= 0.9, values.round(3)
    loaded = load_checkpoint(save_checkpoint(fit, tmp_path / "ff.pt"))
    assert isinstance(loaded.model, FeedForwardMDP)
    assert loaded.model.architecture()["blocks"][0]["layers"] == [8 + 13, 384, 128, 2 * 9]


def test_scores_kind_trains_and_rolls_out(scores_problem: dict) -> None:
    p = scores_problem
    mdp, traj = p["mdp"], p["traj"]
    enc = mdp.action_encoding
    s, u, y = transitions(traj, enc)
    np.testing.assert_array_equal(u.reshape(traj.env_actions.shape), traj.env_actions)
    cfg = DLMDPConfig(action=enc, n_steps=40, batch_size=32, eval_every=20, hidden_units=(64, 32))
    fit = fit_dlmdp(traj, cfg, progress=False)
    targets = [lg.pattern_policy(mdp, 1.0, 0.0), lg.pattern_policy(mdp, 0.0, 1.0)]
    est = evaluate_policies(fit.model, targets, traj, RolloutConfig(n_episodes=6))
    assert all(np.isfinite(e.value) and np.isfinite(e.stderr) for e in est)
    logged = rollout(fit.model, targets, traj.states[:, 0], traj.gamma, RolloutConfig(n_episodes=3)).to_trajectories(1)
    np.testing.assert_array_equal(logged.env_actions, project_scores(logged.actions, 9))
    with pytest.raises(ValueError, match="kind"):
        evaluate_policies(fit.model, [lg.frequency_policy(lg.LinearGaussianMDP(), 0.5, 0.0)], traj)
    with pytest.raises(ValueError, match="kind"):
        transitions(traj, ActionEncoding.one_hot(13))
