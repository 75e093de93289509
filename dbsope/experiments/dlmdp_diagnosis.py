"""Why the paper's DL-MDP generalises poorly, measured on the stored Experiment 5.1 behaviour data (docs/dlmdp_plus.md
§Diagnosis; Fig. 8's loss panels).

``DiagnosisTask``: the paper's DL-MDP (``dbsope.ope.dlmdp``, the Experiment 5.1 configuration and seed of the
(problem, repetition, data size) cell) trained ``n_steps`` steps with a held-out evaluation every ``eval_every``,
recording per evaluation on the held-out episodes (z = μ_φ(s), standardised units): the NLL of each output group
(EI rows, beta rows, reward), the squared error of the decoder mean, the decoder σ, and KL(q‖p) per latent dimension
(active units: KL > 0.01 nats). One cache artifact ``dlmdp_diagnosis`` per task; nothing here reads ground truth.
``plus_history`` reads the same cell's DL-MDP+ histories from its stored ``ope_estimates`` artifact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dbsope import cache, paths, versions
from dbsope.experiments import ope_benchmark as ob
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg

DIAGNOSIS_KIND = "dlmdp_diagnosis"
DIAGNOSIS_FILE = "diagnosis.json"
CODE_VERSION = f"{versions.BASE}+{versions.DLMDP_DIAGNOSIS}"
GROUPS: tuple[str, ...] = ("EI rows", "beta rows", "reward")


@dataclass(frozen=True)
class DiagnosisTask:
    """The paper's DL-MDP on the Experiment 5.1 cell (``problem``, ``repetition``, ``episodes_per_behaviour``)."""

    problem: str
    repetition: int = 0
    episodes_per_behaviour: int = 15
    n_steps: int = 4000
    eval_every: int = 100

    def __post_init__(self) -> None:
        if self.problem not in ("pattern", "frequency"):
            raise ValueError(f"problem must be 'pattern' or 'frequency', got {self.problem!r}")
        if min(self.n_steps, self.eval_every, self.episodes_per_behaviour) < 1 or self.repetition < 0:
            raise ValueError("n_steps, eval_every, episodes_per_behaviour must be >= 1 and repetition >= 0")


def estimate_task(problem: str, repetition: int, episodes_per_behaviour: int, family: str,
                  data_dir: str | Path | None = None) -> est.EstimateTask:
    """The paper-profile Experiment 5.1 estimate task of that cell and family (its data keys, seed, horizon)."""
    root = str(paths.data_dir(data_dir))
    store = cache.Cache(root)
    cfg = ob.benchmark_config(problem, "paper")
    targets, behaviours = ob.policy_specs(cfg, root)
    data_tasks = ob.behaviour_data_tasks(cfg, behaviours)
    keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, tg.simulation_code_version(t.env)) for t in data_tasks]
    n_b = len(behaviours)
    tasks = ob.estimate_tasks(cfg, targets, [keys[r * n_b:(r + 1) * n_b] for r in range(cfg.n_repetitions)])
    return next(t for t in tasks if t.family == family and t.repetition == repetition
                and t.episodes_per_behaviour == episodes_per_behaviour)


def _groups(v: torch.Tensor) -> list[float]:
    S = v.shape[-1] - 1
    return [float(v[..., : S // 2].mean()), float(v[..., S // 2:S].mean()), float(v[..., S].mean())]


def produce_diagnosis(task: DiagnosisTask, out: Path, *, data_dir: str | None = None) -> dict[str, Any]:
    """Train and record (module docstring); writes ``diagnosis.json``."""
    from dbsope.ope import dlmdp as dl

    cell = estimate_task(task.problem, task.repetition, task.episodes_per_behaviour, "dlmdp", data_dir)
    traj = est.task_data(cell, data_dir)
    cfg = dl.DLMDPConfig(action=est.action_encoding(cell.env), n_steps=task.n_steps, eval_every=task.eval_every,
                         batch_size=cell.params["dlmdp_batch_size"], seed=cell.seed)
    streams = dl.seeded_streams(cfg.seed, 4)
    model = dl.DLMDP(cfg, traj.state_shape, dl.torch_generator(streams[1]))
    _, held = dl.split_episodes(traj.n_episodes, cfg.heldout_fraction, streams[0])
    s, u, y = dl.transitions(traj.select(held), cfg.action)
    rec: dict[str, list[Any]] = {"step": [], "nll": [], "sq_error": [], "decoder_std": [], "kl_dims": []}

    def on_eval(step: int, m: dl.LearnedMDP) -> None:
        with torch.no_grad():
            S, U, Y = m.state_norm(torch.as_tensor(s)), m.action_norm(torch.as_tensor(u)), m.target_norm(
                torch.as_tensor(y))
            mu_z, sd_z = m.encoder(S)  # type: ignore[attr-defined]
            mu_y, sd_y = m.decoder(torch.cat([mu_z, U], -1))  # type: ignore[attr-defined]
            nll = 0.5 * ((Y - mu_y) / sd_y) ** 2 + torch.log(sd_y) + 0.5 * math.log(2 * math.pi)
            kl = 0.5 * (mu_z**2 + sd_z**2 - 1 - 2 * torch.log(sd_z))
        rec["step"].append(step)
        rec["nll"].append(_groups(nll.mean(0)))
        rec["sq_error"].append(_groups(((Y - mu_y) ** 2).mean(0)))
        rec["decoder_std"].append(_groups(sd_y.mean(0)))
        rec["kl_dims"].append(kl.mean(0).tolist())

    with tg.task_threads():
        fit = dl.train_model(model, traj, streams, progress=False, on_eval=on_eval)
    cache.save_json(out / DIAGNOSIS_FILE, {
        "task": {"problem": task.problem, "repetition": task.repetition, "n_tuples": int(traj.n_transitions)},
        "groups": list(GROUPS), "history": fit.history.to_dict(), "best_step": int(fit.best_step), **rec,
        "units": "per transition, standardised units; evaluations at z = mu_phi(s)",
    })  # fmt: skip
    return {"n_tuples": int(traj.n_transitions)}


def load_diagnosis(task: DiagnosisTask, data_dir: str | Path | None = None) -> dict[str, Any]:
    """The stored diagnosis of ``task`` (computed and stored when missing, unless cached-only)."""
    root = str(paths.data_dir(data_dir))
    art = cache.get_or_compute(DIAGNOSIS_KIND, task, lambda out: produce_diagnosis(task, out, data_dir=root),
                               code_version=CODE_VERSION, data_dir=root)  # fmt: skip
    return art.json(DIAGNOSIS_FILE)


def plus_history(problem: str, repetition: int, episodes_per_behaviour: int,
                 data_dir: str | Path | None = None) -> dict[str, Any]:
    """The DL-MDP+ diagnostics (histories included) of that cell's stored ``ope_estimates`` artifact."""
    root = str(paths.data_dir(data_dir))
    task = estimate_task(problem, repetition, episodes_per_behaviour, "dlmdp_plus", root)
    store = cache.Cache(root)
    art = store.load_key(est.ESTIMATES_KIND, store.key(est.ESTIMATES_KIND, task, est.estimator_code_version(
        "dlmdp_plus")))  # fmt: skip
    return art.json(est.ESTIMATES_FILE)["diagnostics"]


def active_units(kl_dims: np.ndarray | list[float], threshold: float = 0.01) -> int:
    """Latent dimensions whose held-out KL(q‖p) exceeds ``threshold`` nats."""
    return int((np.asarray(kl_dims) > threshold).sum())
