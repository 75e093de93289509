"""The cost model's arithmetic (``benchmarks/reproduce_cost.py``): list scheduling and critical paths on toy DAGs
with known answers, the work amounts equal to the ones ``dbsope reproduce`` and the stage configs plan."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import reproduce_cost as rc  # noqa: E402
import reproduce_cost_fits as fits  # noqa: E402


def test_list_schedule_independent_tasks_greedy_in_order() -> None:
    # 2 workers, tasks 3, 2, 2, 1 in order: w1 runs 3 then 1 (ends 4), w2 runs 2 then 2 (ends 4)
    makespan, starts = rc.list_schedule([3.0, 2.0, 2.0, 1.0], [[], [], [], []], 2)
    assert makespan == 4.0
    assert starts == [0.0, 0.0, 2.0, 3.0]
    assert rc.list_schedule([3.0, 2.0, 2.0, 1.0], [[], [], [], []], 1)[0] == 8.0
    assert rc.list_schedule([3.0, 2.0, 2.0, 1.0], [[], [], [], []], 64)[0] == 3.0


def test_list_schedule_waits_for_predecessors() -> None:
    # diamond a(1) -> b(5), c(2) -> d(1): with 2 workers d starts when b ends at 6
    durations, preds = [1.0, 5.0, 2.0, 1.0], [[], [0], [0], [1, 2]]
    makespan, starts = rc.list_schedule(durations, preds, 2)
    assert (makespan, starts) == (7.0, [0.0, 1.0, 1.0, 6.0])
    assert rc.list_schedule(durations, preds, 1)[0] == 9.0
    length, path = rc.critical_path(durations, preds)
    assert (length, path) == (7.0, [0, 1, 3])


def test_list_schedule_lets_a_ready_later_task_use_an_idle_worker() -> None:
    # a(10); b(1) needs a; c(5) free: c must not wait behind b, so b runs 10-11 and c 0-5
    makespan, starts = rc.list_schedule([10.0, 1.0, 5.0], [[], [0], []], 2)
    assert (makespan, starts) == (11.0, [0.0, 10.0, 0.0])


def test_list_schedule_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="n_workers"):
        rc.list_schedule([1.0], [[]], 0)
    with pytest.raises(ValueError, match="predecessors"):
        rc.list_schedule([1.0, 1.0], [[1], []], 2)


def test_barrier_and_dag_predecessors() -> None:
    tasks = [
        rc.Task("cal", "calibration", "calibration"),
        rc.Task("a1", "s", "s/a", needs=("calibration",)),
        rc.Task("a2", "s", "s/a", needs=("calibration",)),
        rc.Task("b1", "s", "s/b", needs=("calibration",)),
        rc.Task("c1", "s", "s/c", needs=("s/a",)),
    ]
    assert rc.predecessors(tasks, "barrier") == [[], [0], [0], [0, 1, 2], [0, 1, 2, 3]]
    assert rc.predecessors(tasks, "dag") == [[], [0], [0], [0], [1, 2]]
    with pytest.raises(ValueError, match="schedule"):
        rc.predecessors(tasks, "fifo")


def test_toy_prediction_uses_rates() -> None:
    rates = rc.Rates({1: 0.05, 8: 0.04}, {"gt": 0.01}, {"gt": 2.0}, {"dqn": 0.003}, 0.01, {("p", "fqe", 3): 10.0})
    sim = rc.Task("g", "s", "s/g", sim=(("gt", 8, 100.0), ("gt", 1, 10.0)), updates=(("dqn", 1000),), dlmdp_steps=100)
    fit = rc.Task("f", "s", "s/f", fit=("p", "fqe", 3))
    part = rates.task_cpu(sim)
    assert part["kernel"] == pytest.approx(100 * 0.04 + 10 * 0.05)
    assert part["sim_overhead"] == pytest.approx(110 * 0.01)
    assert part["setup"] == 2.0 and part["agent_updates"] == pytest.approx(3.0) and part["dlmdp"] == pytest.approx(1)
    rates.kernel_speedup, rates.estimator_speedup = 2.0, {"fqe": 4.0, "dlmdp": 8.0, "alg1_dlmdp": 2.0}
    assert rates.task_cpu(sim)["kernel"] == pytest.approx(2.25) and rates.task_cpu(sim)["dlmdp"] == pytest.approx(0.5)
    assert rates.task_cpu(fit)["estimator"] == pytest.approx(2.5)
    pred = rc.predict([sim, fit], rates, workers=(1, 2))
    total = sum(rates.task_cpu(sim).values()) + 2.5
    assert pred["total_cpu_s"] == pytest.approx(total)
    assert pred["wall_s"]["barrier"]["1"] == pytest.approx(total)
    assert pred["wall_s"]["dag"]["2"] == pytest.approx(max(total - 2.5, 2.5))


def test_batches_and_rollout_brain_seconds() -> None:
    assert rc.batches(50, 8) == [8] * 6 + [2]
    assert rc.batches(15, 8) == [8, 7]
    sim = rc.rollout_sim("gt", 50, 8, 16, 2.0)
    assert sim == [("gt", 2, 64.0), ("gt", 8, 48 * 32.0)]
    assert sum(b for _, _, b in sim) == 50 * 16 * 2.0


@pytest.mark.parametrize("n_steps, per_step, starts", [(10, 1, 4), (200, 1, 64), (5, 4, 6), (3, 1, 64)])
def test_updates_after_start_matches_a_real_agent(n_steps: int, per_step: int, starts: int) -> None:
    from dbsope.agents import dqn

    cfg = dataclasses.replace(dqn.get_config(next(iter(dqn.CONFIGS))), learning_starts=starts, batch_size=2)
    agent = dqn.make_agent(cfg, (1.0, 10.0), np.random.SeedSequence(0))
    rng = np.random.default_rng(0)
    n = 0
    for _ in range(n_steps):
        s = rng.random((per_step, 2, 20)).astype(np.float32)
        a, _ = agent.act(s, rng)
        agent.observe(s, a, np.zeros(per_step), s)
        n += agent.update() is not None
    assert rc.updates_after_start(n_steps, per_step, starts, 1) == n


def test_work_amounts_equal_the_reproduce_plan() -> None:
    from dbsope.envs.calibration import CalibrationConfig, brain_seconds
    from dbsope.experiments import reproduce

    tasks = rc.paper_plan("paper")
    by_stage: dict[str, float] = {}
    for t in tasks:
        by_stage[t.stage] = by_stage.get(t.stage, 0.0) + sum(b for k, _, b in t.sim if k != "evaluation")
    for stage in reproduce.STAGES:
        assert by_stage[stage.name] == pytest.approx(stage.cost_brain_s("paper")), stage.name
    assert by_stage["calibration"] == brain_seconds(CalibrationConfig())
    names = [t.name for t in tasks]
    assert len(names) == len(set(names))


def test_task_counts_follow_the_configs() -> None:
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_rl

    tasks = rc.paper_plan("paper")
    cfg = ob.benchmark_config("pattern", "paper")
    mine = [t for t in tasks if t.stage == "ope_pattern"]
    assert sum(t.group == "ope_pattern/data" for t in mine) == cfg.n_repetitions * 4
    assert sum(t.group == "ope_pattern/gt" for t in mine) == 24
    assert sum(t.fit is not None for t in mine) == len(cfg.families) * cfg.n_repetitions * len(cfg.data_sizes)
    alg = ope_rl.experiment_config("paper")
    runs = [t for t in tasks if t.stage == "ope_rl"]
    assert len(runs) == len(alg.methods) * len(alg.seeds)
    assert sum(t.dlmdp_steps for t in runs) == len(alg.seeds) * len(alg.selection_episodes) * alg.dlmdp_steps


def test_speedup_parsing(tmp_path: Path) -> None:
    assert rc.parse_speedups(["fqe=3", "deis=1.5"]) == {"fqe": 3.0, "deis": 1.5}
    for bad in ("fqe", "fqe=0", "=2", "fqe=x", "fqe=inf"):
        with pytest.raises(ValueError, match="FAMILY=FACTOR"):
            rc.parse_speedups([bad])
    doc = tmp_path / "speedups.json"
    doc.write_text(json.dumps({"estimator_speedup": {"pattern/deis": 6.2, "fqe": 3.1}, "source": "ope_speed"}))
    assert rc.parse_speedups([str(doc), "dlmdp=3"]) == {"pattern/deis": 6.2, "fqe": 3.1, "dlmdp": 3.0}
    doc.write_text(json.dumps([1, 2]))
    with pytest.raises(ValueError, match="JSON object"):
        rc.parse_speedups([str(doc)])


def test_speedup_keys_and_lookup() -> None:
    families, problems = ["fqe", "deis"], ["pattern", "frequency"]
    fits.check_speedup_keys({"fqe": 3.0, "pattern/deis": 6.0, "alg1_dlmdp": 1.0}, families, problems)
    for bad in ("dr", "pattern/dr", "cartpole/fqe"):
        with pytest.raises(ValueError, match="unknown keys"):
            fits.check_speedup_keys({bad: 2.0}, families, problems)
    s = {"fqe": 3.0, "pattern/fqe": 2.0}
    assert fits.speedup_of(s, "pattern", "fqe") == 2.0
    assert fits.speedup_of(s, "frequency", "fqe") == 3.0
    assert fits.speedup_of(s, "frequency", "deis") == 1.0
    rates = rc.Rates({1: 0.05}, {}, fit_cpu={("pattern", "fqe", 3): 12.0, ("frequency", "fqe", 3): 12.0})
    rates.estimator_speedup = s
    assert rates.task_cpu(rc.Task("a", "s", "g", fit=("pattern", "fqe", 3)))["estimator"] == pytest.approx(6.0)
    assert rates.task_cpu(rc.Task("b", "s", "g", fit=("frequency", "fqe", 3)))["estimator"] == pytest.approx(4.0)


def _fake_estimate(root: Path, name: str, problem: str, family: str, k: int, wall_s: float) -> None:
    d = root / "ope_estimates" / name
    d.mkdir(parents=True)
    config = {"env": {"simulator": "bgm"}, "targets": [{"problem": problem}], "family": family}
    meta = {"config": {**config, "episodes_per_behaviour": k}, "stats": {"wall_s": wall_s}, "code_version": "v1"}
    (d / "meta.json").write_text(json.dumps(meta))


def test_fit_cpu_baseline_scales_each_family_by_its_measured_ratio(tmp_path: Path) -> None:
    _fake_estimate(tmp_path, "a", "pattern", "fqe", 3, 100.0)
    _fake_estimate(tmp_path, "b", "pattern", "fqe", 3, 300.0)
    _fake_estimate(tmp_path, "c", "pattern", "fqe", 15, 400.0)
    _fake_estimate(tmp_path, "d", "pattern", "deis", 3, 50.0)
    assert fits.stored_fit_cpu(str(tmp_path)) == {
        ("pattern", "fqe", 3): 200.0,
        ("pattern", "fqe", 15): 400.0,
        ("pattern", "deis", 3): 50.0,
    }
    measured = [{"cell": "pattern/fqe/3", "cpu_s": 40.0, "stored_wall_s": 100.0}]
    doc = fits.baseline(measured, str(tmp_path))
    assert doc["cpu_over_stored_wall"] == {"pattern/fqe": pytest.approx(0.4)}
    assert doc["cells"]["pattern/fqe/15"]["cpu_s"] == pytest.approx(160.0)
    assert doc["cells"]["pattern/deis/3"] == {
        "cpu_s": 50.0,
        "stored_wall_s": 50.0,
        "source": "unmeasured",
        "versions": ["v1"],
    }
    path = tmp_path / "fits.json"
    path.write_text(json.dumps(doc))
    loaded = fits.load_fit_cpu(str(path))
    assert loaded[("pattern", "fqe", 3)] == pytest.approx(80.0) and loaded[("pattern", "deis", 3)] == 50.0
    assert fits.version_drift(str(path), str(tmp_path)) == []
    _fake_estimate(tmp_path, "e", "pattern", "deis", 6, 70.0)
    meta = tmp_path / "ope_estimates" / "e" / "meta.json"
    meta.write_text(meta.read_text().replace('"v1"', '"v2"'))
    assert fits.version_drift(str(path), str(tmp_path)) == ["pattern/deis"]
    with pytest.raises(ValueError, match="--fit-cpu takes 'stored'"):
        fits.load_fit_cpu(str(tmp_path / "missing.json"))


def test_goal_line_says_whether_two_workers_meet_three_hours() -> None:
    pred = {"wall_s": {"barrier": {"2": 3.5 * 3600}, "dag": {"2": 2.9 * 3600}}}
    assert "misses the goal by 30 min" in rc.goal_line(pred)
    pred["wall_s"]["barrier"]["2"] = 2.5 * 3600
    assert "MEETS the goal" in rc.goal_line(pred) and "2.90 h with data dependencies only" in rc.goal_line(pred)
    assert "no prediction" in rc.goal_line({"wall_s": {"barrier": {}, "dag": {}}})


def test_split_training_keeps_the_work() -> None:
    whole, split = rc.training_tasks("paper"), rc.training_tasks("paper", split=True)
    assert len(whole) == 2 and len(split) == 2 * 4 + 2
    assert sum(t.brain_s for t in split) == pytest.approx(sum(t.brain_s for t in whole))
    assert sum(n for t in split for _, n in t.updates) == sum(n for t in whole for _, n in t.updates)
    assert {b for t in split if t.group == "controllers/train" for _, b, _ in t.sim} == {1}
    evaluation = [i for i, t in enumerate(split) if t.group == "controllers/evaluation"]
    preds = rc.predecessors([rc.calibration_task(), *split], "dag")
    assert all(set(preds[i + 1]) >= set(range(1, 9)) for i in evaluation)


def test_rates_round_trip_through_the_json_output() -> None:
    rates = rc.Rates({1: 0.05, 8: 0.04}, {"gt": 0.01}, {"gt": 2.0}, {"dqn": 0.003}, 0.01, {("p", "fqe", 3): 10.0})
    rates.kernel_speedup, rates.estimator_speedup = 2.0, {"fqe": 4.0}
    doc = json.loads(json.dumps(rc._jsonable(dataclasses.asdict(rates))))
    back = rc.rates_from_json(doc)
    assert back == dataclasses.replace(rates, kernel_speedup=1.0, estimator_speedup={})
