"""Training loops (paper §5.1, mdp.md §5-6): several controllers on one batch, per-episode cache checkpoints with
learning curves, exact resume after interruption, determinism under a seed, loading controllers as Policies."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dbsope import cache
from dbsope.agents import training as tr
from dbsope.policy import DiscretePolicy, Policy

torch.set_num_threads(1)
SYNTH = tr.TrainingConfig(n_episodes=2, horizon=4, simulator="synthetic", xi_beta_mv2=5.0)


def weights(run: tr.TrainingRun) -> dict[str, torch.Tensor]:
    return {k: v for k, v in run.agent.state_dict().items() if k in ("actor", "critic", "q")}


def assert_same_runs(a: dict[str, tr.TrainingRun], b: dict[str, tr.TrainingRun]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        for part, sd in weights(a[name]).items():
            for k, v in sd.items():
                assert torch.equal(v, weights(b[name])[part][k]), (name, part, k)
        for k in tr.CURVE_FIELDS:
            if k not in ("wall_s", "env_s", "agent_s"):
                np.testing.assert_array_equal(a[name].curve[k], b[name].curve[k], err_msg=f"{name} {k}")


@pytest.mark.parametrize("problem", tr.PROBLEMS)
def test_all_four_configs_share_one_batch_and_checkpoint_every_episode(problem: str, tmp_path: Path) -> None:
    runs = tr.train_controllers(problem, seed=3, training=SYNTH, data_dir=tmp_path)
    assert list(runs) == tr.config_names(problem) and len(runs) == 4
    store = cache.Cache(tmp_path)
    for name, run in runs.items():
        assert len(run.checkpoint_keys) == 2 and run.resumed_from == 0
        assert run.curve["episode"].tolist() == [1.0, 2.0]
        art = store.load_key(tr.ARTIFACT_KIND, run.checkpoint_keys[-1])
        assert set(art.files) == {"policy.pt", "episode.npz", "curve.npz", "summary.json"}
        ep = art.arrays("episode.npz")
        assert ep["rewards"].shape == (1, 4) and ep["states"].shape == (1, 4, 2, 20)
        np.testing.assert_allclose(art.arrays("curve.npz")["return_discounted"], run.curve["return_discounted"])
        assert art.config["episode"] == 2 and art.config["config_name"] == name
        summary = art.json("summary.json")
        assert summary["reward_in_force"]["xi_beta_mv2"] == 5.0
        first = store.load_key(tr.ARTIFACT_KIND, run.checkpoint_keys[0]).arrays("curve.npz")
        assert first["episode"].tolist() == [1.0]
    if problem == "pattern":
        assert np.all(runs[name].curve["pulse_hz_mean"] == 45.0)
        assert ep["env_actions"].shape == (1, 4, 200) and np.all(ep["env_actions"].sum(-1) == 90)
    else:
        assert ep["env_actions"].shape == (1, 4)
    # every controller saw the same brains (common random numbers), with its own exploration
    seeds = [
        store.load_key(tr.ARTIFACT_KIND, r.checkpoint_keys[0]).arrays("episode.npz")["brain_seeds"]
        for r in runs.values()
    ]
    assert all(np.array_equal(s, seeds[0]) for s in seeds)


def test_same_seed_same_training_different_seed_different(tmp_path: Path) -> None:
    names = ["dqn_aq1e-3", "dqn_aq1e-5"]
    cfg = tr.TrainingConfig(n_episodes=2, horizon=40, simulator="synthetic", xi_beta_mv2=5.0)
    a = tr.train_controllers("frequency", names, seed=0, training=cfg, data_dir=tmp_path / "a")
    b = tr.train_controllers("frequency", names, seed=0, training=cfg, data_dir=tmp_path / "b")
    assert_same_runs(a, b)
    assert a["dqn_aq1e-3"].agent.n_updates == 80 - 64 + 1
    c = tr.train_controllers("frequency", names, seed=1, training=cfg, data_dir=tmp_path / "c")
    assert not np.array_equal(a["dqn_aq1e-3"].curve["reward_mean"], c["dqn_aq1e-3"].curve["reward_mean"])


@pytest.mark.parametrize("problem", tr.PROBLEMS)
def test_resume_after_interruption_equals_uninterrupted(problem: str, tmp_path: Path) -> None:
    """3 episodes straight vs 1 episode, then a new call resuming to 3 (buffer rebuilt from the stored episodes,
    replay past learning_starts so updates run): identical weights and curves."""
    names = tr.config_names(problem)[:2]
    full = tr.TrainingConfig(n_episodes=3, horizon=30, simulator="synthetic", xi_beta_mv2=5.0)
    part = tr.TrainingConfig(n_episodes=1, horizon=30, simulator="synthetic", xi_beta_mv2=5.0)
    straight = tr.train_controllers(problem, names, seed=5, training=full, data_dir=tmp_path / "straight")
    tr.train_controllers(problem, names[:1], seed=5, training=part, data_dir=tmp_path / "resumed")
    resumed = tr.train_controllers(problem, names, seed=5, training=full, data_dir=tmp_path / "resumed")
    assert resumed[names[0]].resumed_from == 1 and resumed[names[1]].resumed_from == 0
    assert_same_runs(straight, resumed)
    assert straight[names[0]].agent.n_updates > 0
    again = tr.train_controllers(problem, names, seed=5, training=full, data_dir=tmp_path / "resumed")
    assert all(r.resumed_from == 3 for r in again.values())
    assert_same_runs(straight, again)


def test_resume_needs_the_matching_learner_state(tmp_path: Path) -> None:
    """The learner state is one file per run: a stale one (crash between checkpoint and learner write) resumes
    from its own episode; a missing one retrains from 0; both reproduce the uninterrupted run exactly. A finished
    run (final checkpoint stored) is loaded without its learner state, never retrained."""
    import shutil

    names = ["dqn_aq1e-3"]
    full = tr.TrainingConfig(n_episodes=3, horizon=30, simulator="synthetic", xi_beta_mv2=5.0)
    two = tr.TrainingConfig(n_episodes=2, horizon=30, simulator="synthetic", xi_beta_mv2=5.0)
    one = tr.TrainingConfig(n_episodes=1, horizon=30, simulator="synthetic", xi_beta_mv2=5.0)
    straight = tr.train_controllers("frequency", names, seed=6, training=full, data_dir=tmp_path / "a")
    d = tmp_path / "b"
    tr.train_controllers("frequency", names, seed=6, training=one, data_dir=d)
    learner = sorted((d / "rl_learner").iterdir())
    assert [p.suffix for p in learner] == [".pt", ".json"]
    saved = tmp_path / "saved"
    shutil.copytree(d / "rl_learner", saved)
    tr.train_controllers("frequency", names, seed=6, training=two, data_dir=d)
    shutil.rmtree(d / "rl_learner")
    shutil.copytree(saved, d / "rl_learner")  # stale: episode 1 while checkpoints 1..2 exist
    stale = tr.train_controllers("frequency", names, seed=6, training=full, data_dir=d)
    assert stale[names[0]].resumed_from == 1
    assert_same_runs(straight, stale)

    shutil.rmtree(d / "rl_learner")  # finished run, learner state gone: loaded as it is
    final_dir = cache.Cache(d).artifact_dir(tr.ARTIFACT_KIND, stale[names[0]].checkpoint_keys[-1])
    mtime = (final_dir / "policy.pt").stat().st_mtime_ns
    done = tr.train_controllers("frequency", names, seed=6, training=full, data_dir=d)
    assert done[names[0]].resumed_from == 3 and done[names[0]].checkpoint_keys == straight[names[0]].checkpoint_keys
    assert (final_dir / "policy.pt").stat().st_mtime_ns == mtime
    for k, v in done[names[0]].agent.weights()["q"].items():
        assert torch.equal(v, straight[names[0]].agent.weights()["q"][k])
    np.testing.assert_array_equal(done[names[0]].curve["reward_mean"], straight[names[0]].curve["reward_mean"])

    shutil.rmtree(final_dir)  # unfinished run, learner state gone: retrained from episode 0
    cache.Cache(d).rebuild_manifest()
    missing = tr.train_controllers("frequency", names, seed=6, training=full, data_dir=d)
    assert missing[names[0]].resumed_from == 0
    assert_same_runs(straight, missing)
    assert cache.Cache(d).verify() == []


def test_controller_policy_loads_behaviour_and_target_forms(tmp_path: Path) -> None:
    tr.train_controllers("frequency", ["dqn_aq1e-4"], seed=2, training=SYNTH, data_dir=tmp_path)
    tr.train_controllers("pattern", ["ac_au1e-5_ac1e-4"], seed=2, training=SYNTH, data_dir=tmp_path)
    s = np.zeros((3, 2, 20), dtype=np.float32)
    mu = tr.controller_policy(
        "frequency", "dqn_aq1e-4", episode=1, seed=2, form="behaviour", training=SYNTH, data_dir=tmp_path
    )
    pi = tr.controller_policy("frequency", "dqn_aq1e-4", seed=2, training=SYNTH, data_dir=tmp_path)
    assert isinstance(mu, DiscretePolicy) and mu.epsilon == 0.1 and pi.epsilon == 0.0
    np.testing.assert_allclose(mu.probs(s).sum(axis=1), 1.0)
    ps = tr.controller_policy("pattern", "ac_au1e-5_ac1e-4", seed=2, training=SYNTH, data_dir=tmp_path)
    assert isinstance(ps, Policy) and ps.kind == "scores" and ps.sigma == 0.1
    curve = tr.learning_curve("pattern", "ac_au1e-5_ac1e-4", seed=2, training=SYNTH, data_dir=tmp_path)
    assert curve["episode"].tolist() == [1.0, 2.0]
    with pytest.raises(cache.CacheMiss, match="train_controllers"):
        tr.controller_policy("frequency", "dqn_aq1e-4", episode=3, seed=2, training=SYNTH, data_dir=tmp_path)
    trained = tr.controller_policy(
        "frequency", "dqn_aq1e-3", seed=2, training=SYNTH, data_dir=tmp_path, train_if_missing=True
    )
    assert trained.kind == "discrete" and len(list((tmp_path / "rl_checkpoint").iterdir())) == 6


def test_bad_arguments_name_the_parameter(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="problem must be one of"):
        tr.train_controllers("amplitude", training=SYNTH, data_dir=tmp_path)
    with pytest.raises(ValueError, match="config_name must be one of"):
        tr.train_controllers("pattern", ["dqn_aq1e-3"], training=SYNTH, data_dir=tmp_path)
    with pytest.raises(ValueError, match="n_episodes"):
        tr.TrainingConfig(n_episodes=0, horizon=2)
    with pytest.raises(ValueError, match="profile"):
        tr.training_config("tiny")


@pytest.mark.parametrize("problem,name", [("pattern", "ac_au5e-5_ac5e-4"), ("frequency", "dqn_aq1e-3")])
def test_tiny_training_on_the_real_simulator_is_deterministic(problem: str, name: str, tmp_path: Path) -> None:
    """Smoke budget on the BGM itself: 2 episodes × 2 steps, one brain, twice with seed 0 -> identical."""
    cfg = tr.TrainingConfig(n_episodes=2, horizon=2, xi_beta_mv2=10.0)
    a = tr.train_controllers(problem, [name], seed=0, training=cfg, data_dir=tmp_path / "a")
    b = tr.train_controllers(problem, [name], seed=0, training=cfg, data_dir=tmp_path / "b")
    assert_same_runs(a, b)
    ep = cache.Cache(tmp_path / "a").load_key(tr.ARTIFACT_KIND, a[name].checkpoint_keys[-1]).arrays("episode.npz")
    assert np.all(np.isfinite(ep["states"])) and np.all(ep["beta_bar_mv2"] > 0)
    assert a[name].curve["env_s"][0] > 0


def test_evaluate_policy_reports_the_must_show_metrics(tmp_path: Path) -> None:
    from dbsope.envs import make_env

    env = make_env(tr.env_config("frequency", SYNTH))
    rows = {k: tr.evaluate_policy(env, p, n_episodes=2, seed=9, n_steps=3) for k, p in tr.baseline_policies().items()}
    assert rows["no DBS"]["pulse_hz_mean"] == 0.0
    assert abs(rows["periodic 180 Hz"]["pulse_hz_mean"] - 180.0) < 1e-9
    assert rows["periodic 180 Hz"]["beta_bar_mean_mv2"] < rows["no DBS"]["beta_bar_mean_mv2"]
    assert set(rows["no DBS"]) >= {"return_discounted", "e_bar_mean", "beta_bar_mean_mv2", "pulse_hz_mean"}


def test_evaluate_controllers_is_a_cached_table_next_to_the_baselines(tmp_path: Path) -> None:
    tr.train_controllers("frequency", seed=4, training=SYNTH, data_dir=tmp_path)
    ev = tr.EvaluationConfig(n_episodes=2, n_steps=3, batch_size=2)
    table = tr.evaluate_controllers("frequency", seed=4, evaluation=ev, training=SYNTH, data_dir=tmp_path)
    assert set(table["rows"]) == set(tr.config_names("frequency")) | {"no DBS", "periodic 45 Hz", "periodic 180 Hz"}
    assert table["rows"]["periodic 45 Hz"]["pulse_hz_mean"] == 45.0
    again = tr.evaluate_controllers("frequency", seed=4, evaluation=ev, training=SYNTH, data_dir=tmp_path)
    assert again == table
    assert len(list((tmp_path / "rl_evaluation").iterdir())) == 1


def test_best_controller_is_the_argmax_of_the_held_out_evaluation(tmp_path: Path) -> None:
    tr.train_controllers("frequency", seed=4, training=SYNTH, data_dir=tmp_path)
    ev = tr.EvaluationConfig(n_episodes=2, n_steps=3, batch_size=2)
    rows = tr.evaluate_controllers("frequency", seed=4, evaluation=ev, training=SYNTH, data_dir=tmp_path)["rows"]
    best = tr.best_controller("frequency", seed=4, evaluation=ev, training=SYNTH, data_dir=tmp_path)
    assert best in tr.config_names("frequency")
    assert rows[best]["return_discounted"] == max(rows[n]["return_discounted"] for n in tr.config_names("frequency"))


def test_prune_keeps_the_behaviour_and_final_checkpoints_and_a_consistent_manifest(tmp_path: Path) -> None:
    synth3 = tr.TrainingConfig(n_episodes=3, horizon=2, simulator="synthetic", xi_beta_mv2=5.0)
    with pytest.raises(cache.CacheMiss, match="finish training"):
        tr.prune_checkpoints("frequency", seed=1, keep_episodes=(1,), training=synth3, data_dir=tmp_path)
    runs = tr.train_controllers("frequency", seed=1, training=synth3, data_dir=tmp_path)
    store = cache.Cache(tmp_path)
    assert len(list((tmp_path / tr.ARTIFACT_KIND).iterdir())) == 4 * 3
    removed = tr.prune_checkpoints("frequency", seed=1, keep_episodes=(1,), training=synth3, data_dir=tmp_path)
    assert sorted(removed) == sorted(r.checkpoint_keys[1] for r in runs.values())
    assert len(list((tmp_path / tr.ARTIFACT_KIND).iterdir())) == 4 * 2
    assert store.verify() == []
    assert not list((tmp_path / "rl_learner").glob("*.pt"))
    for name, run in runs.items():
        for ep in (1, 3):
            agent, art = tr.load_checkpoint("frequency", name, ep, seed=1, training=synth3, data_dir=tmp_path)
            assert art.key == run.checkpoint_keys[ep - 1]
    again = tr.train_controllers("frequency", seed=1, training=synth3, data_dir=tmp_path)  # loaded, not retrained
    assert all(r.resumed_from == 3 for r in again.values())
    assert len(list((tmp_path / tr.ARTIFACT_KIND).iterdir())) == 4 * 2
    final, _ = tr.load_checkpoint("frequency", "dqn_aq1e-3", seed=1, training=synth3, data_dir=tmp_path)
    for k, v in final.weights()["q"].items():
        assert torch.equal(v, runs["dqn_aq1e-3"].agent.weights()["q"][k])
