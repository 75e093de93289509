"""The estimator protocol and registry (dbsope.ope.base, dbsope.ope.registry): every family is named once, keeps the
settings (and so the cache keys) of the stored artifacts, gives the numbers of the functions it wraps, and the
added truncated PDIS is checked on tabular MDPs with exact answers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dbsope import cache, paths, versions
from dbsope.experiments import ope_benchmark as ob
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg
from dbsope.ope import importance as imp
from dbsope.ope import registry
from dbsope.ope import tabular as tb
from dbsope.ope.base import EstimateResult, EstimatorContext, TargetEstimate
from dbsope.ope.truncated import truncated_pdis

REPO_DATA = paths.repo_root() / "data"
STORED_SETTINGS = {
    "dlmdp": {"dlmdp_steps", "dlmdp_batch_size", "dlmdp_eval_every", "dlmdp_patience", "model_rollouts"},
    "feedforward": {"dlmdp_steps", "dlmdp_batch_size", "dlmdp_eval_every", "dlmdp_patience", "model_rollouts"},
    "is": set(),
    "deis": {"deis_steps", "deis_batch_size"},
    "fqe": {"fqe_iterations", "fqe_steps_per_iteration", "fqe_batch_size", "fqe_action_samples"},
}
"""The settings in the keys of the 150 stored ``ope_estimates`` artifacts (the former prefix rule)."""


def _tabular(n_per_policy: int = 40, seed: int = 1):
    mdp = tb.random_mdp(10, 3, gamma=0.5, horizon=20, seed=0, reward_noise_std=0.1)
    mus = [tb.random_policy(10, 3, seed=100 + k, temperature=2.0) for k in range(2)]
    return mdp, mus, tb.sample_trajectories(mdp, mus, n_per_policy, seed=seed)


def test_registry_names_every_estimator_once_with_its_version() -> None:
    names = [m.name for m in registry.methods()]
    assert set(names) == {
        "pdis",
        "pdwis",
        "tis",
        "wis",
        "deis",
        "fqe",
        "dr",
        "wdr",
        "dlmdp",
        "feedforward",
        "tpdis",
        "dlmdp_plus",
    }
    assert set(est.FAMILIES) == set(versions.ESTIMATORS)
    assert est.FAMILIES[:5] == ("dlmdp", "is", "deis", "fqe", "feedforward"), "stored plan order (metrics key)"
    assert est.PAPER_METHODS == ("dlmdp", "deis", "pdwis")
    assert est.EXTRA_METHODS == ("fqe", "dr", "wdr", "feedforward", "pdis", "wis", "tpdis", "dlmdp_plus")
    assert est.METHOD_LABELS["pdwis"] == "PDWIS"
    assert {m for f in est.FAMILIES for m in est.FAMILY_METHODS[f]} == set(names)
    with pytest.raises(ValueError, match="estimator family must be one of"):
        est.check_family("magic")
    with pytest.raises(ValueError, match="role must be one of"):
        registry.method_names("paperish")


@pytest.mark.parametrize("family", sorted(STORED_SETTINGS))
def test_family_params_are_the_stored_keys(family: str) -> None:
    params = est.EstimatorSettings().family_params(family)
    assert set(params) == STORED_SETTINGS[family]
    assert params == {k: getattr(est.EstimatorSettings(), k) for k in STORED_SETTINGS[family]}


def test_make_checks_its_settings_and_fit_comes_first() -> None:
    ctx = EstimatorContext(horizon=5, seed=0)
    with pytest.raises(ValueError, match="takes settings"):
        registry.family("deis").make({"deis_steps": 3}, ctx)
    with pytest.raises(RuntimeError, match="before fit"):
        registry.family("is").make({}, ctx).estimate([])
    with pytest.raises(ValueError, match="horizon"):
        EstimatorContext(horizon=0, seed=0)
    with pytest.raises(ValueError, match="same number of targets"):
        EstimateResult({"a": (TargetEstimate(1.0),), "b": ()})


def test_every_family_gives_the_numbers_of_the_functions_it_wraps() -> None:
    """Through the protocol, each family reproduces its direct calls bit for bit (small sizes; the frequency-like
    linear-Gaussian MDP, 2 behaviours × 10 episodes × T = 10, two targets)."""
    from dbsope.ope import linear_gaussian as lg
    from dbsope.ope.deis import DEISConfig, deis_many
    from dbsope.ope.dlmdp import DLMDPConfig, RolloutConfig, evaluate_policies, fit_dlmdp
    from dbsope.ope.dr import DRConfig, dr, wdr
    from dbsope.ope.fqe import FQEConfig, fqe

    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="discrete"))
    traj = lg.sample(
        mdp, [lg.frequency_policy(mdp, o, g, width=0.4) for o, g in [(0.2, 0.5), (0.8, 1.0)]], 10, 10, seed=12
    )
    targets = [lg.frequency_policy(mdp, 0.3, 0.0), lg.frequency_policy(mdp, 0.7, 1.5)]
    ctx = EstimatorContext(horizon=6, seed=11, action=mdp.action_encoding)

    def run(family: str, params: dict[str, int]) -> EstimateResult:
        return registry.family(family).make(params, ctx).fit(traj).estimate(targets)

    res = run("is", {})
    for k, pi in enumerate(targets):
        lp = imp.target_logp(traj, pi)
        for m in imp.IS_METHODS:
            assert res.values(m)[k] == imp.importance_sampling(traj.rewards, traj.behavior_logp, lp, 0.5, m).value
    res = run("deis", {"deis_steps": 5, "deis_batch_size": 32})
    assert res.values("deis") == [
        r.value for r in deis_many(traj, targets, DEISConfig(n_steps=5, batch_size=32), seed=11)
    ]
    fq = {"fqe_iterations": 2, "fqe_steps_per_iteration": 3, "fqe_batch_size": 32, "fqe_action_samples": 2}
    res = run("fqe", fq)
    cfg = FQEConfig(n_iterations=2, steps_per_iteration=3, batch_size=32, n_action_samples=2)
    fits = [fqe(traj, pi, cfg, seed=11 + k) for k, pi in enumerate(targets)]
    assert res.values("fqe") == [f.value for f in fits]
    assert res.values("dr") == [dr(traj, pi, DRConfig(fqe=cfg), fqe_result=f).value for pi, f in zip(targets, fits)]
    assert res.values("wdr") == [wdr(traj, pi, DRConfig(fqe=cfg), fqe_result=f).value for pi, f in zip(targets, fits)]
    md = {"dlmdp_steps": 20, "dlmdp_batch_size": 32, "dlmdp_eval_every": 10, "dlmdp_patience": 20, "model_rollouts": 3}
    res = run("dlmdp", md)
    fit = fit_dlmdp(
        traj, DLMDPConfig(action=ctx.action, n_steps=20, batch_size=32, eval_every=10, seed=11, patience=20)
    )
    direct = evaluate_policies(fit.model, targets, traj, RolloutConfig(n_episodes=3, horizon=6, seed=11))
    assert res.values("dlmdp") == [e.value for e in direct]
    assert [e.stderr for e in res.estimates["dlmdp"]] == [e.stderr for e in direct]
    doc = res.to_document()
    assert (
        set(doc["diagnostics"]) == {"best_step", "steps_run", "fit_s", "rollout_s", "history"}
        and "dlmdp" in doc["stderr"]
    )
    assert doc["diagnostics"]["history"]["step"][-1] == doc["diagnostics"]["steps_run"]
    assert run("feedforward", md).methods == ("feedforward",)


@pytest.mark.parametrize("problem", ["pattern", "frequency"])
def test_stored_importance_estimates_are_reproduced_through_the_registry(problem: str, tmp_path: Path) -> None:
    """The stored paper-profile ``is`` artifact of repetition 0 at k = 3 is re-derived and recomputed exactly."""
    cfg = ob.benchmark_config(problem, "paper", families=("is",))
    store = cache.Cache(REPO_DATA)
    targets, behaviours = ob.policy_specs(cfg, REPO_DATA)
    data_tasks = ob.behaviour_data_tasks(cfg, behaviours, REPO_DATA)[: len(behaviours)]
    keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, tg.simulation_code_version(t.env)) for t in data_tasks]
    task = ob.estimate_tasks(cfg, targets, [keys] * cfg.n_repetitions, REPO_DATA)[0]
    assert task.repetition == 0 and task.episodes_per_behaviour == 3
    stored = store.load_key(est.ESTIMATES_KIND, store.key(est.ESTIMATES_KIND, task, est.estimator_code_version("is")))
    est.produce_estimates(task, tmp_path, data_dir=str(REPO_DATA))
    new = json.loads((tmp_path / est.ESTIMATES_FILE).read_text())
    old = stored.json(est.ESTIMATES_FILE)
    assert new["values"] == old["values"] and new["diagnostics"] == old["diagnostics"]


# ---------------------------------------------------------------------------------------------------- TPDIS
def test_tpdis_hand_computed_cap() -> None:
    """n = 4, T = 1, weights (6, 1, 1, 0) → τ = √4 · 2 = 4: the first weight is capped to 4, so
    V̂ = (4·1 + 1·2 + 1·3 + 0)/4 = 2.25 (PDIS: (6 + 2 + 3)/4 = 2.75)."""
    r = np.array([[1.0], [2.0], [3.0], [4.0]])
    mu = np.log(np.full((4, 1), 0.5))
    pi = np.array([[np.log(3.0)], [np.log(0.5)], [np.log(0.5)], [-np.inf]])
    res = truncated_pdis(r, mu, pi, 0.5, log_density=True)  # a weight of 6: log π > 0
    assert res.value == pytest.approx(2.25, rel=1e-12) and res.truncated_fraction == 0.25
    assert imp.pdis(r, mu, pi, 0.5, log_density=True) == pytest.approx(2.75, rel=1e-12)


def test_tpdis_on_policy_is_the_monte_carlo_mean() -> None:
    rng = np.random.default_rng(0)
    r = rng.normal(size=(50, 7))
    lp = np.log(rng.uniform(0.05, 1.0, size=(50, 7)))
    res = truncated_pdis(r, lp, lp, 0.9)
    assert res.value == pytest.approx(float(np.mean(r @ 0.9 ** np.arange(7))), rel=1e-12)
    assert res.truncated_fraction == 0.0


def test_tpdis_is_consistent_and_beats_pdis_on_small_data() -> None:
    """Random 10-state MDP (seed 0, γ = 0.5, T = 20), behaviours softmax seeds 100/101, two unrelated targets (softmax
    seeds 7, 9). At 4 000 episodes (5 data seeds) TPDIS is within 0.1 of the exact value every time; at 50
    episodes over 40 data seeds its RMSE is below PDIS's (the cap removes the rare huge weights)."""
    mdp, mus, _ = _tabular(1)
    targets = [tb.random_policy(10, 3, seed=7), tb.random_policy(10, 3, seed=9)]
    truth = [tb.exact_value(mdp, t) for t in targets]
    for rep in range(5):
        traj = tb.sample_trajectories(mdp, mus, 2000, seed=2000 + rep)
        for t, v in zip(targets, truth):
            lp = imp.target_logp(traj, t)
            assert abs(truncated_pdis(traj.rewards, traj.behavior_logp, lp, 0.5).value - v) < 0.1
    err: dict[str, list[float]] = {"tpdis": [], "pdis": []}
    for rep in range(40):
        traj = tb.sample_trajectories(mdp, mus, 25, seed=3000 + rep)
        for t, v in zip(targets, truth):
            lp = imp.target_logp(traj, t)
            err["tpdis"].append(truncated_pdis(traj.rewards, traj.behavior_logp, lp, 0.5).value - v)
            err["pdis"].append(imp.pdis(traj.rewards, traj.behavior_logp, lp, 0.5) - v)
    rmse = {m: float(np.sqrt(np.mean(np.square(e)))) for m, e in err.items()}
    assert rmse["tpdis"] < rmse["pdis"], rmse


def test_tpdis_through_the_registry_matches_the_function() -> None:
    mdp, mus, traj = _tabular(30)
    targets = [tb.random_policy(10, 3, seed=7), mus[1]]
    res = registry.family("tpdis").make({}, EstimatorContext(horizon=1, seed=0)).fit(traj).estimate(targets)
    for k, pi in enumerate(targets):
        direct = truncated_pdis(traj.rewards, traj.behavior_logp, imp.target_logp(traj, pi), 0.5)
        assert res.values("tpdis")[k] == direct.value
        assert res.estimates["tpdis"][k].diagnostics["tpdis_truncated_fraction"] == direct.truncated_fraction


def test_tpdis_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="gamma"):
        truncated_pdis(np.ones((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), 1.5)
    with pytest.raises(ValueError, match="behavior_logp"):
        truncated_pdis(np.ones((2, 2)), np.zeros((2, 3)), np.zeros((2, 2)), 0.5)
