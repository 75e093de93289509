"""The state of one Algorithm 1 run between visit blocks (candidates, the buffer B as visit episodes, the
selections, the cost counters), its result type, and the per-visit resume file
(``<data_dir>/.resume/ope_rl_run/<key>/state.pt``, ``torch.load(weights_only=True)``).
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dbsope.agents import training as tr
from dbsope.io import atomic_write_bytes

RESUME_DIR = ".resume"
"""Per-visit resume states live in ``<data_dir>/.resume/`` (not artifacts: removed when a run is sealed)."""
_RESUME_FORMAT = "dbsope.ope_rl.resume/1"


@dataclass
class RunResult:
    """One (method, seed) run of Algorithm 1.

    Visit arrays (K visits): ``visit_episode``, ``deployed`` (candidate index), ``return_undiscounted`` (Σ_j r_j of
    the deployed policy, Fig. 11), ``return_discounted``, ``frac_r_a``, ``pulse_hz_mean``, ``e_bar_mean``,
    ``beta_bar_mean_mv2``; the episodes themselves: ``states`` (K, T+1, 2, l), ``actions``, ``rewards``,
    ``behavior_logp``, ``brain_seeds``. Selection arrays (S selections, one per OPE episode): ``selection_episode``,
    ``chosen``, ``estimate`` / ``estimate_stderr`` (S, n_candidates; NaN for the baseline), ``truth`` (S,
    n_candidates; NaN where not evaluated), ``regret``, ``regret_uniform``, ``rank_corr``.
    """

    method: str
    seed: int
    candidates: tuple[str, ...]
    arrays: dict[str, np.ndarray]
    cost: dict[str, float]
    key: str = ""

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]


@dataclass
class RunState:
    """What a run has done so far (resumable after every visit block)."""

    agents: list[tr.Agent]
    deployed_next: int
    visits: list[dict[str, np.ndarray]] = field(default_factory=list)
    selections: list[dict[str, Any]] = field(default_factory=list)
    cost: dict[str, float] = field(default_factory=dict)


COST_FIELDS: tuple[str, ...] = (
    "bgm_brain_s_visits",
    "bgm_brain_s_truth",
    "dlmdp_model_brain_s",
    "dlmdp_fit_steps",
    "agent_updates",
    "wall_visit_env_s",
    "wall_visit_agent_s",
    "wall_offline_s",
    "wall_dlmdp_fit_s",
    "wall_dlmdp_rollout_s",
    "wall_truth_s",
    "wall_total_s",
)
"""Cost counters of a run: simulated brain-seconds on the BGM (visits incl. warm-up; held-out truth) and in the
DL-MDP (model steps × T_w), DL-MDP gradient steps, agent updates, and wall seconds per stage."""


def save_resume(path: Path, state: RunState) -> None:
    """Write ``state`` atomically to ``path``."""
    payload = {
        "format": _RESUME_FORMAT,
        "agents": [a.state_dict() for a in state.agents],
        "deployed_next": int(state.deployed_next),
        "visits": [{k: torch.as_tensor(np.asarray(v)) for k, v in x.items()} for x in state.visits],
        "selections": [
            {k: (torch.as_tensor(v) if isinstance(v, np.ndarray) else v) for k, v in s.items()}
            for s in state.selections
        ],
        "cost": dict(state.cost),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_resume(path: Path, state: RunState) -> None:
    """Restore a ``save_resume`` file into a fresh ``state`` (the candidates re-observe B in order)."""
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if payload.get("format") != _RESUME_FORMAT or len(payload["agents"]) != len(state.agents):
        raise ValueError(f"{path} is not an Algorithm-1 resume state for {len(state.agents)} candidates; delete it")
    for agent, sd in zip(state.agents, payload["agents"], strict=True):
        agent.load_state_dict(sd)
    state.visits = [{k: v.numpy() for k, v in x.items()} for x in payload["visits"]]
    for v in state.visits:
        for agent in state.agents:  # every candidate's replay buffer is B, in the order the tuples came
            agent.observe(v["states"][:-1], v["actions"], v["rewards"], v["states"][1:])
    state.selections = [
        {k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in s.items()} for s in payload["selections"]
    ]
    state.deployed_next = int(payload["deployed_next"])
    state.cost = {k: float(payload["cost"].get(k, 0.0)) for k in COST_FIELDS}
