"""Algorithm 1 (paper §4.2, §5.2, Appendix E; dbsope.experiments.ope_rl) on tiny sizes.

The runs use the synthetic stand-in simulator (``simulator="synthetic"``) with an explicit ξ_β so no calibration
is simulated; the code path (environment, agents, buffer, DL-MDP refits, model rollouts, held-out truth, cache,
resume) is the one the paper profile runs on the BGM.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from dbsope import cache
from dbsope.envs import FREQUENCIES_HZ
from dbsope.experiments import ope_rl, ope_rl_algorithm

torch.set_num_threads(1)

TINY = dict(
    simulator="synthetic",
    xi_beta_mv2=2.0,
    n_episodes=6,
    horizon=8,
    f_patient=3,
    seeds=(0,),
    agent_batch_size=8,
    agent_learning_starts=8,
    dlmdp_steps=20,
    dlmdp_batch_size=16,
    dlmdp_eval_every=10,
    dlmdp_chunk_steps=4,
    ope_episodes=3,
    truth_episodes=1,
    truth_steps=2,
    claim_from_episode=3,
)


def tiny(**overrides: object) -> ope_rl.OpeRLConfig:
    return ope_rl.experiment_config("smoke", **{**TINY, **overrides})


def assert_same_arrays(a: ope_rl.RunResult, b: ope_rl.RunResult) -> None:
    assert a.arrays.keys() == b.arrays.keys()
    for k in a.arrays:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def ope_run() -> ope_rl.RunResult:
    return ope_rl.run_algorithm1(tiny(), "ope", 0)


def test_schedule_of_the_paper_profile() -> None:
    cfg = ope_rl.experiment_config("paper")
    assert cfg.visit_episodes == tuple(range(0, 50, 5))
    assert cfg.selection_episodes == tuple(range(4, 50, 5)), "OPE one episode before each visit (and at 49: π*)"
    assert cfg.candidate_names == ("dqn_aq1e-3", "dqn_aq1e-4", "dqn_aq5e-5", "dqn_aq1e-5")
    cost = ope_rl.planned_cost(cfg, "ope")
    assert cost["bgm_brain_s_visits"] == 10 * (200 + 1) * 2.0  # 10 visits × (200 steps + warm-up) × 2 s
    total = sum(ope_rl.planned_cost(cfg, m)["bgm_brain_s_visits"] for m in cfg.methods) * len(cfg.seeds)
    assert total == pytest.approx(32_000, rel=0.01), "mdp.md §8: 4 seeds × 2 methods × 10 visits × 400 s"


def test_same_seed_same_curve_and_a_different_seed_differs(ope_run: ope_rl.RunResult) -> None:
    again = ope_rl.run_algorithm1(tiny(), "ope", 0)
    assert_same_arrays(ope_run, again)
    other = ope_rl.run_algorithm1(tiny(), "ope", 1)
    assert not np.array_equal(other["brain_seeds"], ope_run["brain_seeds"])
    assert not np.array_equal(other["rewards"], ope_run["rewards"])


def test_algorithm_1_structure(ope_run: ope_rl.RunResult) -> None:
    r = ope_run
    cfg = tiny()
    np.testing.assert_array_equal(r["visit_episode"], [0, 3])
    np.testing.assert_array_equal(r["selection_episode"], [2, 5])
    assert r["deployed"][0] == ope_rl.first_deployed(0, 4)
    assert r["deployed"][1] == r["chosen"][0], "the OPE pick of episode 2 is deployed at the visit of episode 3"
    np.testing.assert_array_equal(r["chosen"], np.argmax(r["estimate"], axis=1))
    assert np.isfinite(r["estimate"]).all() and (r["estimate_stderr"] > 0).all()
    assert r["states"].shape == (2, cfg.horizon + 1, 2, 20) and r["rewards"].shape == (2, cfg.horizon)
    np.testing.assert_allclose(r["return_undiscounted"], r["rewards"].sum(axis=1))
    qoc = r["rewards"] + 0.002 * np.asarray(FREQUENCIES_HZ)[r["actions"]]  # eq. 13 without the C·u cost
    np.testing.assert_allclose(r["frac_r_a"], np.isclose(qoc, 1.0).mean(axis=1))
    # regret against the truly best candidate on the held-out brains
    best = r["truth"].max(axis=1)
    np.testing.assert_allclose(r["regret"], best - r["truth"][np.arange(2), r["chosen"]])
    np.testing.assert_allclose(r["regret_uniform"], best - r["truth"].mean(axis=1))
    assert (r["regret"] >= 0).all() and (r["regret"] <= np.ptp(r["truth"], axis=1)).all()
    assert r.cost["bgm_brain_s_visits"] == ope_rl.planned_cost(cfg, "ope")["bgm_brain_s_visits"]
    assert r.cost["bgm_brain_s_truth"] == ope_rl.planned_cost(cfg, "ope")["bgm_brain_s_truth"]
    assert r.cost["dlmdp_fit_steps"] == 2 * cfg.dlmdp_steps and r.cost["dlmdp_model_brain_s"] > 0
    assert r.cost["agent_updates"] > 0, "the candidates learn (online and offline)"


def test_random_baseline_shares_the_first_visit_and_picks_uniformly(ope_run: ope_rl.RunResult) -> None:
    rnd = ope_rl.run_algorithm1(tiny(), "random", 0)
    np.testing.assert_array_equal(rnd["brain_seeds"], ope_run["brain_seeds"])
    for k in ("deployed", "rewards", "states"):
        np.testing.assert_array_equal(rnd[k][0], ope_run[k][0], err_msg=f"visit 0 {k}: common random numbers")
    assert np.isnan(rnd["estimate"]).all() and np.isnan(rnd["truth"]).all()
    np.testing.assert_array_equal(rnd["chosen"], [ope_rl.random_choice(0, i, 4) for i in range(2)])
    assert rnd["deployed"][1] == rnd["chosen"][0]
    draws = np.bincount([ope_rl.random_choice(3, i, 4) for i in range(4000)], minlength=4)
    # uniform over 4 candidates: 4000 draws, each count within 5 sigma (sigma = sqrt(4000 * 0.25 * 0.75) ≈ 27)
    assert np.all(np.abs(draws - 1000) < 5 * 27.4), draws


def test_buffer_trajectories_hold_exactly_the_visit_tuples(ope_run: ope_rl.RunResult) -> None:
    r = ope_run
    visits = [
        {
            "states": r["states"][k],
            "actions": r["actions"][k],
            "rewards": r["rewards"][k],
            "behavior_logp": r["behavior_logp"][k],
            "deployed": r["deployed"][k],
            "brain_seed": r["brain_seeds"][k],
        }
        for k in range(2)
    ]
    traj = ope_rl.buffer_trajectories(visits, 4, 0.5, "discrete")
    assert traj.n_episodes == 4 and traj.horizon == 4 and traj.n_transitions == 16
    np.testing.assert_array_equal(traj.rewards.reshape(2, 8), r["rewards"])
    np.testing.assert_array_equal(traj.next_states.reshape(2, 8, 2, 20), r["states"][:, 1:])
    np.testing.assert_array_equal(traj.policy_ids, np.repeat(r["deployed"], 2))


def test_cached_run_resumes_after_an_interruption_with_the_same_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = tiny(methods=("ope",))
    reference = ope_rl.run_experiment(cfg, data_dir=tmp_path / "ref")[("ope", 0)]

    real_visit = ope_rl_algorithm._visit

    def interrupted(cfg_, env, state, d, seed, k):  # type: ignore[no-untyped-def]
        if k == 1:
            raise KeyboardInterrupt("simulated interruption at the second visit")
        return real_visit(cfg_, env, state, d, seed, k)

    data = tmp_path / "data"
    monkeypatch.setattr(ope_rl_algorithm, "_visit", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ope_rl.run_experiment(cfg, data_dir=data)
    resume = list((data / ope_rl.RESUME_DIR / ope_rl.ARTIFACT_KIND).glob("*/state.pt"))
    assert len(resume) == 1, "the first visit block was saved"
    assert not cache.Cache(data).exists(
        ope_rl.ARTIFACT_KIND, ope_rl.run_key_config(cfg, "ope", 0, data), ope_rl.code_version(cfg)
    )

    calls: list[int] = []

    def counting(cfg_, env, state, d, seed, k):  # type: ignore[no-untyped-def]
        calls.append(k)
        return real_visit(cfg_, env, state, d, seed, k)

    monkeypatch.setattr(ope_rl_algorithm, "_visit", counting)
    resumed = ope_rl.run_experiment(cfg, data_dir=data)[("ope", 0)]
    assert calls == [1], "only the missing visit is simulated"
    assert_same_arrays(resumed, reference)
    assert not resume[0].exists(), "the resume state is removed once the run is sealed"
    assert resumed.key == reference.key

    calls.clear()
    again = ope_rl.run_experiment(cfg, data_dir=data)[("ope", 0)]
    assert calls == [] and again.key == reference.key, "a stored run is loaded, not recomputed"


def test_cached_only_mode_refuses_to_compute(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(cache.CACHED_ONLY_ENV, "1")
    with pytest.raises(cache.ArtifactMissing):
        ope_rl.run_experiment(tiny(methods=("random",)), data_dir=tmp_path / "empty")


def test_claim_check_and_curves_on_known_numbers() -> None:
    def fake(method: str, seed: int, returns: list[float]) -> ope_rl.RunResult:
        return ope_rl.RunResult(
            method,
            seed,
            ("a", "b"),
            {"visit_episode": np.array([0, 5, 10]), "return_undiscounted": np.array(returns)},
            {},
        )

    runs = {
        ("ope", 0): fake("ope", 0, [0.0, 2.0, 3.0]),
        ("ope", 1): fake("ope", 1, [0.0, 1.0, 4.0]),
        ("random", 0): fake("random", 0, [0.0, 1.0, 1.0]),
        ("random", 1): fake("random", 1, [0.0, 2.0, 1.0]),
    }
    c = ope_rl.curves(runs)
    np.testing.assert_allclose(c["ope"]["mean"], [0.0, 1.5, 3.5])
    np.testing.assert_allclose(c["random"]["std"], [0.0, 0.5, 0.0])
    out = ope_rl.claim_check(runs, from_episode=5)
    assert out["visit_episode"] == [5, 10]
    np.testing.assert_allclose(out["diff_per_seed"], [[1.0, 2.0], [-1.0, 3.0]])
    np.testing.assert_allclose(out["per_seed_mean_diff"], [1.5, 1.0])
    assert out["above_at_every_visit"] is False, "visit 5: means 1.5 vs 1.5 are not 'above'"
    assert out["visits_above"] == 1 and out["seeds_positive"] == 2
    assert out["paired_mean_diff"] == pytest.approx(1.25)
    # paired t on the per-seed means: d = (1.5, 1.0), mean 1.25, sd 0.3536, t = 1.25 / (0.3536 / sqrt 2) = 5
    assert out["paired_t"] == pytest.approx(5.0)
    assert out["ope_above_best_random_mean"] is False  # the baseline's best mean (1.5) equals the OPE mean at 5
    with pytest.raises(ValueError, match="from_episode|no visit"):
        ope_rl.claim_check(runs, from_episode=99)


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"f_patient": 1}, "f_patient"),
        ({"ope_lead_episodes": 3}, "ope_lead_episodes"),
        ({"candidates": ("dqn_aq1e-3", "nope")}, "candidates"),
        ({"methods": ("ope", "greedy")}, "methods"),
        ({"dlmdp_chunk_steps": 3}, "dlmdp_chunk_steps"),
        ({"truth_episodes": -1}, "truth_episodes"),
    ],
)
def test_bad_settings_name_the_parameter(overrides: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        tiny(**overrides)
    with pytest.raises(ValueError, match="method"):
        ope_rl.run_algorithm1(tiny(), "bandit", 0)


def test_actor_critic_variant_runs_with_the_pattern_dl_mdp() -> None:
    cfg = tiny(problem="pattern", horizon=4, dlmdp_chunk_steps=2, truth_episodes=0, n_episodes=4, f_patient=2)
    assert cfg.candidate_names[0].startswith("ac_")
    r = ope_rl.run_algorithm1(cfg, "ope", 0)
    assert r["actions"].shape == (2, 4, 200), "the actor's score vectors are the logged actions"
    np.testing.assert_array_equal(r["chosen"], np.argmax(r["estimate"], axis=1))
    assert r["deployed"][1] == r["chosen"][0]
    assert np.isnan(r["truth"]).all() and r.cost["bgm_brain_s_truth"] == 0
    assert dataclasses.replace(cfg, problem="frequency").candidate_names[0].startswith("dqn_")


def test_runs_map_over_a_parallel_executor_with_the_same_result(tmp_path: Path) -> None:
    from dbsope import parallel

    cfg = tiny(methods=("random",), seeds=(0, 1))
    direct = ope_rl.run_experiment(cfg, data_dir=tmp_path / "a")
    with parallel.make_executor("inprocess") as ex:
        mapped = ope_rl.run_experiment(cfg, data_dir=tmp_path / "b", executor=ex)
    assert direct.keys() == mapped.keys() == {("random", 0), ("random", 1)}
    for k in direct:
        assert_same_arrays(direct[k], mapped[k])
        assert direct[k].key == mapped[k].key
