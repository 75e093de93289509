"""Gymnasium environments over one brain: ``dbsope/Pattern-v0`` and ``dbsope/Frequency-v0`` (paper §3.1, §3.2).

Each wraps the batched environment with B = 1. ``reset(seed=...)`` draws the brain seed from the env's
``np_random`` (or takes ``options={"brain_seed": n}``); episodes end by truncation after ``horizon`` steps.
Pattern actions are score vectors in [0, 1]^n_slots, executed as their top-n_pulses projection (mdp.md §5).
Keyword arguments are fields of the config (``PatternEnvConfig`` / ``FrequencyEnvConfig``), or pass ``config``;
``data_dir`` names where the ξ_β calibration is read from or, the first time, written to (default
``dbsope.paths.data_dir()``: ``$DBSOPE_DATA_DIR``, the checkout's ``data/``, or ``~/.cache/dbsope/data`` for an
installed wheel). The first environment of a simulator and window size calibrates (about 30 s on the BGM) and
says so on stderr, with a progress bar.

The ids are registered when ``dbsope.envs`` is imported; without importing dbsope, gymnasium >= 1.0 imports it
for a module-qualified id, ``gym.make("dbsope.envs:dbsope/Pattern-v0")``, and gymnasium 0.26-0.29 registers the
plain ids on ``import gymnasium`` through the ``gymnasium.envs`` entry point ``register`` (pyproject.toml; the
plugin system was removed in gymnasium 1.0).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dbsope.envs.calibration import resolved_reward
from dbsope.envs.core import DBSEnv, FrequencyEnv, FrequencyEnvConfig, PatternEnv, PatternEnvConfig
from dbsope.envs.rewards import RewardConfig


def _config(cls: type, config: Any, fields: dict[str, Any]) -> Any:
    if config is not None and fields:
        raise ValueError("give either config or config fields as keyword arguments, not both")
    if config is not None:
        return config
    if isinstance(fields.get("reward"), dict):
        fields = {**fields, "reward": RewardConfig(**fields["reward"])}
    return cls(**fields)


class _DBSGymEnv(gym.Env):
    metadata: dict[str, Any] = {"render_modes": []}
    _env: DBSEnv

    def _init_spaces(self) -> None:
        self.observation_space = spaces.Box(0.0, np.inf, shape=self._env.state_shape, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        options = options or {}
        if "brain_seed" in options:
            brain_seed = options["brain_seed"]
            if (
                isinstance(brain_seed, (bool, np.bool_))
                or not isinstance(brain_seed, (int, np.integer))
                or brain_seed < 0
            ):
                raise ValueError(f"options['brain_seed'] must be an integer >= 0, got {brain_seed!r}")
            brain_seed = int(brain_seed)
        else:
            brain_seed = int(self.np_random.integers(2**62))
        obs = self._env.reset([brain_seed])[0]
        return obs, {"brain_seed": brain_seed}

    def _finish(self, executed: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        res = self._env.step(executed)
        info = {k: v[0] for k, v in res.info.items()}
        return res.states[0], float(res.rewards[0]), False, bool(res.done), info


class PatternGymEnv(_DBSGymEnv):
    """Pattern control on one brain; action: slot scores in [0, 1]^n_slots."""

    def __init__(self, config: PatternEnvConfig | None = None, data_dir: str | None = None, **fields: Any) -> None:
        cfg = _config(PatternEnvConfig, config, fields)
        self._env = PatternEnv(cfg, resolved_reward(cfg, data_dir))
        self._init_spaces()
        self.action_space = spaces.Box(0.0, 1.0, shape=(self._env.config.n_slots,), dtype=np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        try:
            a = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError):
            raise ValueError(
                f"action must be a score vector of shape {self.action_space.shape} in [0, 1], got "
                f"{type(action).__name__}"
            ) from None
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must be a score vector of shape {self.action_space.shape}, got {a.shape}")
        bad = np.flatnonzero(~(np.isfinite(a) & (a >= 0.0) & (a <= 1.0)))
        if bad.size:
            raise ValueError(f"action must hold scores in [0, 1] (no NaN); slot {int(bad[0])} is {float(a[bad[0]])!r}")
        return self._finish(self._env.execute(a[None, :]))


class FrequencyGymEnv(_DBSGymEnv):
    """Frequency control on one brain; action: index into ``config.freqs_hz``."""

    def __init__(self, config: FrequencyEnvConfig | None = None, data_dir: str | None = None, **fields: Any) -> None:
        cfg = _config(FrequencyEnvConfig, config, fields)
        self._env = FrequencyEnv(cfg, resolved_reward(cfg, data_dir))
        self._init_spaces()
        self.action_space = spaces.Discrete(self._env.n_actions)

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        a = np.asarray(action)
        if (
            a.size != 1
            or not np.issubdtype(a.dtype, np.integer)
            or not 0 <= int(a.reshape(-1)[0]) < self._env.n_actions
        ):
            raise ValueError(
                f"action must be an integer index in [0, {self._env.n_actions}) into freqs_hz="
                f"{self._env.config.freqs_hz}, got {action!r}"
            )
        return self._finish(self._env.execute(a.reshape(1)))


ENV_IDS: dict[str, str] = {"dbsope/Pattern-v0": "PatternGymEnv", "dbsope/Frequency-v0": "FrequencyGymEnv"}


def register() -> None:
    """Register the two ids with gymnasium (idempotent); also the ``gymnasium.envs`` plugin entry point, called
    inside gymnasium's "dbsope" namespace while ``import gymnasium`` runs (so only ``gymnasium.envs.registration``
    is used, which is complete by then)."""
    from gymnasium.envs.registration import register as gym_register
    from gymnasium.envs.registration import registry

    for env_id, entry in ENV_IDS.items():
        if env_id not in registry:
            gym_register(id=env_id, entry_point=f"dbsope.envs.gym_envs:{entry}")
