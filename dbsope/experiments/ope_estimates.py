"""Experiment 5.1, estimation half: every OPE estimator on one (repetition, data size) of the behaviour data, for
all 20 targets at once (paper §5.1; ope.md §2-5).

The estimators are those of the registry (``dbsope.ope.registry``); everything here is derived from it. One cache
artifact ``ope_estimates`` per family × repetition × data size; a family shares one fit between the methods it
reports:

- ``"dlmdp"``: the paper's DL-MDP (§4.1, eqs. 16-25): one model fit, then 50 model rollouts per target truncated at
  the ground truth's T_gt (mdp.md §6) → method ``dlmdp``;
- ``"is"``: PDIS, PDWIS (the paper's step-wise weighted IS baseline [40]), trajectory IS and WIS → ``pdis``,
  ``pdwis``, ``tis``, ``wis`` (with the final-step effective sample size);
- ``"deis"``: the density-ratio estimator of Liu et al. [32] (the paper's DEIS baseline) → ``deis``;
- ``"fqe"``: fitted Q evaluation, and DR / WDR on that one Q fit → ``fqe``, ``dr``, ``wdr``;
- ``"feedforward"``: the no-latent model ablation of the DL-MDP, rollouts as the DL-MDP → ``feedforward``;
- ``"tpdis"``: PDIS with Ionides' √n weight truncation (``dbsope.ope.truncated``) → ``tpdis``;
- ``"dlmdp_plus"``: DL-MDP+ (``dbsope.ope.dlmdp_plus``, docs/dlmdp_plus.md): the paper's structure as an ensemble
  with a bounded decoder σ, weight decay and selection by the held-out k-step return error → ``dlmdp_plus``.

Nothing here sees a ground-truth return: model selection is the DL-MDP's held-out ELBO (eq. 21) or DL-MDP+'s
held-out k-step error on behaviour episodes, the other
estimators have fixed hyperparameters. The data of a task is the first k episodes of each behaviour policy
(``Trajectories.first_k_per_policy``), so |ρ^μ| = 4·k·T tuples of whole episodes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dbsope import cache, versions
from dbsope.data import Trajectories
from dbsope.experiments.ope_targets import (
    BEHAVIOUR_DATA_KIND,
    EnvConfigT,
    PolicySpec,
    build_policy,
    load_behaviour_data,
    task_threads,
)
from dbsope.ope import registry
from dbsope.ope.base import Estimator, EstimatorContext
from dbsope.policy import Policy
from dbsope.problems import problem_of

ESTIMATES_KIND = "ope_estimates"
ESTIMATES_FILE = "estimates.json"
Family = str
FAMILIES: tuple[str, ...] = tuple(f.name for f in registry.FAMILIES)
FAMILY_METHODS: dict[str, tuple[str, ...]] = {f.name: f.method_names for f in registry.FAMILIES}
PAPER_METHODS: tuple[str, ...] = registry.method_names("paper")
"""The three estimators of the paper's Figs. 9-10."""
EXTRA_METHODS: tuple[str, ...] = registry.method_names("extra")
"""The project's estimators drawn in the figures' bottom row."""
METHOD_LABELS: dict[str, str] = registry.labels()


@dataclass(frozen=True)
class EstimatorSettings:
    """Sizes of the learned estimators (the paper gives the DL-MDP's: 80 000 Adam steps at lr 1e-3, 50 rollouts;
    the batch size and the others' sizes are the project's, ope.md)."""

    dlmdp_steps: int = 80_000
    dlmdp_batch_size: int = 256
    dlmdp_eval_every: int = 100
    dlmdp_patience: int = 7
    """Evaluate the held-out objective (eq. 21) of a DL-MDP / feed-forward fit every ``dlmdp_eval_every`` steps and
    stop after ``dlmdp_patience`` evaluations without improvement; the best held-out model is kept either way
    (``DLMDPConfig.patience``). The paper runs all 80 000 steps; the held-out objective peaks within a few thousand
    (pattern actions overfit within hundreds), so the remaining steps would only be discarded by the selection.
    *Deviation*, measured (docs/performance.md §6, ``benchmarks/dlmdp_stopping.py``): every 100 steps with patience
    7 (stop 700 steps past the best) instead of every 500 with patience 20 (10 000 steps) selects, on 21 recorded
    paper-cell fits, a held-out objective within its own seed-to-seed noise of the old rule's and costs 6.8× fewer
    CPU-s; chosen on held-out behaviour data only, never on ground truth."""
    model_rollouts: int = 50
    deis_steps: int = 1500
    deis_batch_size: int = 256
    fqe_iterations: int = 15
    """FQE's Bellman backups (ope.md §5). The truncation error of 15 contracts by γ^15 ≈ 3e-5 at γ = 0.5, far
    below FQE's own seed-to-seed noise; 25 (3e-8) until issue 21, whose 3× for FQE this 40 % cut of steps and V̂
    passes provides. *Measured* (docs/performance.md §5): the estimates move within the estimator's seed spread;
    chosen without ground truth (the contraction bound)."""
    fqe_steps_per_iteration: int = 100
    fqe_batch_size: int = 256
    fqe_action_samples: int = 8
    """Monte-Carlo actions of π per state in the pattern FQE's expectation (ope.md §5)."""
    plus_steps: int = 3000
    plus_eval_every: int = 100
    plus_patience: int = 5
    plus_rollouts: int = 200
    """DL-MDP+ (docs/dlmdp_plus.md): at most ``plus_steps`` AdamW steps, the held-out k-step error every
    ``plus_eval_every`` steps, stopped after ``plus_patience`` evaluations without improvement; ``plus_rollouts``
    model episodes per target (one ensemble member per episode). The rest of its configuration is
    ``dbsope.ope.adapters.LearnedModelPlus``'s."""

    def __post_init__(self) -> None:
        bad = [f for f, v in self.__dict__.items() if not isinstance(v, int) or v < 1]
        if bad or self.model_rollouts < 2:
            raise ValueError(f"EstimatorSettings fields must be positive ints (model_rollouts >= 2), bad: {bad}")

    def family_params(self, family: str) -> dict[str, int]:
        """The settings a family's result depends on (its cache key holds only these; ``registry.Family.settings``)."""
        return {k: getattr(self, k) for k in registry.family(family).settings}


def check_family(family: str) -> None:
    registry.family(family)


def estimator_code_version(family: str) -> str:
    """The code version of ``family``'s estimate artifacts (``dbsope.versions.ESTIMATORS``)."""
    check_family(family)
    return versions.estimator(family)


@dataclass(frozen=True)
class EstimateTask:
    """Family ``family`` on the first ``episodes_per_behaviour`` episodes of each behaviour data artifact in
    ``data_keys`` (one repetition), for every target in ``targets``; ``seed`` seeds every learned estimator."""

    family: str
    params: dict[str, int]
    env: EnvConfigT
    data_keys: tuple[str, ...]
    targets: tuple[PolicySpec, ...]
    episodes_per_behaviour: int
    horizon: int
    """T_gt: the horizon of the model rollouts (the ground truth's truncation)."""
    repetition: int
    seed: int

    def __post_init__(self) -> None:
        check_family(self.family)
        if self.episodes_per_behaviour < 1 or self.horizon < 1:
            raise ValueError(
                f"episodes_per_behaviour and horizon must be >= 1, got {self.episodes_per_behaviour}, {self.horizon}"
            )


def task_data(task: EstimateTask, data_dir: str | Path | None) -> Trajectories:
    """The behaviour data of the task: the first k episodes of each behaviour of the repetition."""
    store = cache.Cache(data_dir)
    parts = [load_behaviour_data(store.load_key(BEHAVIOUR_DATA_KIND, key)) for key in task.data_keys]
    return Trajectories.concatenate(parts).first_k_per_policy(task.episodes_per_behaviour)


def action_encoding(env: EnvConfigT) -> Any:
    """How a learned model encodes the executed actions of ``env``'s problem
    (``dbsope.problems.ControlProblem.model_action_encoding``)."""
    return problem_of(env).model_action_encoding(env)


def estimator(family: str, params: dict[str, int], env: EnvConfigT, horizon: int, seed: int) -> Estimator:
    """The registry's estimator of ``family`` for the problem of ``env``, unfitted."""
    fam = registry.family(family)
    context = EstimatorContext(horizon=horizon, seed=seed, action=action_encoding(env) if fam.needs_action else None)
    return fam.make(params, context)


def run_family(
    family: str,
    params: dict[str, int],
    env: EnvConfigT,
    traj: Trajectories,
    targets: list[Policy],
    horizon: int,
    seed: int,
) -> dict[str, Any]:
    """{"values": {method: [V̂_k]}, "diagnostics": {...}, "stderr": {...}} of one family on ``traj`` for every
    target (``EstimateResult.to_document``)."""
    return estimator(family, params, env, horizon, seed).fit(traj).estimate(targets).to_document()


def produce_estimates(task: EstimateTask, out: Path, *, data_dir: str | None = None) -> dict[str, Any]:
    """``dbsope.parallel`` producer: ``estimates.json`` with V̂ of every method of the family for every target."""
    t0 = time.perf_counter()
    traj = task_data(task, data_dir)
    targets = [build_policy(s, data_dir) for s in task.targets]
    with task_threads():
        res = run_family(task.family, task.params, task.env, traj, targets, task.horizon, task.seed)
    for m, v in res["values"].items():
        if len(v) != len(targets):
            raise RuntimeError(f"{task.family} returned {len(v)} values for {m}, expected {len(targets)}")
    cache.save_json(
        out / ESTIMATES_FILE,
        {
            "family": task.family,
            "targets": [s.name for s in task.targets],
            "values": res["values"],
            "diagnostics": res["diagnostics"],
            "stderr": res["stderr"],
            "n_tuples": int(traj.n_transitions),
            "n_episodes": int(traj.n_episodes),
            "episodes_per_behaviour": task.episodes_per_behaviour,
            "repetition": task.repetition,
            "seed": task.seed,
            "units": "raw discounted returns sum_t gamma^t r_t, gamma 0.5",
        },
    )
    return {"n_tuples": int(traj.n_transitions), "estimator_s": time.perf_counter() - t0}
