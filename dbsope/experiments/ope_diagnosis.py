"""Diagnoses of Experiment 5.1 estimators on the stored behaviour data (docs/dlmdp_plus.md); nothing here reads
ground truth.

1. Why the paper's DL-MDP generalises poorly (§Diagnosis; Fig. 8's loss panels), below.
2. ``deis_weight_table``: why DEIS returns exactly r_b / (1 − γ) = 0.200 for the pattern problem's trained targets
   (the effective sample size of its weights and the transitions that carry them; §DEIS).
3. ``fqe_horizon_gap``: the infinite-horizon FQE value against the T_gt-step one the IS family and the ground truth
   estimate (§FQE).

``DiagnosisTask``: the paper's DL-MDP (``dbsope.ope.dlmdp``, the Experiment 5.1 configuration and seed of the
(problem, repetition, data size) cell) trained ``n_steps`` steps with a held-out evaluation every ``eval_every``,
recording per evaluation on the held-out episodes (z = μ_φ(s), standardised units): the NLL of each output group
(EI rows, beta rows, reward), the squared error of the decoder mean, the decoder σ, and KL(q‖p) per latent dimension
(active units: KL > 0.01 nats). One cache artifact ``dlmdp_diagnosis`` per task.
``plus_history`` reads the same cell's DL-MDP+ histories from its stored ``ope_estimates`` artifact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from dbsope import cache, paths, versions
from dbsope.config import KEY_NEUTRAL
from dbsope.experiments import ope_benchmark as ob
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg
from dbsope.problems import control_problem
from dbsope.versions import check_precision

DIAGNOSIS_KIND = "dlmdp_diagnosis"
DIAGNOSIS_FILE = "diagnosis.json"
CODE_VERSION = versions.dlmdp_diagnosis()
GROUPS: tuple[str, ...] = ("EI rows", "beta rows", "reward")


@dataclass(frozen=True)
class DiagnosisTask:
    """The paper's DL-MDP on the Experiment 5.1 cell (``problem``, ``repetition``, ``episodes_per_behaviour``)."""

    problem: str
    repetition: int = 0
    episodes_per_behaviour: int = 15
    n_steps: int = 4000
    eval_every: int = 100
    precision: Literal["float64", "float32"] = field(default="float64", metadata=KEY_NEUTRAL)
    """The simulator precision of the Experiment 5.1 run whose behaviour data are diagnosed (``with_precision``)."""

    def __post_init__(self) -> None:
        control_problem(self.problem)
        check_precision(self.precision)
        if min(self.n_steps, self.eval_every, self.episodes_per_behaviour) < 1 or self.repetition < 0:
            raise ValueError("n_steps, eval_every, episodes_per_behaviour must be >= 1 and repetition >= 0")


def estimate_task(
    problem: str,
    repetition: int,
    episodes_per_behaviour: int,
    family: str,
    data_dir: str | Path | None = None,
    precision: str = "float64",
) -> est.EstimateTask:
    """The paper-profile Experiment 5.1 estimate task of that cell and family (its data keys, seed, horizon), of
    the run at simulator ``precision`` (``ope_benchmark.with_precision``)."""
    root = str(paths.data_dir(data_dir))
    store = cache.Cache(root)
    cfg = ob.with_precision(ob.benchmark_config(problem, "paper"), precision)
    targets, behaviours = ob.policy_specs(cfg, root)
    data_tasks = ob.behaviour_data_tasks(cfg, behaviours, root)
    keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, tg.simulation_code_version(t.env)) for t in data_tasks]
    n_b = len(behaviours)
    tasks = ob.estimate_tasks(cfg, targets, [keys[r * n_b : (r + 1) * n_b] for r in range(cfg.n_repetitions)], root)
    return next(
        t
        for t in tasks
        if t.family == family and t.repetition == repetition and t.episodes_per_behaviour == episodes_per_behaviour
    )


def _groups(v: torch.Tensor) -> list[float]:
    S = v.shape[-1] - 1
    return [float(v[..., : S // 2].mean()), float(v[..., S // 2 : S].mean()), float(v[..., S].mean())]


def produce_diagnosis(task: DiagnosisTask, out: Path, *, data_dir: str | None = None) -> dict[str, Any]:
    """Train and record (module docstring); writes ``diagnosis.json``."""
    from dbsope.ope import dlmdp as dl

    cell = estimate_task(task.problem, task.repetition, task.episodes_per_behaviour, "dlmdp", data_dir, task.precision)
    traj = est.task_data(cell, data_dir)
    cfg = dl.DLMDPConfig(
        action=est.action_encoding(cell.env),
        n_steps=task.n_steps,
        eval_every=task.eval_every,
        batch_size=cell.params["dlmdp_batch_size"],
        seed=cell.seed,
    )
    streams = dl.seeded_streams(cfg.seed, 4)
    model = dl.DLMDP(cfg, traj.state_shape, dl.torch_generator(streams[1]))
    _, held = dl.split_episodes(traj.n_episodes, cfg.heldout_fraction, streams[0])
    s, u, y = dl.transitions(traj.select(held), cfg.action)
    rec: dict[str, list[Any]] = {"step": [], "nll": [], "sq_error": [], "decoder_std": [], "kl_dims": []}

    def on_eval(step: int, m: dl.LearnedMDP) -> None:
        with torch.no_grad():
            S, U, Y = (
                m.state_norm(torch.as_tensor(s)),
                m.action_norm(torch.as_tensor(u)),
                m.target_norm(torch.as_tensor(y)),
            )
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
    cache.save_json(
        out / DIAGNOSIS_FILE,
        {
            "task": {"problem": task.problem, "repetition": task.repetition, "n_tuples": int(traj.n_transitions)},
            "groups": list(GROUPS),
            "history": fit.history.to_dict(),
            "best_step": int(fit.best_step),
            **rec,
            "units": "per transition, standardised units; evaluations at z = mu_phi(s)",
        },
    )
    return {"n_tuples": int(traj.n_transitions)}


def load_diagnosis(task: DiagnosisTask, data_dir: str | Path | None = None) -> dict[str, Any]:
    """The stored diagnosis of ``task`` (computed and stored when missing, unless cached-only)."""
    root = str(paths.data_dir(data_dir))
    art = cache.get_or_compute(
        DIAGNOSIS_KIND,
        task,
        lambda out: produce_diagnosis(task, out, data_dir=root),
        code_version=CODE_VERSION,
        data_dir=root,
    )
    return art.json(DIAGNOSIS_FILE)


def plus_history(
    problem: str,
    repetition: int,
    episodes_per_behaviour: int,
    data_dir: str | Path | None = None,
    precision: str = "float64",
) -> dict[str, Any]:
    """The DL-MDP+ diagnostics (histories included) of that cell's stored ``ope_estimates`` artifact (of the run
    at simulator ``precision``)."""
    root = str(paths.data_dir(data_dir))
    task = estimate_task(problem, repetition, episodes_per_behaviour, "dlmdp_plus", root, precision)
    store = cache.Cache(root)
    art = store.load_key(
        est.ESTIMATES_KIND, store.key(est.ESTIMATES_KIND, task, est.estimator_code_version("dlmdp_plus"))
    )
    return art.json(est.ESTIMATES_FILE)["diagnostics"]


def active_units(kl_dims: np.ndarray | list[float], threshold: float = 0.01) -> int:
    """Latent dimensions whose held-out KL(q‖p) exceeds ``threshold`` nats."""
    return int((np.asarray(kl_dims) > threshold).sum())


def _cell_inputs(
    problem: str,
    repetition: int,
    episodes_per_behaviour: int,
    family: str,
    data_dir: str | Path | None,
    precision: str = "float64",
) -> tuple[est.EstimateTask, Any, list[Any]]:
    root = str(paths.data_dir(data_dir))
    task = estimate_task(problem, repetition, episodes_per_behaviour, family, root, precision)
    return task, est.task_data(task, root), [tg.build_policy(s, root) for s in task.targets]


def deis_weight_table(
    problem: str = "pattern",
    data_dir: str | Path | None = None,
    roles: tuple[str, ...] = ("target",),
    precision: str = "float64",
) -> list[dict[str, Any]]:
    """Per (repetition, data size, target of ``roles``): the stored DEIS estimate and where the self-normalised
    weights q_i ∝ γ^{t_i} β_i of eq. 48 put their mass with w ≡ 1 (the per-step ratios β = π/μ alone): Kish ESS
    (Σq)²/Σq² out of the n transitions, the largest share, the reward of that transition, the largest and median
    log β, and Z_T · r_top, the value a single transition carrying all the mass gives (Z_T = (1 − γ^T)/(1 − γ)).
    Cheap (log-propensities only, no fit); ``dbsope.ope.deis.weight_diagnosis`` adds the fitted w(s) for one cell.
    ``precision``: that of the Experiment 5.1 run read (``ope_benchmark.with_precision``)."""
    from dbsope.ope.importance import target_logp

    root = str(paths.data_dir(data_dir))
    cfg = ob.with_precision(ob.benchmark_config(problem, "paper"), precision)
    store = cache.Cache(root)
    rows: list[dict[str, Any]] = []
    for r in range(cfg.n_repetitions):
        for k in cfg.data_sizes:
            task, traj, policies = _cell_inputs(problem, r, k, "deis", root, precision)
            stored = store.load_key(
                est.ESTIMATES_KIND, store.key(est.ESTIMATES_KIND, task, est.estimator_code_version("deis"))
            ).json(est.ESTIMATES_FILE)["values"]["deis"]
            n, T, g = traj.n_episodes, traj.horizon, float(traj.gamma)
            for i, spec in enumerate(task.targets):
                if spec.role not in roles:
                    continue
                log_beta = target_logp(traj, policies[i]) - traj.behavior_logp
                log_q = log_beta + np.arange(T) * math.log(g)
                q = np.exp(log_q - log_q.max())
                q /= q.sum()
                top = int(np.argmax(q))
                z_T = (1 - g**T) / (1 - g)
                rows.append(
                    {
                        "repetition": r,
                        "n_tuples": int(n * T),
                        "target": spec.name,
                        "deis_stored": float(stored[i]),
                        "ess": float(1.0 / np.square(q).sum()),
                        "n_transitions": int(n * T),
                        "max_share": float(q.max()),
                        "top_episode": top // T,
                        "top_step": top % T,
                        "top_reward": float(traj.rewards.ravel()[top]),
                        "single_transition_value": float(z_T * traj.rewards.ravel()[top]),
                        "max_log_beta": float(log_beta.max()),
                        "median_log_beta": float(np.median(log_beta)),
                    }
                )
    return rows


def fqe_horizon_gap(
    problem: str,
    repetition: int = 0,
    episodes_per_behaviour: int = 3,
    targets: tuple[int, ...] = (0, 1, 2, 3, 4),
    data_dir: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Per target: the stored (infinite-horizon) FQE value, the T_gt-step FQE (``fqe_many(horizon=T_gt)``, same
    seed and sizes; target k's fit is that of ``fqe`` with seed + k whatever the batch) and, as the scale of fit
    noise, the infinite-horizon FQE refitted with another seed. The tail bound γ^T_gt·max|Q| is what the horizon
    alone can account for."""
    from dbsope.ope.fqe import FQEConfig, fqe_many

    root = str(paths.data_dir(data_dir))
    task, traj, policies = _cell_inputs(problem, repetition, episodes_per_behaviour, "fqe", root)
    store = cache.Cache(root)
    stored = store.load_key(
        est.ESTIMATES_KIND, store.key(est.ESTIMATES_KIND, task, est.estimator_code_version("fqe"))
    ).json(est.ESTIMATES_FILE)["values"]["fqe"]
    p = task.params
    cfg = FQEConfig(
        n_iterations=p["fqe_iterations"],
        steps_per_iteration=p["fqe_steps_per_iteration"],
        batch_size=p["fqe_batch_size"],
        n_action_samples=p["fqe_action_samples"],
    )
    rows = []
    chosen = [policies[k] for k in targets]
    with tg.task_threads():
        truncated_fits = fqe_many(traj, chosen, cfg, seeds=[task.seed + k for k in targets], horizon=task.horizon)
        reseeded_fits = fqe_many(traj, chosen, cfg, seeds=[task.seed + k + 10_000 for k in targets])
        for k, truncated_fit, reseeded_fit in zip(targets, truncated_fits, reseeded_fits, strict=True):
            truncated, reseeded = truncated_fit.value, reseeded_fit.value
            rows.append(
                {
                    "target": task.targets[k].name,
                    "fqe_stored": float(stored[k]),
                    "fqe_T_gt": float(truncated),
                    "fqe_other_seed": float(reseeded),
                    "horizon_gap": float(stored[k] - truncated),
                    "seed_gap": float(stored[k] - reseeded),
                    "T_gt": task.horizon,
                    "n_tuples": int(traj.n_transitions),
                }
            )
    return rows
