"""IS family (ope.md §3): hand-computed cases, ρ ≡ 1, log-space stability, unbiasedness and consistency."""

from __future__ import annotations

import numpy as np
import pytest

from dbsope.ope import importance as imp
from dbsope.ope import tabular as tb

# Two episodes, two steps, γ = 0.5 (worked by hand):
#   ρ_t  ep0 = [1/0.5, 0.25/0.5] = [2, 0.5] → ρ_{0:t} = [2, 1];  ep1 = [0.5/0.25, 1/0.5] = [2, 2] → [2, 4]
#   G = [1 + 0.5·2, 3 + 0.5·4] = [2, 5]
#   PDIS  = ½[(2·1 + ½·1·2) + (2·3 + ½·4·4)] = ½(3 + 14) = 8.5
#   PDWIS = (2·1 + 2·3)/4 + ½(1·2 + 4·4)/5 = 2 + 1.8 = 3.8
#   TIS   = ½(1·2 + 4·5) = 11;  WIS = 22/5 = 4.4;  ESS = [16/8, 25/17]
R = np.array([[1.0, 2.0], [3.0, 4.0]])
MU = np.log(np.array([[0.5, 0.5], [0.25, 0.5]]))
PI = np.log(np.array([[1.0, 0.25], [0.5, 1.0]]))


@pytest.mark.parametrize(("fn", "expected"), [(imp.pdis, 8.5), (imp.pdwis, 3.8), (imp.tis, 11.0), (imp.wis, 4.4)])
def test_hand_computed_two_step(fn, expected) -> None:
    assert fn(R, MU, PI, 0.5) == pytest.approx(expected, rel=1e-12)


def test_ess_hand_computed() -> None:
    res = imp.importance_sampling(R, MU, PI, 0.5, "pdwis")
    np.testing.assert_allclose(res.ess_per_step, [2.0, 25 / 17])
    assert res.ess == pytest.approx(25 / 17) and res.n_episodes == 2


def test_zero_target_probability() -> None:
    """π = 0 on ep0's second action: its weights vanish from step 1; a step with all weights 0 contributes 0."""
    pi = PI.copy()
    pi[0, 1] = -np.inf
    # ρ_{0:t}: ep0 [2, 0], ep1 [2, 4]
    assert imp.pdis(R, MU, pi, 0.5) == pytest.approx(0.5 * (2 + 6 + 0.5 * 16))
    assert imp.pdwis(R, MU, pi, 0.5) == pytest.approx(2 + 0.5 * 4)
    assert imp.wis(R, MU, pi, 0.5) == pytest.approx(5.0)
    pi[1, 1] = -np.inf
    assert imp.pdwis(R, MU, pi, 0.5) == pytest.approx(2.0)
    assert imp.wis(R, MU, pi, 0.5) == 0.0 and imp.tis(R, MU, pi, 0.5) == 0.0
    assert imp.importance_sampling(R, MU, pi, 0.5).ess_per_step[1] == 0.0


def test_target_equals_behaviour_gives_monte_carlo_mean() -> None:
    rng = np.random.default_rng(0)
    r = rng.normal(size=(50, 7))
    lp = np.log(rng.uniform(0.05, 1.0, size=(50, 7)))
    mc = float(np.mean(r @ 0.9 ** np.arange(7)))
    for fn in (imp.pdis, imp.pdwis, imp.tis, imp.wis):
        assert fn(r, lp, lp, 0.9) == pytest.approx(mc, rel=1e-12)
    np.testing.assert_allclose(imp.importance_sampling(r, lp, lp, 0.9).ess_per_step, 50.0)


def test_log_space_survives_huge_ratios() -> None:
    """Per-step log ratios of ±400 over 3 steps (ρ up to e^1200) stay finite where needed, exact for WIS/PDWIS."""
    r = np.array([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]])
    mu = np.zeros((2, 3))
    pi = np.array([[400.0, 400.0, 400.0], [0.0, 0.0, 0.0]]) - 400.0  # ratios: ep0 1, ep1 e^-400 per step
    assert imp.pdwis(r, mu, pi, 1.0) == pytest.approx(3.0)
    assert imp.wis(r, mu, pi, 1.0) == pytest.approx(3.0)
    pi2 = np.array([[400.0] * 3, [0.0] * 3]) - 800.0  # all weights tiny: e^-400 and e^-800 per step
    assert imp.wis(r, mu, pi2, 1.0) == pytest.approx(3.0)
    assert imp.pdwis(r, mu, pi2, 1.0) == pytest.approx(3.0)
    assert 0.0 < imp.tis(r, mu, pi2, 1.0) < 1e-300 or imp.tis(r, mu, pi2, 1.0) == 0.0


def test_log_ratio_clip_caps_each_step() -> None:
    assert imp.tis(R, MU, PI, 0.5, log_ratio_clip=np.log(1.5)) == pytest.approx(0.5 * (1.5 * 0.5 * 2 + 1.5 * 1.5 * 5))
    with pytest.raises(ValueError, match="log_ratio_clip"):
        imp.pdis(R, MU, PI, 0.5, log_ratio_clip=0.0)


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="behavior_logp must have the shape"):
        imp.pdis(R, MU[:, :1], PI, 0.5)
    with pytest.raises(ValueError, match="rewards must have shape"):
        imp.pdis(R[0], MU[0], PI[0], 0.5)
    with pytest.raises(ValueError, match="behavior_logp must be finite"):
        imp.pdis(R, np.full((2, 2), -np.inf), PI, 0.5)
    with pytest.raises(ValueError, match="target_logp"):
        imp.pdis(R, MU, np.full((2, 2), np.nan), 0.5)
    with pytest.raises(ValueError, match="gamma"):
        imp.pdis(R, MU, PI, 1.5)
    with pytest.raises(ValueError, match="method must be one of"):
        imp.importance_sampling(R, MU, PI, 0.5, "dr")  # type: ignore[arg-type]


def _setup(seed: int = 0):
    mdp = tb.random_mdp(10, 3, gamma=0.5, horizon=20, seed=seed, reward_noise_std=0.1)
    mus = [tb.random_policy(10, 3, seed=100 + k, temperature=2.0) for k in range(2)]
    return mdp, mus


def test_pdis_unbiased() -> None:
    """Mean of 200 PDIS estimates (independent 50-episode datasets, seeds 0..199) within 3 standard errors of the
    exact value, for two targets of a random 10-state MDP (seed 0, γ = 0.5, T = 20)."""
    mdp, mus = _setup()
    for target in (tb.random_policy(10, 3, seed=7), tb.mixture_policy(tb.random_policy(10, 3, seed=8), mus[0], 0.6)):
        big = tb.sample_trajectories(mdp, mus, 25 * 200, seed=1)
        tlp = imp.target_logp(big, target)
        est = np.array(
            [
                imp.pdis(big.rewards[idx], big.behavior_logp[idx], tlp[idx], 0.5)
                for idx in (
                    np.r_[np.arange(25 * k, 25 * k + 25), 5000 + np.arange(25 * k, 25 * k + 25)] for k in range(200)
                )
            ]
        )
        se = est.std(ddof=1) / np.sqrt(len(est))
        assert abs(est.mean() - tb.exact_value(mdp, target)) < 3 * se, (est.mean(), tb.exact_value(mdp, target), se)


def test_is_errors_shrink_with_data() -> None:
    """RMSE (20 repetitions at 50 episodes, 5 at 2 000; data seeds 1000+) at least halves, random MDP seed 0.

    Per-decision methods use two unrelated targets (softmax seeds 7, 9); at 2 000 episodes PDWIS is within 0.1 of
    the exact value in every repetition. Whole-trajectory weights over T = 20 degenerate for such targets (ESS ≈ 8
    of 2 000), so TIS/WIS are checked on the synthetic targets of eq. (26), c = 0.3, where ESS ≈ 120.
    """
    mdp, mus = _setup()
    far = [tb.random_policy(10, 3, seed=7), tb.random_policy(10, 3, seed=9)]
    near = [tb.mixture_policy(far[k], mus[k], 0.3) for k in range(2)]
    for method in imp.IS_METHODS:
        targets = far if method in ("pdis", "pdwis") else near
        truth = [tb.exact_value(mdp, t) for t in targets]
        rmse = {}
        for n, reps in ((50, 20), (2000, 5)):
            errs = []
            for rep in range(reps):
                traj = tb.sample_trajectories(mdp, mus, n // 2, seed=1000 + rep)
                for t, v in zip(targets, truth):
                    est = imp.importance_sampling(
                        traj.rewards, traj.behavior_logp, imp.target_logp(traj, t), 0.5, method
                    )
                    errs.append(est.value - v)
                    if n == 2000 and method == "pdwis":
                        assert abs(est.value - v) < 0.1, (method, est.value, v)
            rmse[n] = float(np.sqrt(np.mean(np.square(errs))))
        assert rmse[2000] < 0.5 * rmse[50], (method, rmse)


def test_target_logp_on_trajectories() -> None:
    mdp, mus = _setup()
    traj = tb.sample_trajectories(mdp, mus, 3, seed=0)
    np.testing.assert_allclose(imp.target_logp(traj, mus[0])[:3], traj.behavior_logp[:3])
    assert imp.flat_states(traj.states).shape == (6 * 20, 10)
