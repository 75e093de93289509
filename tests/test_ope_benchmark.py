"""Experiment 5.1 pipeline (dbsope.experiments.ope_benchmark): configs, policy specs, truncation, metric tables,
claims, and an end-to-end run at micro size on the synthetic stand-in simulator (resume, determinism, cached-only).
"""

from __future__ import annotations

import dataclasses
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from dbsope import cache
from dbsope.agents import training as tr
from dbsope.config import to_dict
from dbsope.experiments import ope_benchmark as ob
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg

torch.set_num_threads(1)


PAPER_TRAINING = {"n_episodes": 50, "horizon": 200, "xi_beta_mv2": 3.0}
"""The paper's training sizes with ξ_β given, so structure tests need no BGM calibration run (30 s)."""


def paper(problem: str) -> ob.OPEBenchmarkConfig:
    return ob.benchmark_config(problem, "paper", training=PAPER_TRAINING)


def micro(**overrides) -> ob.OPEBenchmarkConfig:
    """Smoke profile of the frequency problem, two estimator families, two data sizes (seconds)."""
    base = {"families": ("is", "dlmdp"), "data_sizes": (1, 3), **overrides}
    return ob.benchmark_config("frequency", "smoke", **base)


# ---------------------------------------------------------------------------------------------------- configs
def test_paper_profile_matches_the_protocol() -> None:
    assert ob.PROFILES["paper"]["training"] == {"n_episodes": 50, "horizon": 200}
    cfg = paper("pattern")
    assert (cfg.n_repetitions, cfg.n_behaviour_episodes, cfg.behaviour_horizon, cfg.n_gt_episodes) == (3, 15, 200, 50)
    assert (cfg.training.n_episodes, cfg.training.horizon, cfg.training.simulator) == (50, 200, "bgm")
    assert (cfg.behaviour_episode, cfg.last_episode) == (10, 50)
    assert [4 * k * cfg.behaviour_horizon for k in cfg.data_sizes] == [2400, 4800, 7200, 9600, 12000]
    assert cfg.estimators.dlmdp_steps == 80_000 and cfg.estimators.model_rollouts == 50
    for problem in tr.PROBLEMS:
        c = paper(problem)
        assert ob.gt_steps(c) == 15, "mdp.md §6: T_gt = 15 at gamma 0.5 for both problems"
        assert tg.tail_bound(ob.ground_truth_env(c, None), 15) <= 1e-4
    freq = ob.behaviour_env(paper("frequency"), None)
    assert tg.reward_bound(freq) == pytest.approx(1.0 + 0.002 * 180.0)


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"problem": "tremor"}, "problem"),
        ({"data_sizes": (3, 2)}, "data_sizes"),
        ({"data_sizes": (1, 99)}, "data_sizes"),
        ({"behaviour_episode": 2}, "behaviour_episode"),
        ({"n_gt_episodes": 1}, "n_gt_episodes"),
        ({"families": ("is", "magic")}, "family"),
    ],
)
def test_bad_config_is_an_error_naming_the_parameter(overrides: dict, match: str) -> None:
    problem = overrides.pop("problem", "frequency")
    with pytest.raises(ValueError, match=match):
        ob.benchmark_config(problem, "smoke", **overrides)


def test_unknown_parameter_is_rejected() -> None:
    with pytest.raises(ValueError, match="n_targets"):
        ob.benchmark_config("pattern", "smoke", n_targets=3)


def test_policy_specs_are_four_targets_sixteen_mixtures_and_four_behaviours(tmp_path: Path) -> None:
    cfg = paper("pattern")
    targets, behaviours = ob.policy_specs(cfg, tmp_path)
    assert len(targets) == 20 and len(behaviours) == 4
    assert [t.role for t in targets] == ["target"] * 4 + ["synthetic"] * 16
    assert {b.role for b in behaviours} == {"behaviour"}
    assert len({t.name for t in targets}) == 20
    assert [t.c for t in targets[4:8]] == [0.2, 0.4, 0.6, 0.8]
    assert all(t.target_key != t.behaviour_key for t in targets)
    assert len({t.target_key for t in targets}) == 4 and len({b.behaviour_key for b in behaviours}) == 4
    tasks = ob.behaviour_data_tasks(cfg, behaviours, tmp_path)
    assert len(tasks) == 12 and len({t.seed for t in tasks}) == 12, "3 repetitions x 4 behaviours, own brains"
    gt = ob.ground_truth_tasks(cfg, [*targets, *behaviours], tmp_path)
    assert len({t.seed for t in gt}) == 1, "every policy on the same ground-truth brains"
    assert sum(t.brain_seconds for t in tasks) == pytest.approx(3 * 4 * 15 * 201 * 2.0)
    keys = [[f"k{r}{i}" for i in range(4)] for r in range(3)]
    assert len(ob.estimate_tasks(cfg, targets, keys, tmp_path)) == len(est.FAMILIES) * 3 * 5
    pickle.dumps((tasks, gt))


# ---------------------------------------------------------------------------------------------------- metrics
def test_metric_tables_and_claims_on_known_estimates() -> None:
    truths = np.linspace(-1.0, 1.0, 20)
    rng = np.random.default_rng(0)
    exact = np.broadcast_to(truths, (2, 3, 20)).copy()
    reversed_ = np.broadcast_to(truths[::-1], (2, 3, 20)).copy()
    noisy = exact + rng.normal(0.0, 0.3, size=exact.shape)
    tables = ob.metric_tables(
        truths, {"dlmdp": exact, "pdwis": reversed_, "deis": noisy}, [10, 20, 30], 30, np.random.default_rng(1)
    )
    d = tables["methods"]["dlmdp"]
    assert d["rmse"]["mean"] == pytest.approx([0.0] * 3) and d["spearman"]["mean"] == pytest.approx([1.0] * 3)
    assert d["rmse"]["std"] == pytest.approx([0.0] * 3)
    assert tables["methods"]["pdwis"]["spearman"]["mean"] == pytest.approx([-1.0] * 3)
    want = np.sqrt(np.mean((reversed_[0, 0] - truths) ** 2))
    assert tables["methods"]["pdwis"]["rmse"]["per_repetition"][1][2] == pytest.approx(want)
    lo, hi = tables["methods"]["deis"]["rmse"]["ci95_per_repetition"][0][0]
    assert lo <= tables["methods"]["deis"]["rmse"]["per_repetition"][0][0] <= hi
    claims = ob.paper_claims(tables, (1, 2, 3), [10, 20, 30])
    assert len(claims) == 4 and all(c["holds"] for c in claims)
    assert [r["n_tuples"] for r in claims[1]["per_size"]] == [20, 30], "DEIS RMSE compared at the two largest sizes"
    swapped = ob.metric_tables(
        truths, {"dlmdp": reversed_, "pdwis": exact, "deis": noisy}, [10, 20, 30], 5, np.random.default_rng(1)
    )
    assert not any(c["holds"] for c in ob.paper_claims(swapped, (1, 2, 3), [10, 20, 30]))


def test_ground_truth_summary_checks_the_spread() -> None:
    wide = ob.ground_truth_summary("pattern", np.array([-1.0, -0.5, 0.0, 0.5, 1.0]), np.array([0.0, 1.0]))
    assert wide["wide_range"] and wide["targets"]["range"] == 2.0
    assert wide["targets"]["std"] == pytest.approx(np.std([-1, -0.5, 0, 0.5, 1], ddof=1))
    assert wide["paper"]["targets"]["mean"] == -0.51
    narrow = ob.ground_truth_summary("frequency", np.array([-1.0] + [0.0] * 18 + [1.0]), np.array([0.0, 1.0]))
    assert not narrow["wide_range"], "std 0.32 < range 2 / 3"
    assert not ob.ground_truth_summary("pattern", np.zeros(4), np.zeros(2))["wide_range"]


# ---------------------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def micro_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[ob.OPEBenchmarkConfig, Path, ob.BenchmarkResult]:
    data = tmp_path_factory.mktemp("ope_data")
    cfg = micro()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DBSOPE_DATA_DIR", str(data))  # the ξ_β calibration goes to the default data dir
        return cfg, data, ob.run_benchmark(cfg, data_dir=data)


def test_micro_run_has_every_number(micro_run) -> None:
    cfg, _, res = micro_run
    assert len(res.truths) == 20 and np.all(np.isfinite(res.truths)) and np.all(res.truth_stderr >= 0)
    assert len(res.behaviour_truths) == 4
    assert res.n_tuples == [4 * 1 * 4, 4 * 3 * 4]
    assert set(res.estimates) == {"dlmdp", "pdis", "pdwis", "tis", "wis"}
    for m, e in res.estimates.items():
        assert e.shape == (cfg.n_repetitions, 2, 20) and np.all(np.isfinite(e)), m
    assert res.ground_truth_summary["T_gt"] == ob.gt_steps(cfg)
    assert res.ground_truth_summary["ranking_reliability"]["n_pairs"] == 190
    assert res.costs["ground_truth"]["brain_seconds"] == pytest.approx(24 * 2 * (1 + ob.gt_steps(cfg)) * 2.0)
    side = res.sidecar()
    assert side["tables"]["methods"]["pdwis"]["rmse"]["mean"][0] is not None
    assert len(side["estimates"]["dlmdp"][0][1]) == 20


def test_ranking_reliability_of_known_returns() -> None:
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 0.1, (1, 400))
    apart = np.arange(5.0)[:, None] + noise + rng.normal(0.0, 0.01, (5, 400))
    out = ob.ranking_reliability(apart)
    assert out["pairs_resolved_2se"] == 1.0 and out["n_pairs"] == 10
    assert out["split_half_spearman"] == pytest.approx(1.0)
    same = rng.normal(0.0, 1.0, (6, 400))
    out = ob.ranking_reliability(same)
    assert out["pairs_resolved_2se"] <= 0.2, "6 equal policies: 2-se differences are rare (seed 3, 15 pairs)"


def test_trained_targets_value_equals_ground_truth_rollout_mean(micro_run) -> None:
    """The ground truth of μ_1 equals the mean return of a fresh rollout of the same policy on the same brains."""
    cfg, data, res = micro_run
    from dbsope.envs.core import make_env
    from dbsope.envs.rollout import rollout

    targets, behaviours = ob.policy_specs(cfg, data)
    task = ob.ground_truth_tasks(cfg, behaviours, data)[0]
    traj = rollout(
        make_env(task.env), tg.build_policy(behaviours[0], data), task.n_episodes, seed=task.seed, n_steps=task.n_steps
    )
    assert res.behaviour_truths[0] == pytest.approx(traj.episode_returns().mean(), abs=1e-12)


def test_behaviour_exploration_sets_mu_and_the_mixtures_but_not_the_targets(micro_run) -> None:
    """The paper-profile frequency run logs μ_i at ε = 1 (PROBLEM_SETTINGS); π_i stays greedy; π_{i,c} mixes
    π_i with that μ_i, so its action probabilities are c·π_i + (1 − c)/13."""
    cfg, data, _ = micro_run
    assert paper("frequency").behaviour_exploration == 1.0 and paper("pattern").behaviour_exploration is None
    explored = dataclasses.replace(cfg, behaviour_exploration=1.0)
    targets, behaviours = ob.policy_specs(explored, data)
    assert all(b.name.endswith("(mu,eps=1)") for b in behaviours)
    assert targets[0].behaviour_exploration is None and targets[4].behaviour_exploration == 1.0
    states = np.random.default_rng(0).uniform(0.0, 1.0, (5, 2, 20))
    mu, pi = tg.build_policy(behaviours[0], data), tg.build_policy(targets[0], data)
    np.testing.assert_allclose(mu.probs(states), 1.0 / 13.0)
    mix = tg.build_policy(targets[5], data)
    np.testing.assert_allclose(mix.probs(states), targets[5].c * pi.probs(states) + (1 - targets[5].c) / 13.0)
    plain, _ = ob.policy_specs(cfg, data)
    assert ob.behaviour_data_tasks(cfg, plain, data)[0] != ob.behaviour_data_tasks(explored, behaviours, data)[0]
    with pytest.raises(ValueError, match="behaviour_exploration"):
        dataclasses.replace(cfg, behaviour_exploration=1.5)
    with pytest.raises(ValueError, match="exploration applies"):
        tr.new_agent("frequency", targets[0].config_name, 0, (1.0, 1.0), env_gamma=0.5).policy("target", 0.5)


def test_periodic_weight_mixes_the_periodic_pattern_into_mu_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Pattern μ_i = w·(periodic 45 Hz + N(0, σ²)) + (1 − w)·checkpoint with exact mixture propensities; the targets
    π_i are unchanged, π_{i,c} mixes π_i with that μ_i; the default w = 0 leaves every key as it was."""
    assert paper("pattern").behaviour_periodic_weight == 0.8 and paper("frequency").behaviour_periodic_weight == 0.0
    monkeypatch.setenv("DBSOPE_DATA_DIR", str(tmp_path))  # the ξ_β calibration goes to the default data dir
    cfg = ob.benchmark_config("pattern", "smoke", behaviour_periodic_weight=0.5)
    ob.ensure_controllers(cfg, cache.Cache(tmp_path))
    targets, behaviours = ob.policy_specs(cfg, tmp_path)
    assert all(b.name.endswith("(mu,periodic=0.5)") for b in behaviours)
    assert targets[0].behaviour_periodic_weight == 0.0 and targets[4].behaviour_periodic_weight == 0.5
    plain_targets, plain_behaviours = ob.policy_specs(dataclasses.replace(cfg, behaviour_periodic_weight=0.0), tmp_path)
    assert tg.PolicySpec.__dataclass_fields__["behaviour_periodic_weight"].metadata["key_neutral"]
    assert "behaviour_periodic_weight" not in to_dict(plain_behaviours[0])
    assert cache.Cache(tmp_path).key("x", targets[0]) == cache.Cache(tmp_path).key("x", plain_targets[0])
    assert cache.Cache(tmp_path).key("x", behaviours[0]) != cache.Cache(tmp_path).key("x", plain_behaviours[0])

    rng = np.random.default_rng(3)
    states = rng.uniform(0.0, 1.0, (64, 2, 20))
    mu, plain_mu = tg.build_policy(behaviours[0], tmp_path), tg.build_policy(plain_behaviours[0], tmp_path)
    periodic = np.zeros(200)
    periodic[(np.arange(90) * 200) // 90] = 1.0
    actions, logp = mu.act(states, rng)
    near_periodic = np.abs(actions - periodic).max(axis=1) < 0.6  # σ = 0.1: the periodic draws stay within 6 σ
    assert 0.3 < near_periodic.mean() < 0.7  # w = 0.5, n = 64
    np.testing.assert_allclose(mu.log_prob(states, actions), logp, rtol=0, atol=1e-9)
    z = (actions - periodic) / 0.1
    lp_periodic = -0.5 * (z * z).sum(1) - 200 * (np.log(0.1) + 0.5 * np.log(2 * np.pi))
    expected = np.logaddexp(np.log(0.5) + lp_periodic, np.log(0.5) + plain_mu.log_prob(states, actions))
    np.testing.assert_allclose(logp, expected, rtol=1e-12)
    with pytest.raises(ValueError, match="pattern problem only"):
        micro(behaviour_periodic_weight=0.5)
    with pytest.raises(ValueError, match="behaviour_periodic_weight must be in"):
        dataclasses.replace(cfg, behaviour_periodic_weight=1.5)


def test_pdwis_of_a_behaviour_on_its_own_data_is_the_on_policy_mean(micro_run) -> None:
    """ope.md §7: with π = μ every ratio is 1 and PDWIS is the Monte-Carlo mean of the logged returns."""
    cfg, data, _ = micro_run
    _, behaviours = ob.policy_specs(cfg, data)
    task = ob.behaviour_data_tasks(cfg, behaviours, data)[0]
    store = cache.Cache(data)
    traj = tg.load_behaviour_data(store.load(tg.BEHAVIOUR_DATA_KIND, task, tg.simulation_code_version(task.env)))
    out = est.run_family("is", {}, task.env, traj, [tg.build_policy(behaviours[0], data)], 15, 0)
    assert out["values"]["pdwis"][0] == pytest.approx(traj.episode_returns().mean(), abs=1e-9)
    assert np.all(traj.policy_ids == 0) and traj.n_episodes == cfg.n_behaviour_episodes


def test_rerun_loads_everything_and_resumes_a_lost_artifact(micro_run) -> None:
    cfg, data, res = micro_run
    store = cache.Cache(data)
    again = ob.run_benchmark(cfg, data_dir=data)
    np.testing.assert_array_equal(again.truths, res.truths)
    lost = res.keys["estimates"][0]
    shutil.rmtree(store.artifact_dir(est.ESTIMATES_KIND, lost))
    resumed = ob.run_benchmark(cfg, data_dir=data)
    for m in res.estimates:
        np.testing.assert_array_equal(resumed.estimates[m], res.estimates[m])
    assert (store.artifact_dir(est.ESTIMATES_KIND, lost) / cache.META_NAME).is_file()


def test_cached_only_mode(micro_run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg, data, res = micro_run
    monkeypatch.setenv("DBSOPE_DATA_DIR", str(data))
    monkeypatch.setenv(cache.CACHED_ONLY_ENV, "1")
    assert ob.run_benchmark(cfg, data_dir=data).tables == res.tables
    with pytest.raises(cache.ArtifactMissing, match="cached-only"):
        ob.run_benchmark(dataclasses.replace(cfg, seed=cfg.seed + 1), data_dir=data)


def test_same_seed_same_result_in_a_fresh_store(micro_run, tmp_path: Path) -> None:
    cfg, _, res = micro_run
    small = dataclasses.replace(cfg, n_repetitions=1)
    other = ob.run_benchmark(small, data_dir=tmp_path)
    np.testing.assert_array_equal(other.truths, res.truths)
    for m in res.estimates:
        np.testing.assert_array_equal(other.estimates[m][0], res.estimates[m][0])
    differs = ob.run_benchmark(dataclasses.replace(small, seed=5, families=("is",)), data_dir=tmp_path)
    assert not np.array_equal(differs.truths, res.truths)


def test_process_pool_gives_the_in_process_result(micro_run, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The stages are independent tasks: on 2 spawned worker processes the artifacts are bit-identical."""
    from dbsope import parallel

    cfg, data, res = micro_run
    small = dataclasses.replace(cfg, families=("is",), data_sizes=(1,))
    monkeypatch.setenv("DBSOPE_DATA_DIR", str(data))
    with parallel.make_executor("processes", 2) as ex:
        other = ob.run_benchmark(small, data_dir=tmp_path, executor=ex)
    np.testing.assert_array_equal(other.truths, res.truths)
    np.testing.assert_array_equal(other.estimates["pdwis"][:, 0], res.estimates["pdwis"][:, 0])


def test_command_line_reuses_the_stored_stages(
    micro_run, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg, data, res = micro_run
    monkeypatch.setenv("DBSOPE_DATA_DIR", str(data))
    monkeypatch.setenv(cache.CACHED_ONLY_ENV, "1")  # everything must come from the micro run's artifacts
    rc = ob.main(
        [
            "--problem",
            "frequency",
            "--profile",
            "smoke",
            "--data-dir",
            str(data),
            "-p",
            'families=["is", "dlmdp"]',
            "-p",
            "data_sizes=[1, 3]",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0 and f"ground truth mean {res.ground_truth_summary['targets']['mean']:.3f}" in out
    assert "DL-MDP RMSE < PDWIS RMSE at every data size" in out
