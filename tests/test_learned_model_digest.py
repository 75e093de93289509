"""Bit-identity of the learned models (DL-MDP, feed-forward, DL-MDP+) across refactors and speed-ups: a small fit
and estimate of each is hashed (parameters, training history, selected step, estimates) and compared with the
digest recorded on the code that made the stored estimates in ``data/`` (main at ae2fd83, before
``dbsope.ope.learned_model`` was extracted). A changed digest means changed outputs: bump the estimator version."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from dbsope.ope import linear_gaussian as lg
from dbsope.ope.dlmdp import DLMDPConfig, RolloutConfig, evaluate_policies, fit_dlmdp
from dbsope.ope.dlmdp_plus import DLMDPPlusConfig, evaluate_policies_plus, fit_dlmdp_plus
from dbsope.ope.feedforward import FeedForwardConfig, fit_feedforward

torch.set_num_threads(1)

DIGESTS = {
    ("dlmdp", "scores"): "c3ab73f37465e1ad4216adad7d8560ae",
    ("dlmdp", "discrete"): "bf7b0a1e215a9bce68a4790bc644bb27",
    ("feedforward", "scores"): "15d7358f0764db6a45822cf14b140df5",
    ("feedforward", "discrete"): "9fe886e096e29f705455fc13e03ab849",
    ("dlmdp_plus", "scores"): "b5e17754289526e2a0d63d077d6ecf40",
    ("dlmdp_plus", "discrete"): "cafcc64c2dbdd4ab852fcd14d281e73b",
}


def problem(kind: str) -> tuple[lg.LinearGaussianMDP, object, list]:
    """A small synthetic MDP of ``kind``: 2 behaviour policies × 8 episodes × T = 12, three targets."""
    if kind == "scores":
        mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="scores", action_dim=20, k=9))
        behaviour = [
            lg.pattern_policy(mdp, a, g, sigma=0.3, seed=i) for i, (a, g) in enumerate([(0.2, 0.5), (0.8, 1.0)])
        ]
        targets = [
            lg.pattern_policy(mdp, a, g, seed=5 + i) for i, (a, g) in enumerate([(0.1, 0.0), (0.5, 1.0), (0.9, 2.0)])
        ]
    else:
        mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="discrete"))
        behaviour = [lg.frequency_policy(mdp, o, g, width=0.4) for o, g in [(0.2, 0.5), (0.8, 1.0)]]
        targets = [lg.frequency_policy(mdp, o, g) for o, g in [(0.0, 0.0), (0.5, 1.0), (0.9, 0.0)]]
    return mdp, lg.sample(mdp, behaviour, 8, 12, seed=7), targets


def digest(fit, values: list[float]) -> str:
    h = hashlib.sha256()
    for name, tensor in fit.model.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().numpy().tobytes())
    for name, column in fit.history.to_dict().items():
        h.update(name.encode())
        h.update(np.asarray(column, dtype=np.float64).tobytes())
    h.update(str(fit.best_step).encode())
    h.update(np.asarray(values, dtype=np.float64).tobytes())
    return h.hexdigest()[:32]


def run(model: str, kind: str) -> str:
    mdp, traj, targets = problem(kind)
    common = dict(action=mdp.action_encoding, n_steps=90, batch_size=32, eval_every=15, seed=4)
    if model == "dlmdp_plus":
        cfg = DLMDPPlusConfig(**common, ensemble_size=2, patience=3, selection_horizon=6, gamma=traj.gamma)
        pf = fit_dlmdp_plus(traj, cfg)
        est = evaluate_policies_plus(pf.model, targets, traj, 6, 6, seed=2)
        return digest(pf.fit, [e.value for e in est] + [e.stderr for e in est])
    if model == "dlmdp":
        fit = fit_dlmdp(traj, DLMDPConfig(**common, patience=2), progress=False)
    else:
        fit = fit_feedforward(traj, FeedForwardConfig(**common, patience=2), progress=False)
    est = evaluate_policies(fit.model, targets, traj, RolloutConfig(n_episodes=5, seed=2))
    return digest(fit, [e.value for e in est] + [e.stderr for e in est])


@pytest.mark.parametrize("model, kind", sorted(DIGESTS))
def test_fit_and_estimate_match_the_digest_recorded_on_main(model: str, kind: str) -> None:
    assert run(model, kind) == DIGESTS[(model, kind)]
