"""Logged-trajectory schema shared by every data source: BGM rollouts, DL-MDP rollouts and toy MDPs (ope.md §1).

All arrays are shaped ``(n_episodes, T, ...)`` with a fixed horizon ``T``:

==================  =====================  ==========================================================================
field               shape                  meaning
==================  =====================  ==========================================================================
``states``          (n, T, *S) float32     s_t
``actions``         (n, T) int64           discrete policy actions (frequency index, tabular action) — or
                    (n, T, D) float32      score vectors for ``kind == "scores"`` (pattern control, pre-projection)
``rewards``         (n, T) float64         r_t
``next_states``     (n, T, *S) float32     s_{t+1}
``behavior_logp``   (n, T) float64         log μ(u_t | s_t), exact, logged at collection time
``policy_ids``      (n,) int64             which behaviour policy produced each episode
``seeds``           (n,) int64             the seed of each episode's environment (brain)
``env_actions``     (n, T, D) int8 or None the executed action when it differs from ``actions`` (pattern: the top-k
                                           binary slot vector); ``None`` when the executed action *is* ``actions``
==================  =====================  ==========================================================================

Saved as a compressed ``.npz`` (no pickles, deterministic bytes) plus a JSON sidecar holding ``gamma``, ``kind``,
the producing config, the code version, the units and the payload's sha256; ``load`` verifies the hash.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dbsope.io import atomic_write_bytes, atomic_write_json, load_npz_bytes, npz_bytes, read_verified, sha256_bytes
from dbsope.policy import ActionKind

SCHEMA_VERSION = 1
_ARRAY_FIELDS = ("states", "actions", "rewards", "next_states", "behavior_logp", "policy_ids", "seeds")


@dataclass(frozen=True)
class Trajectories:
    """A batch of complete logged episodes of equal length ``T`` (see the module docstring for the fields)."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_states: np.ndarray
    behavior_logp: np.ndarray
    policy_ids: np.ndarray
    seeds: np.ndarray
    gamma: float
    kind: ActionKind
    env_actions: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n, T = np.shape(self.rewards)[:2] if np.ndim(self.rewards) == 2 else (None, None)
        if n is None:
            raise ValueError(f"rewards must have shape (n_episodes, T), got {np.shape(self.rewards)}")
        if self.kind not in ("discrete", "scores"):
            raise ValueError(f"kind must be 'discrete' or 'scores', got {self.kind!r}")
        if not 0.0 <= float(self.gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        for name in ("states", "next_states", "behavior_logp", "actions"):
            shape = np.shape(getattr(self, name))
            if shape[:2] != (n, T):
                raise ValueError(f"{name} must start with (n_episodes, T) = {(n, T)}, got {shape}")
        if np.shape(self.states) != np.shape(self.next_states):
            raise ValueError(f"states {np.shape(self.states)} and next_states {np.shape(self.next_states)} differ")
        if self.kind == "discrete" and np.ndim(self.actions) != 2:
            raise ValueError(f"discrete actions must have shape (n, T), got {np.shape(self.actions)}")
        if self.kind == "scores" and np.ndim(self.actions) != 3:
            raise ValueError(f"score actions must have shape (n, T, D), got {np.shape(self.actions)}")
        for name in ("policy_ids", "seeds"):
            if np.shape(getattr(self, name)) != (n,):
                raise ValueError(f"{name} must have shape (n_episodes,) = {(n,)}, got {np.shape(getattr(self, name))}")
        if self.env_actions is not None and np.shape(self.env_actions)[:2] != (n, T):
            raise ValueError(f"env_actions must start with {(n, T)}, got {np.shape(self.env_actions)}")

    @property
    def n_episodes(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.rewards.shape[1])

    @property
    def n_transitions(self) -> int:
        return self.n_episodes * self.horizon

    @property
    def state_shape(self) -> tuple[int, ...]:
        return tuple(self.states.shape[2:])

    @property
    def executed_actions(self) -> np.ndarray:
        """The action the environment executed: ``env_actions`` if logged, else ``actions``."""
        return self.actions if self.env_actions is None else self.env_actions

    def select(self, episodes: np.ndarray | list[int] | slice) -> Trajectories:
        """A new Trajectories holding the chosen episodes (index array, list or slice), in that order."""
        idx = np.arange(self.n_episodes)[episodes]
        arrays = {name: getattr(self, name)[idx] for name in _ARRAY_FIELDS}
        env = None if self.env_actions is None else self.env_actions[idx]
        return dataclasses.replace(self, **arrays, env_actions=env)

    def first_k_per_policy(self, k: int) -> Trajectories:
        """The first ``k`` episodes (in logged order) of each behaviour policy — the data-size axis of mdp.md §6."""
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        keep: list[int] = []
        for pid in np.unique(self.policy_ids):
            mine = np.flatnonzero(self.policy_ids == pid)
            if len(mine) < k:
                raise ValueError(f"k={k} exceeds the {len(mine)} episodes logged for behaviour policy {int(pid)}")
            keep.extend(mine[:k].tolist())
        return self.select(np.array(sorted(keep)))

    def episode_returns(self, gamma: float | None = None) -> np.ndarray:
        """Discounted return Σ_t γ^t r_t of every episode (raw, not normalised)."""
        g = self.gamma if gamma is None else gamma
        return self.rewards @ (g ** np.arange(self.horizon))

    @staticmethod
    def concatenate(parts: list[Trajectories]) -> Trajectories:
        """Episodes of several Trajectories with equal T, gamma and kind, in order."""
        if not parts:
            raise ValueError("parts must hold at least one Trajectories")
        first = parts[0]
        for p in parts[1:]:
            if (p.horizon, p.gamma, p.kind, p.state_shape) != (
                first.horizon,
                first.gamma,
                first.kind,
                first.state_shape,
            ):
                raise ValueError("all parts must share horizon, gamma, kind and state shape")
            if (p.env_actions is None) != (first.env_actions is None):
                raise ValueError("either every part logs env_actions or none does")
        arrays = {name: np.concatenate([getattr(p, name) for p in parts]) for name in _ARRAY_FIELDS}
        env = None if first.env_actions is None else np.concatenate([p.env_actions for p in parts])
        return dataclasses.replace(first, **arrays, env_actions=env)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path, config: dict[str, Any] | None = None, units: dict[str, str] | None = None) -> Path:
        """Write ``path`` (.npz) and ``path.json`` (sidecar with sha256) atomically; returns the .npz path."""
        from dbsope import __version__

        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        arrays = {name: getattr(self, name) for name in _ARRAY_FIELDS}
        if self.env_actions is not None:
            arrays["env_actions"] = self.env_actions
        payload = npz_bytes(arrays)
        sidecar = {
            "schema_version": SCHEMA_VERSION,
            "gamma": float(self.gamma),
            "kind": self.kind,
            "n_episodes": self.n_episodes,
            "horizon": self.horizon,
            "sha256": sha256_bytes(payload),
            "code_version": __version__,
            "config": config or {},
            "units": units or {},
            "meta": self.meta,
        }
        atomic_write_bytes(path, payload)
        atomic_write_json(sidecar_path(path), sidecar)
        return path

    @staticmethod
    def load(path: str | Path) -> Trajectories:
        """Load and verify a dataset written by ``save`` (raises ``ChecksumError`` on a sha256 mismatch)."""
        path = Path(path)
        sidecar = json.loads(sidecar_path(path).read_text())
        if sidecar.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(f"{path}: schema_version {sidecar.get('schema_version')} != {SCHEMA_VERSION}")
        arrays = load_npz_bytes(read_verified(path, sidecar["sha256"]))
        env = arrays.pop("env_actions", None)
        return Trajectories(
            **arrays, env_actions=env, gamma=sidecar["gamma"], kind=sidecar["kind"], meta=sidecar.get("meta", {})
        )


def sidecar_path(npz_path: str | Path) -> Path:
    p = Path(npz_path)
    return p.with_name(p.name + ".json")
