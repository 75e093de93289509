"""Accuracy of the Fig. 9 estimators on score actions, on an MDP with a known answer (issue 23, item 7).

The pattern-like linear-Gaussian MDP (``dbsope.ope.linear_gaussian``, kind "scores": 20 slots, top-9 executed,
γ = 0.5) plays the pattern problem: policies emit Gaussian score vectors, the environment executes their top-k.
Behaviour: 3 pattern policies (σ = 0.3) × 200 episodes × T = 20 = 12 000 tuples (data seed 12; the paper's size).
True values: 4 000 Monte-Carlo episodes per target in the true MDP (seed 11; standard error ≤ 0.02).

- DL-MDP (1 000 steps, batch 256, seed 3; 50 model rollouts per target, seed 4), 8 targets spanning ≈ 0.5: the
  ranking must be right (Spearman ≥ 0.9, the best target found) and the values up to a common offset within
  0.06 RMSE (measured: Spearman 1.0, 0.03). The offset itself (≈ +0.16 here: the model's rewards regress toward the
  behaviour data's mean, so
  it over-values the poor early states of every target) is bounded by 0.4 and printed.
- DEIS (500 steps, batch 128, 32 initial states, seed 0), 9 targets near the behaviour policies: Spearman ≥ 0.9,
  RMSE ≤ 0.12 and every |error| ≤ 0.25 (measured at seed 0: Spearman 1.0, RMSE 0.10, worst 0.21 on the farthest
  target; over DEIS seeds 0-4: RMSE 0.079-0.107, worst 0.115-0.214, and before the targets shared minibatches
  (issue 21) RMSE 0.075-0.094, worst 0.121-0.179: the worst error's seed spread, not a bias, sets the bound).
Cost ≈ 8 + 8 CPU-s.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr

from dbsope.ope import linear_gaussian as lg
from dbsope.ope.deis import DEISConfig, deis
from dbsope.ope.dlmdp import DLMDPConfig, RolloutConfig, evaluate_policies, fit_dlmdp

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def problem() -> dict:
    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="scores", action_dim=20, k=9))
    behaviour = [lg.pattern_policy(mdp, a, g, sigma=0.3) for a, g in [(0.2, 0.5), (0.5, 0.0), (0.8, 1.0)]]
    return dict(mdp=mdp, behaviour=behaviour, traj=lg.sample(mdp, behaviour, 200, 20, seed=12))


def _truth(mdp: lg.LinearGaussianMDP, targets: list) -> np.ndarray:
    truth, se, _ = lg.monte_carlo_values(mdp, targets, 4000, seed=11)
    assert se.max() < 0.02
    return truth


def test_dlmdp_ranks_and_values_score_policies(problem: dict) -> None:
    mdp, traj = problem["mdp"], problem["traj"]
    targets = [
        lg.pattern_policy(mdp, a, g, sigma=0.3)
        for a, g in [(-1.0, 0.0), (0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (1.5, 0.0), (0.5, 1.5), (1.0, -1.5)]
    ]
    targets.append(lg.MixturePolicy(targets[3], problem["behaviour"][0], 0.5))
    truth = _truth(mdp, targets)
    assert np.ptp(truth) > 0.4  # the targets differ enough for the ranking to mean something
    fit = fit_dlmdp(
        traj,
        DLMDPConfig(action=mdp.action_encoding, n_steps=1000, batch_size=256, eval_every=100, seed=3),
        progress=False,
    )
    est = evaluate_policies(
        fit.model, targets, traj, RolloutConfig(n_episodes=50, reward_bound=mdp.reward_bound, seed=4)
    )
    values = np.array([e.value for e in est])
    offset = float(np.mean(values - truth))
    centred_rmse = float(np.sqrt(np.mean((values - truth - offset) ** 2)))
    rho = float(spearmanr(values, truth)[0])
    print(
        f"\nDL-MDP on score actions: Spearman {rho:.3f}, offset {offset:+.3f}, RMSE after the offset "
        f"{centred_rmse:.3f}; values {values.round(3)}, truth {truth.round(3)}"
    )
    assert rho >= 0.9, f"Spearman {rho:.3f} < 0.9"
    assert np.argmax(values) == np.argmax(truth), "the DL-MDP does not find the best score policy"
    assert centred_rmse <= 0.06, f"values off by {centred_rmse:.3f} RMSE beyond their common offset"
    assert abs(offset) <= 0.4, f"common offset {offset:+.3f}"


def test_deis_values_score_policies(problem: dict) -> None:
    mdp, traj, beh = problem["mdp"], problem["traj"], problem["behaviour"]
    targets = [
        lg.pattern_policy(mdp, a, g, sigma=0.3)
        for a, g in [(0.0, 0.0), (0.35, 0.25), (0.5, 0.5), (0.65, 0.75), (0.9, 0.5), (1.0, 0.0)]
    ]
    targets += [lg.MixturePolicy(beh[2], beh[0], 0.5), beh[0], beh[2]]
    truth = _truth(mdp, targets)
    cfg = DEISConfig(n_steps=500, batch_size=128, n_initial=32)
    values = np.array([deis(traj, t, cfg, seed=0).value for t in targets])
    err = values - truth
    rmse, rho = float(np.sqrt(np.mean(err**2))), float(spearmanr(values, truth)[0])
    print(f"\nDEIS on score actions: Spearman {rho:.3f}, RMSE {rmse:.3f}, errors {err.round(3)}")
    assert rho >= 0.9, f"Spearman {rho:.3f} < 0.9 (values {values.round(3)}, truth {truth.round(3)})"
    assert rmse <= 0.12, f"RMSE {rmse:.3f} > 0.12"
    assert np.abs(err).max() <= 0.25, f"worst error {np.abs(err).max():.3f} > 0.25"
