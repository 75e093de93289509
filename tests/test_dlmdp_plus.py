"""DL-MDP+ (dbsope.ope.dlmdp_plus): config checks, the batched ensemble, selection by the held-out k-step error,
OPE on the synthetic linear-Gaussian MDP with known values, determinism, and a fit + selection on the stored
paper-profile behaviour data with every ground-truth artifact absent."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr

from dbsope import cache, paths
from dbsope.experiments import ope_benchmark as ob
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg
from dbsope.ope import linear_gaussian as lg
from dbsope.ope.dlmdp import ActionEncoding
from dbsope.ope.dlmdp_plus import (
    DLMDPPlus,
    DLMDPPlusConfig,
    KStepData,
    evaluate_policies_plus,
    fit_dlmdp_plus,
    kstep_error,
    stratified_split,
)
from dbsope.ope.dlmdp_plus_model import EnsembleLinear

torch.set_num_threads(1)
REPO_DATA = paths.repo_root() / "data"


@pytest.fixture(scope="module")
def synthetic() -> dict:
    """Frequency-like linear-Gaussian MDP: 3 behaviours × 80 episodes × T = 20 (4 800 tuples), 8 targets whose
    true values come from 4 000 Monte-Carlo episodes (seed 11)."""
    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="discrete"))
    behaviour = [lg.frequency_policy(mdp, o, g, width=0.4) for o, g in [(0.2, 0.5), (0.5, 0.5), (0.8, 1.0)]]
    targets = [
        lg.frequency_policy(mdp, o, g)
        for o, g in [(0.0, 0.0), (0.3, 0.0), (0.6, 0.0), (0.9, 0.0), (1.0, 0.0), (0.5, 1.0), (0.7, 1.5), (0.4, 2.0)]
    ]
    truth, _, horizon = lg.monte_carlo_values(mdp, targets, 4000, seed=11)
    traj = lg.sample(mdp, behaviour, 80, 20, seed=12)
    cfg = DLMDPPlusConfig(
        action=mdp.action_encoding, n_steps=600, eval_every=50, selection_horizon=horizon, gamma=traj.gamma, seed=3
    )
    return dict(
        mdp=mdp, targets=targets, truth=truth, horizon=horizon, traj=traj, cfg=cfg, fit=fit_dlmdp_plus(traj, cfg)
    )


@pytest.mark.parametrize(
    "field, value",
    [
        ("ensemble_size", 0),
        ("min_std", 0.0),
        ("max_std", 0.01),
        ("free_bits", -1.0),
        ("state_noise", 2.0),
        ("patience", 0),
        ("selection_horizon", 0),
        ("gamma", 1.0),
    ],
)
def test_config_validation_names_the_parameter(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field.split("_")[0]):
        DLMDPPlusConfig(action=ActionEncoding.one_hot(3), **{field: value})


def test_member_path_equals_the_batched_ensemble() -> None:
    layer = EnsembleLinear(4, 7, 5, torch.Generator().manual_seed(0))
    x = torch.randn(4, 11, 7, generator=torch.Generator().manual_seed(1))
    batched = layer(x)
    for m in range(4):
        torch.testing.assert_close(layer(x[m], member=m), batched[m])


def test_decoder_std_stays_in_its_bounds() -> None:
    cfg = DLMDPPlusConfig(action=ActionEncoding.one_hot(3), min_std=0.1, max_std=1.5, ensemble_size=2)
    model = DLMDPPlus(cfg, (2, 4), torch.Generator().manual_seed(0))
    with torch.no_grad():
        for p in model.decoder.parameters():
            p.mul_(50.0)
        _, sd = model.decoder(torch.randn(2, 64, cfg.latent_dim + 3))
    assert float(sd.min()) >= 0.1 * (1 - 1e-6) and float(sd.max()) <= (0.1 + 1.5) * (1 + 1e-6)
    assert float(sd.max()) > 1.5 and float(sd.min()) < 0.11, "the scaled weights must reach both bounds"


def test_stratified_split_holds_out_every_behaviour(synthetic: dict) -> None:
    traj = synthetic["traj"]
    train, held = stratified_split(traj, 0.2, np.random.SeedSequence(0))
    assert len(np.intersect1d(train, held)) == 0 and len(train) + len(held) == traj.n_episodes
    assert sorted(np.unique(traj.policy_ids[held])) == sorted(np.unique(traj.policy_ids))
    assert all((traj.policy_ids[held] == g).sum() == 16 for g in np.unique(traj.policy_ids))


def test_selection_is_the_smallest_heldout_kstep_error(synthetic: dict) -> None:
    fit = synthetic["fit"]
    errors = fit.kstep["return_mse"]
    assert fit.best_step == int(fit.kstep["step"][int(np.argmin(errors))])
    assert errors.min() < 0.75 * errors[0], "training must improve the held-out k-step error on this MDP"
    assert fit.kl_dims.shape == (len(errors), fit.model.latent_dim)
    assert fit.decoder_std.shape == (len(errors), 3)
    windows = KStepData.from_trajectories(
        synthetic["traj"].select(fit.fit.heldout_episodes), synthetic["cfg"].action, synthetic["horizon"], 5
    )
    noise = torch.zeros(windows.rewards.shape[1], len(windows.rewards), fit.model.noise_dim)
    assert kstep_error(fit.model, windows, synthetic["traj"].gamma, noise)["return_mse"] >= 0.0


def test_estimates_synthetic_target_values(synthetic: dict) -> None:
    """600 steps (seed 3), 200 rollouts: RMSE ≤ 0.3 and Spearman ≥ 0.9 over 8 targets whose true values (4 000 MC
    episodes) span ≈ 1.5 — the tolerance of the paper variant's own test (tests/test_dlmdp.py)."""
    p = synthetic
    values = np.array(
        [e.value for e in evaluate_policies_plus(p["fit"].model, p["targets"], p["traj"], 200, p["horizon"], seed=4)]
    )
    rmse = float(np.sqrt(np.mean((values - p["truth"]) ** 2)))
    rho = float(spearmanr(values, p["truth"])[0])
    print(f"\nDL-MDP+ synthetic OPE: RMSE {rmse:.3f}, Spearman {rho:.3f}, best step {p['fit'].best_step}")
    assert rho >= 0.9 and rmse <= 0.3, (values.round(3), p["truth"].round(3))


def test_same_seed_same_estimates(synthetic: dict) -> None:
    p = synthetic
    cfg = dataclasses.replace(p["cfg"], n_steps=60, eval_every=20)
    a, b = fit_dlmdp_plus(p["traj"], cfg), fit_dlmdp_plus(p["traj"], cfg)
    va = [e.value for e in evaluate_policies_plus(a.model, p["targets"][:3], p["traj"], 20, 5, seed=1)]
    vb = [e.value for e in evaluate_policies_plus(b.model, p["targets"][:3], p["traj"], 20, 5, seed=1)]
    assert va == vb and a.best_step == b.best_step
    np.testing.assert_array_equal(a.kstep["return_mse"], b.kstep["return_mse"])


def test_fit_and_selection_run_without_any_ground_truth(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The stored paper-profile pattern behaviour data of repetition 0 (3 episodes per behaviour) and the
    controller checkpoints copied to a data dir without ``ope_ground_truth``; loading any ground-truth artifact
    raises. A short fit (40 steps) and its selection produce 20 finite estimates."""
    for kind in (tg.BEHAVIOUR_DATA_KIND, "rl_checkpoint", "xi_beta_calibration"):
        if not (REPO_DATA / kind).is_dir():
            pytest.skip(f"stored {kind} artifacts not in {REPO_DATA}")
        shutil.copytree(REPO_DATA / kind, tmp_path / kind)
    cache.Cache(tmp_path).rebuild_manifest()
    cfg = ob.benchmark_config(
        "pattern",
        "paper",
        families=("dlmdp_plus",),
        data_sizes=(3,),
        estimators={"plus_steps": 40, "plus_eval_every": 20, "plus_rollouts": 10},
    )
    store = cache.Cache(tmp_path)
    targets, behaviours = ob.policy_specs(cfg, tmp_path)
    data_tasks = ob.behaviour_data_tasks(cfg, behaviours, tmp_path)
    keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, tg.simulation_code_version(t.env)) for t in data_tasks]
    task = ob.estimate_tasks(cfg, targets, [keys[4 * r : 4 * r + 4] for r in range(cfg.n_repetitions)], tmp_path)[0]
    original = cache.Cache.load_key

    def guarded(self: cache.Cache, kind: str, key: str) -> cache.Artifact:
        assert kind != tg.GROUND_TRUTH_KIND, "DL-MDP+ must not read ground truth"
        return original(self, kind, key)

    monkeypatch.setattr(cache.Cache, "load_key", guarded)
    out = tmp_path / "out"
    out.mkdir()
    est.produce_estimates(task, out, data_dir=str(tmp_path))
    doc = json.loads((out / est.ESTIMATES_FILE).read_text())
    assert not (tmp_path / tg.GROUND_TRUTH_KIND).exists()
    values = np.asarray(doc["values"]["dlmdp_plus"])
    assert values.shape == (20,) and np.all(np.isfinite(values))
    diag = doc["diagnostics"]
    assert diag["best_step"] in diag["history"]["step"] and diag["steps_run"] == 40


def test_claims_include_the_dlmdp_plus_row() -> None:
    """Known tables: DL-MDP+ beats FQE at 2 of 3 sizes (the rule: all but one) and ranks ≥ 0.9 at every size."""
    rows = [
        ("dlmdp", [1, 1, 1], [0, 0, 0]),
        ("dlmdp_plus", [0.1, 0.3, 0.1], [0.95, 0.92, 0.91]),
        ("fqe", [0.2, 0.2, 0.2], [0.9, 0.9, 0.9]),
        ("pdwis", [2, 2, 2], [0, 0, 0]),
        ("deis", [2, 2, 2], [0, 0, 0]),
    ]
    tables = {"methods": {m: {"rmse": {"mean": r}, "spearman": {"mean": s}} for m, r, s in rows}}
    claims = {c["claim"]: c["holds"] for c in ob.paper_claims(tables, (1, 2, 3), [10, 20, 30])}
    assert len(claims) == 10
    assert claims["DL-MDP+ RMSE <= FQE RMSE at >= 2 of 3 data sizes (issue 16)"] is True
    assert claims["DL-MDP+ Spearman >= 0.9 at every data size (issue 16)"] is True
    assert claims["DL-MDP Spearman > PDWIS Spearman at every data size"] is False
    tables["methods"]["dlmdp_plus"]["spearman"]["mean"] = [0.95, 0.89, 0.91]
    tables["methods"]["dlmdp_plus"]["rmse"]["mean"] = [0.1, 0.3, 0.3]
    claims = {c["claim"]: c["holds"] for c in ob.paper_claims(tables, (1, 2, 3), [10, 20, 30])}
    assert claims["DL-MDP+ Spearman >= 0.9 at every data size (issue 16)"] is False
    assert claims["DL-MDP+ RMSE <= FQE RMSE at >= 2 of 3 data sizes (issue 16)"] is False


def test_deis_weight_diagnosis_reports_where_the_mass_is() -> None:
    """Issue 16 item 4's diagnosis on a small synthetic MDP: ESS within [1, n], shares of the top transitions and of
    the reward levels consistent, and a target far from the behaviour collapses the ESS."""
    from dbsope.ope.deis import DEISConfig, weight_diagnosis

    mdp = lg.LinearGaussianMDP(lg.LinearGaussianConfig(kind="discrete"))
    traj = lg.sample(mdp, [lg.frequency_policy(mdp, 0.5, 0.5, width=0.4)], 20, 10, seed=1)
    cfg = DEISConfig(n_steps=20, batch_size=32, n_initial=8, bandwidth_sample=50)
    near = weight_diagnosis(traj, lg.frequency_policy(mdp, 0.5, 0.5, width=0.4), cfg, seed=0)
    far = weight_diagnosis(traj, lg.frequency_policy(mdp, 1.0, 3.0, width=0.05), cfg, seed=0)
    for d in (near, far):
        assert 1.0 - 1e-9 <= d["ess"] <= d["n_transitions"] and 0 < d["max_share"] <= 1.0
        assert d["top"][0]["share"] == pytest.approx(d["max_share"])
        assert d["z_T"] == pytest.approx((1 - 0.5**10) / 0.5)
    assert far["ess"] < near["ess"] / 5, (far["ess"], near["ess"])


def test_registry_reproduces_a_stored_experiment_estimate(tmp_path: Path) -> None:
    """The stored paper-profile DL-MDP+ artifact of frequency control, repetition 0, 2 400 tuples (made before the
    family moved behind the estimator registry), recomputed through ``produce_estimates`` → registry → adapter:
    the 20 values are equal bit for bit (about 10 s on one core)."""
    from dbsope.experiments import ope_diagnosis as od

    task = od.estimate_task("frequency", 0, 3, "dlmdp_plus", REPO_DATA)
    store = cache.Cache(REPO_DATA)
    stored = store.load_key(
        est.ESTIMATES_KIND, store.key(est.ESTIMATES_KIND, task, est.estimator_code_version("dlmdp_plus"))
    ).json(est.ESTIMATES_FILE)["values"]["dlmdp_plus"]
    est.produce_estimates(task, tmp_path, data_dir=str(REPO_DATA))
    again = json.loads((tmp_path / est.ESTIMATES_FILE).read_text())["values"]["dlmdp_plus"]
    assert len(stored) == 20 and again == stored
