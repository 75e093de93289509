"""The shared step loop and the ControlProblem seam (issue 17) change no number.

Every digest below was recorded on main's code (commit ae2fd83, before the refactor) with ``python
tests/test_step_loop_identity.py``: RL training of both problems (weights, learning curves, stored episodes and
checkpoint keys), rollouts of a trained and a periodic policy per problem (synthetic simulator), Algorithm 1 runs
(both methods, frequency, and the pattern variant), one rollout on the real BGM (2 episodes x 2 steps) and a stored
paper-profile checkpoint of each problem loaded from ``data/`` and acting on its own stored states. A digest is the
sha256 of every array's dtype, shape and bytes (and of every other value's repr), so any changed number, dtype or
shape fails. Timings are left out.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from dbsope import cache, paths
from dbsope.agents import FixedPattern, PeriodicFrequency, evenly_spaced_pattern
from dbsope.agents import training as tr
from dbsope.data import Trajectories
from dbsope.envs import FrequencyEnv, FrequencyEnvConfig, PatternEnv, PatternEnvConfig, RewardConfig, rollout
from dbsope.experiments import ope_rl

torch.set_num_threads(1)

REWARD = RewardConfig(xi_e=0.1, xi_beta_mv2=5.0)
SYNTH = tr.TrainingConfig(n_episodes=2, horizon=40, simulator="synthetic", xi_beta_mv2=5.0)
CONFIGS = {"pattern": ["ac_au1e-5_ac1e-4", "ac_au5e-5_ac5e-4"], "frequency": ["dqn_aq1e-3", "dqn_aq1e-5"]}
TIMINGS = ("wall_s", "env_s", "agent_s")
ALG1 = dict(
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
STORED = {"pattern": "ac_au1e-5_ac1e-4", "frequency": "dqn_aq1e-4"}

RECORDED = {
    "algorithm1": {
        "frequency_ope": "c46e39a218a8967af28ebbb8fa6b777a",
        "frequency_random": "79e1e02d58d280416d3a6529103aa544",
        "pattern_ope": "4cd7e5a6fd6bc1d01d8f475c8e33cdbb",
    },
    "bgm_rollout": "13fc833e7142a32430b910c9c66991d3",
    "rollout_frequency": {
        "behaviour": "e162a0ee2cf62a07199ab234b2841bdc",
        "periodic": "bf1de3627e173973200bbe9ade6f0c6c",
        "target": "08a83be54872fcfc013cb0162c3c2838",
    },
    "rollout_pattern": {
        "behaviour": "b28ed7994438f06a7ee8a5906d9372b1",
        "periodic": "aa4f40456b8cc179ca033ef38740ab54",
        "target": "b28ed7994438f06a7ee8a5906d9372b1",
    },
    "stored_frequency": "3b999855e12b364378bd3fffe3dcf2ba",
    "stored_pattern": "ccb53791ff4892aef19b494f2650c676",
    "training_frequency": {
        "dqn_aq1e-3": "b62f2925d199cb8fc14380ad3c6b0af1",
        "dqn_aq1e-5": "3df0709c65304a8397c96f3760664534",
    },
    "training_pattern": {
        "ac_au1e-5_ac1e-4": "561432028fc2e919bde7fbcb75b2adcf",
        "ac_au5e-5_ac5e-4": "1042ccf30941b75f0a04367ff51e818f",
    },
}
"""Digests recorded on main (ae2fd83) by running this file as a script."""


def digest(value: Any) -> str:
    h = hashlib.sha256()
    _feed(h, value)
    return h.hexdigest()[:32]


def _feed(h: Any, value: Any) -> None:
    if isinstance(value, dict):
        for k in sorted(value):
            h.update(f"<{k}>".encode())
            _feed(h, value[k])
    elif isinstance(value, (list, tuple)):
        h.update(f"[{len(value)}".encode())
        for v in value:
            _feed(h, v)
    elif isinstance(value, torch.Tensor):
        _feed(h, value.detach().cpu().numpy())
    elif isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    else:
        h.update(repr(value).encode())


def trajectories_dict(data: Trajectories) -> dict[str, Any]:
    fields = ("states", "actions", "rewards", "next_states", "behavior_logp", "policy_ids", "seeds", "env_actions")
    return {
        "arrays": {f: getattr(data, f) for f in fields},
        "gamma": data.gamma,
        "kind": data.kind,
        "meta": json.dumps(_recorded_meta(data.meta), sort_keys=True, default=str),
    }


def _recorded_meta(meta: dict[str, Any]) -> dict[str, Any]:
    """The sidecar meta as recorded: ``EnvConfig.precision`` came after the recording (issue 21; key-neutral at its
    float64 default), so at float64 it is left out; any other field, or float32, still changes the digest."""
    env = dict(meta.get("env", {}))
    if env.get("precision") == "float64":
        del env["precision"]
    return {**meta, "env": env} if "env" in meta else meta


def train(problem: str, data_dir: Path) -> dict[str, tr.TrainingRun]:
    return tr.train_controllers(problem, CONFIGS[problem], seed=3, training=SYNTH, data_dir=data_dir)


def training_digests(problem: str, data_dir: Path) -> dict[str, str]:
    runs = train(problem, data_dir)
    store = cache.Cache(data_dir)
    out = {}
    for name, run in runs.items():
        episodes = [store.load_key(tr.ARTIFACT_KIND, k).arrays("episode.npz") for k in run.checkpoint_keys]
        out[name] = digest(
            {
                "weights": run.agent.weights(),
                "state": run.agent.state_dict(),
                "curve": {k: v for k, v in run.curve.items() if k not in TIMINGS},
                "keys": run.checkpoint_keys,
                "episodes": episodes,
            }
        )
    return out


def rollout_digests(problem: str, data_dir: Path) -> dict[str, str]:
    runs = train(problem, data_dir)
    agent = runs[CONFIGS[problem][0]].agent
    if problem == "pattern":
        env = PatternEnv(PatternEnvConfig(simulator="synthetic", horizon=6, reward=REWARD))
        periodic = FixedPattern(evenly_spaced_pattern(), n_pulses=90, sigma=0.1)
    else:
        env = FrequencyEnv(FrequencyEnvConfig(simulator="synthetic", horizon=6, reward=REWARD))
        periodic = PeriodicFrequency(45.0)
    out = {}
    for label, pol in (
        ("behaviour", agent.policy("behaviour")),
        ("target", agent.policy("target")),
        ("periodic", periodic),
    ):
        data = rollout(env, pol, 3, seed=11, batch_size=2, n_steps=5)
        out[label] = digest(trajectories_dict(data))
    return out


def algorithm1_digests() -> dict[str, str]:
    freq = ope_rl.experiment_config("smoke", **ALG1)
    pattern = ope_rl.experiment_config(
        "smoke",
        **{
            **ALG1,
            "problem": "pattern",
            "horizon": 4,
            "dlmdp_chunk_steps": 2,
            "truth_episodes": 0,
            "n_episodes": 4,
            "f_patient": 2,
        },
    )
    runs = {"frequency_ope": (freq, "ope"), "frequency_random": (freq, "random"), "pattern_ope": (pattern, "ope")}
    return {label: digest(ope_rl.run_algorithm1(cfg, method, 0).arrays) for label, (cfg, method) in runs.items()}


def bgm_digest() -> str:
    env = PatternEnv(PatternEnvConfig(horizon=2, reward=RewardConfig(xi_e=0.1, xi_beta_mv2=9.9)))
    data = rollout(env, FixedPattern(evenly_spaced_pattern(), n_pulses=90, sigma=0.1), 2, seed=5, batch_size=2)
    return digest(trajectories_dict(data))


def stored_checkpoint_digest(problem: str) -> str:
    data_dir = paths.repo_root() / "data"
    agent, art = tr.load_checkpoint(problem, STORED[problem], 10, "paper", data_dir=data_dir)
    states = art.arrays("episode.npz")["states"][0, :16]
    acts = {form: agent.policy(form).act(states, np.random.default_rng(0)) for form in ("behaviour", "target")}
    return digest({"key": art.key, "weights": agent.weights(), "acts": acts})


@pytest.mark.parametrize("problem", ["pattern", "frequency"])
def test_training_is_unchanged(problem: str, tmp_path: Path) -> None:
    assert training_digests(problem, tmp_path) == RECORDED[f"training_{problem}"]


@pytest.mark.parametrize("problem", ["pattern", "frequency"])
def test_rollouts_are_unchanged(problem: str, tmp_path: Path) -> None:
    assert rollout_digests(problem, tmp_path) == RECORDED[f"rollout_{problem}"]


def test_algorithm1_is_unchanged() -> None:
    assert algorithm1_digests() == RECORDED["algorithm1"]


def test_bgm_rollout_is_unchanged() -> None:
    assert bgm_digest() == RECORDED["bgm_rollout"]


@pytest.mark.parametrize("problem", ["pattern", "frequency"])
def test_stored_checkpoint_loads_and_acts_as_before(problem: str) -> None:
    assert stored_checkpoint_digest(problem) == RECORDED[f"stored_{problem}"]


def record() -> dict[str, Any]:
    import tempfile

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for problem in ("pattern", "frequency"):
            out[f"training_{problem}"] = training_digests(problem, Path(tmp) / f"t_{problem}")
            out[f"rollout_{problem}"] = rollout_digests(problem, Path(tmp) / f"r_{problem}")
    out["algorithm1"] = algorithm1_digests()
    out["bgm_rollout"] = bgm_digest()
    for problem in ("pattern", "frequency"):
        out[f"stored_{problem}"] = stored_checkpoint_digest(problem)
    return out


if __name__ == "__main__":
    json.dump(record(), sys.stdout, indent=4, sort_keys=True)
    print()
