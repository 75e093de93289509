"""Storage of RL controllers (paper §5.1): per-episode ``rl_checkpoint`` artifacts (policy weights, the episode's
transitions, the learning curve, a summary), the one learner state per run that resuming needs
(``<data_dir>/rl_learner/<run key>.pt`` + sha256 sidecar), loading a stored controller, and pruning the
checkpoints nothing reads.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dbsope import cache
from dbsope.agents.training_setup import (
    ARTIFACT_KIND,
    Agent,
    TrainingConfig,
    checkpoint_config,
    config_names,
    env_config,
    new_agent,
    state_scale_of,
    training_config,
)
from dbsope.config import to_dict
from dbsope.envs.calibration import resolved_reward
from dbsope.envs.core import DBSEnv, make_env
from dbsope.io import ChecksumError, atomic_write_bytes, atomic_write_json, read_verified, sha256_bytes


def learner_path(store: cache.Cache, problem: str, name: str, env: DBSEnv, training: TrainingConfig, seed: int) -> Path:
    """``<data_dir>/rl_learner/<run key>.pt``: the full learner state of a run's last episode (for resuming)."""
    run_cfg = checkpoint_config(problem, name, env.config, env.reward_config, training.brains_per_controller, seed, 0)
    return store.root / "rl_learner" / f"{store.key('rl_learner', run_cfg)}.pt"


def write_learner(
    store: cache.Cache,
    problem: str,
    name: str,
    agent: Agent,
    env: DBSEnv,
    training: TrainingConfig,
    seed: int,
    episode: int,
    checkpoint_key: str,
) -> None:
    """Overwrite the run's learner state (agent.state_dict()) after ``episode``, naming its checkpoint."""
    buf = io.BytesIO()
    torch.save(agent.state_dict(), buf)
    payload = buf.getvalue()
    path = learner_path(store, problem, name, env, training, seed)
    atomic_write_bytes(path, payload)
    atomic_write_json(
        path.with_name(path.name + ".json"),
        {"episode": episode, "checkpoint_key": checkpoint_key, "sha256": sha256_bytes(payload), "config_name": name},
    )


def read_learner(
    store: cache.Cache, problem: str, name: str, env: DBSEnv, training: TrainingConfig, seed: int
) -> tuple[int, str, dict[str, Any]] | None:
    """(episode, checkpoint key, state) of the run's stored learner state, or None if absent or corrupt."""
    path = learner_path(store, problem, name, env, training, seed)
    side = path.with_name(path.name + ".json")
    if not (path.is_file() and side.is_file()):
        return None
    try:
        meta = json.loads(side.read_text())
        state = torch.load(io.BytesIO(read_verified(path, meta["sha256"])), weights_only=True)
    except (ChecksumError, ValueError, KeyError, RuntimeError):
        return None
    return int(meta["episode"]), str(meta["checkpoint_key"]), state


def load_weights(art: cache.Artifact) -> dict[str, Any]:
    """The policy weights (``policy.pt``) of a checkpoint artifact, loaded with ``weights_only``."""
    return torch.load(io.BytesIO(art.read_bytes("policy.pt")), weights_only=True)


def save_checkpoint(
    store: cache.Cache,
    problem: str,
    name: str,
    agent: Agent,
    curve: dict[str, list[float]],
    env: DBSEnv,
    training: TrainingConfig,
    seed: int,
    episode: int,
    ep_arrays: dict[str, np.ndarray],
) -> str:
    """Store the controller after ``episode`` training episodes (policy.pt, episode.npz, curve.npz, summary.json);
    returns the artifact key."""
    cfg = checkpoint_config(problem, name, env.config, env.reward_config, training.brains_per_controller, seed, episode)

    def compute(out: Path) -> dict[str, Any]:
        buf = io.BytesIO()
        torch.save(agent.weights(), buf)
        (out / "policy.pt").write_bytes(buf.getvalue())
        cache.save_arrays(out / "episode.npz", ep_arrays)
        cache.save_arrays(out / "curve.npz", {k: np.asarray(v, dtype=np.float64) for k, v in curve.items()})
        last = {k: v[-1] for k, v in curve.items()}
        cache.save_json(
            out / "summary.json",
            {
                "problem": problem,
                "config_name": name,
                "episode": episode,
                "seed": seed,
                "agent_config": to_dict(agent.cfg),
                "state_scale": list(agent.state_scale),
                "reward_in_force": to_dict(env.reward_config),
                "last_episode": _finite(last),
                "units": {"beta_bar_mean_mv2": "mV^2", "pulse_hz_mean": "Hz", "wall_s": "s", "returns": "raw sums"},
            },
        )
        return {"episode": episode, "return_discounted": _finite(last)["return_discounted"]}

    return store.get_or_compute(ARTIFACT_KIND, cfg, compute, fresh=True).key


def _finite(d: dict[str, float]) -> dict[str, float | None]:
    return {k: (float(v) if math.isfinite(v) else None) for k, v in d.items()}


def load_checkpoint(
    problem: str,
    config_name: str,
    episode: int | None = None,
    profile: str = "smoke",
    seed: int = 0,
    *,
    training: TrainingConfig | None = None,
    data_dir: str | Path | None = None,
) -> tuple[Agent, cache.Artifact]:
    """The agent stored after ``episode`` (default: the profile's last) training episodes, and its artifact.

    Only the policy's weights are loaded (actor or Q-network): enough to act, not to continue training.

    A ``dbsope.cache.CacheMiss`` names what to run when the checkpoint is not stored.
    """
    training = training or training_config(profile)
    ep = training.n_episodes if episode is None else int(episode)
    if not 1 <= ep:
        raise ValueError(f"episode must be >= 1, got {episode}")
    env_cfg = env_config(problem, training)
    reward = resolved_reward(env_cfg, data_dir)
    cfg = checkpoint_config(problem, config_name, env_cfg, reward, training.brains_per_controller, seed, ep)
    store = cache.Cache(data_dir)
    try:
        art = store.load(ARTIFACT_KIND, cfg)
    except cache.CacheMiss as e:
        raise cache.CacheMiss(
            f"{e}; train it with train_controllers({problem!r}, [{config_name!r}], profile={profile!r}, seed={seed})"
        ) from None
    agent = new_agent(problem, config_name, seed, state_scale_of(reward), env_gamma=env_cfg.gamma)
    agent.load_weights(load_weights(art))
    return agent, art


def controllers_stored(
    problem: str,
    profile: str = "smoke",
    seed: int = 0,
    episode: int | None = None,
    names: Sequence[str] | None = None,
    *,
    training: TrainingConfig | None = None,
    data_dir: str | Path | None = None,
) -> bool:
    """Whether the checkpoints of ``names`` (default: the problem's four) after ``episode`` of the training run
    ``training`` (default: the profile's) are all stored."""
    try:
        for name in names or config_names(problem):
            load_checkpoint(problem, name, episode, profile, seed, training=training, data_dir=data_dir)
    except cache.CacheMiss:
        return False
    return True


def prune_checkpoints(
    problem: str,
    profile: str = "smoke",
    seed: int = 0,
    keep_episodes: Sequence[int] = (10,),
    *,
    training: TrainingConfig | None = None,
    data_dir: str | Path | None = None,
) -> list[str]:
    """Delete the problem's stored per-episode checkpoints except ``keep_episodes`` and the last one, and the
    runs' learner states; returns the removed artifact keys.

    What the figures and Experiment 5.1 read is the behaviour checkpoint (episode 10) and the final controller;
    the other 2 × 48 checkpoints of a paper run (~200 MB, mostly ``policy.pt`` and ``episode.npz``) only serve to
    resume or extend training. After pruning, ``train_controllers`` on the same run loads the final checkpoint
    instead of training; extending the run to more episodes retrains from episode 0 (deterministically, so the
    same checkpoints). Completeness is checked first: nothing is deleted unless every controller has all its
    ``n_episodes`` checkpoints.
    """
    import shutil

    training = training or training_config(profile)
    keep = {int(e) for e in keep_episodes} | {training.n_episodes}
    env_cfg = env_config(problem, training)
    reward = resolved_reward(env_cfg, data_dir)
    store = cache.Cache(data_dir)
    doomed: list[str] = []
    for name in config_names(problem):
        for ep in range(1, training.n_episodes + 1):
            cfg = checkpoint_config(problem, name, env_cfg, reward, training.brains_per_controller, seed, ep)
            if not store.exists(ARTIFACT_KIND, cfg):
                raise cache.CacheMiss(
                    f"{problem} {name}: checkpoint of episode {ep} is not stored; finish training "
                    f"before pruning (train_controllers({problem!r}, profile={profile!r}))"
                )
            if ep not in keep:
                doomed.append(store.key(ARTIFACT_KIND, cfg))
    env = make_env(env_cfg, reward)
    for name in config_names(problem):
        path = learner_path(store, problem, name, env, training, seed)
        for f in (path, path.with_name(path.name + ".json")):
            f.unlink(missing_ok=True)
    for key in doomed:
        shutil.rmtree(store.artifact_dir(ARTIFACT_KIND, key))
    store.rebuild_manifest()
    return doomed
