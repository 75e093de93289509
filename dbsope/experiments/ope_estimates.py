"""Experiment 5.1, estimation half: every OPE estimator on one (repetition, data size) of the behaviour data, for
all 20 targets at once (paper §5.1; ope.md §2-5).

Estimator families (one cache artifact ``ope_estimates`` per family × repetition × data size; a family shares
one fit between the methods it reports):

- ``"dlmdp"``: the paper's DL-MDP (§4.1, eqs. 16-25): one model fit, then 50 model rollouts per target truncated at
  the ground truth's T_gt (mdp.md §6) → method ``dlmdp``;
- ``"is"``: PDIS, PDWIS (the paper's step-wise weighted IS baseline [40]), trajectory IS and WIS → ``pdis``,
  ``pdwis``, ``tis``, ``wis`` (with the final-step effective sample size);
- ``"deis"``: the density-ratio estimator of Liu et al. [32] (the paper's DEIS baseline) → ``deis``;
- ``"fqe"``: fitted Q evaluation, and DR / WDR on that one Q fit → ``fqe``, ``dr``, ``wdr``;
- ``"feedforward"``: the no-latent model ablation of the DL-MDP, rollouts as the DL-MDP → ``feedforward``;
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
from typing import Any, Literal


from dbsope import cache, paths, versions
from dbsope.data import Trajectories
from dbsope.experiments.ope_targets import (BEHAVIOUR_DATA_KIND, EnvConfigT, PolicySpec, build_policy,
                                           load_behaviour_data, task_threads)
from dbsope.envs.core import PatternEnvConfig
from dbsope.policy import Policy

ESTIMATES_KIND = "ope_estimates"
ESTIMATES_FILE = "estimates.json"
Family = Literal["dlmdp", "is", "deis", "fqe", "feedforward", "dlmdp_plus"]
FAMILIES: tuple[str, ...] = ("dlmdp", "is", "deis", "fqe", "feedforward", "dlmdp_plus")
FAMILY_METHODS: dict[str, tuple[str, ...]] = {
    "dlmdp": ("dlmdp",), "is": ("pdis", "pdwis", "tis", "wis"), "deis": ("deis",), "fqe": ("fqe", "dr", "wdr"),
    "feedforward": ("feedforward",), "dlmdp_plus": ("dlmdp_plus",),
}  # fmt: skip
PAPER_METHODS: tuple[str, ...] = ("dlmdp", "deis", "pdwis")
"""The three estimators of the paper's Figs. 9-10."""
EXTRA_METHODS: tuple[str, ...] = ("dlmdp_plus", "fqe", "dr", "wdr", "feedforward", "pdis", "wis")
METHOD_LABELS: dict[str, str] = {
    "dlmdp": "DL-MDP (ours, paper)", "deis": "DEIS [32]", "pdwis": "IS (step-wise WIS [40])", "pdis": "PDIS",
    "tis": "trajectory IS", "wis": "WIS", "fqe": "FQE", "dr": "DR", "wdr": "WDR", "feedforward": "feed-forward model",
    "dlmdp_plus": "DL-MDP+",
}  # fmt: skip


@dataclass(frozen=True)
class EstimatorSettings:
    """Sizes of the learned estimators (the paper gives the DL-MDP's: 80 000 Adam steps at lr 1e-3, 50 rollouts;
    the batch size and the others' sizes are the project's, ope.md)."""

    dlmdp_steps: int = 80_000
    dlmdp_batch_size: int = 256
    dlmdp_eval_every: int = 500
    dlmdp_patience: int = 20
    """Stop a DL-MDP / feed-forward fit after this many held-out evaluations (× ``dlmdp_eval_every`` steps) without
    improvement; the best held-out model is kept either way (``DLMDPConfig.patience``). The paper runs all 80 000
    steps; the held-out objective peaks within a few thousand (pattern actions overfit within hundreds), so the
    remaining steps would only be discarded by the selection. Never tuned on ground truth."""
    model_rollouts: int = 50
    deis_steps: int = 1500
    deis_batch_size: int = 256
    fqe_iterations: int = 25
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
    ``dlmdp_plus_config``'s."""

    def __post_init__(self) -> None:
        bad = [f for f, v in self.__dict__.items() if not isinstance(v, int) or v < 1]
        if bad or self.model_rollouts < 2:
            raise ValueError(f"EstimatorSettings fields must be positive ints (model_rollouts >= 2), bad: {bad}")

    def family_params(self, family: str) -> dict[str, int]:
        """The settings a family's result depends on (its cache key holds only these)."""
        check_family(family)
        prefix = {"dlmdp": "dlmdp_", "feedforward": "dlmdp_", "deis": "deis_", "fqe": "fqe_", "is": "-",
                  "dlmdp_plus": "plus_"}[family]
        out = {k: v for k, v in self.__dict__.items() if k.startswith(prefix)}
        if family in ("dlmdp", "feedforward"):
            out["model_rollouts"] = self.model_rollouts
        return out


def check_family(family: str) -> None:
    if family not in FAMILIES:
        raise ValueError(f"estimator family must be one of {list(FAMILIES)}, got {family!r}")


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
            raise ValueError(f"episodes_per_behaviour and horizon must be >= 1, got {self.episodes_per_behaviour}, "
                             f"{self.horizon}")  # fmt: skip


def task_data(task: EstimateTask, data_dir: str | Path | None) -> Trajectories:
    """The behaviour data of the task: the first k episodes of each behaviour of the repetition."""
    store = cache.Cache(data_dir)
    parts = [load_behaviour_data(store.load_key(BEHAVIOUR_DATA_KIND, key)) for key in task.data_keys]
    return Trajectories.concatenate(parts).first_k_per_policy(task.episodes_per_behaviour)


def action_encoding(env: EnvConfigT) -> Any:
    from dbsope.ope.dlmdp import ActionEncoding

    if isinstance(env, PatternEnvConfig):
        return ActionEncoding.top_k(env.n_pulses, env.n_slots)
    return ActionEncoding.one_hot(len(env.freqs_hz))  # type: ignore[attr-defined]


def run_family(family: str, params: dict[str, int], env: EnvConfigT, traj: Trajectories, targets: list[Policy],
               horizon: int, seed: int) -> dict[str, Any]:
    """{"values": {method: [V̂_k]}, "diagnostics": {...}} of one family on ``traj`` for every target."""
    check_family(family)
    if family == "is":
        return _importance(traj, targets)
    if family == "deis":
        return _deis(traj, targets, params, seed)
    if family == "fqe":
        return _fqe(traj, targets, params, seed)
    if family == "dlmdp_plus":
        return _plus(params, env, traj, targets, horizon, seed)
    return _model(family, params, env, traj, targets, horizon, seed)


def _importance(traj: Trajectories, targets: list[Policy]) -> dict[str, Any]:
    from dbsope.ope.importance import importance_sampling, target_logp

    values: dict[str, list[float]] = {m: [] for m in FAMILY_METHODS["is"]}
    ess: list[float] = []
    for pi in targets:
        lp = target_logp(traj, pi)
        for m in values:
            res = importance_sampling(traj.rewards, traj.behavior_logp, lp, traj.gamma, m)  # type: ignore[arg-type]
            values[m].append(res.value)
            if m == "pdwis":
                ess.append(res.ess)
    return {"values": values, "diagnostics": {"ess_final_step": ess}}


def _deis(traj: Trajectories, targets: list[Policy], params: dict[str, int], seed: int) -> dict[str, Any]:
    from dbsope.ope.deis import DEISConfig, deis

    cfg = DEISConfig(n_steps=params["deis_steps"], batch_size=params["deis_batch_size"])
    vals, bws = [], []
    for k, pi in enumerate(targets):
        res = deis(traj, pi, cfg, seed=seed + k)
        vals.append(res.value)
        bws.append(res.bandwidth)
    return {"values": {"deis": vals}, "diagnostics": {"bandwidth": bws}}


def _fqe(traj: Trajectories, targets: list[Policy], params: dict[str, int], seed: int) -> dict[str, Any]:
    from dbsope.ope.dr import DRConfig, dr, wdr
    from dbsope.ope.fqe import FQEConfig, fqe

    cfg = FQEConfig(n_iterations=params["fqe_iterations"], steps_per_iteration=params["fqe_steps_per_iteration"],
                    batch_size=params["fqe_batch_size"], n_action_samples=params["fqe_action_samples"])  # fmt: skip
    dr_cfg = DRConfig(fqe=cfg)
    values: dict[str, list[float]] = {m: [] for m in FAMILY_METHODS["fqe"]}
    final_loss = []
    for k, pi in enumerate(targets):
        fit = fqe(traj, pi, cfg, seed=seed + k)
        values["fqe"].append(fit.value)
        values["dr"].append(dr(traj, pi, dr_cfg, fqe_result=fit).value)
        values["wdr"].append(wdr(traj, pi, dr_cfg, fqe_result=fit).value)
        final_loss.append(float(fit.loss_history[-1]))
    return {"values": values, "diagnostics": {"fqe_final_td_loss": final_loss}}


def _model(family: str, params: dict[str, int], env: EnvConfigT, traj: Trajectories, targets: list[Policy],
           horizon: int, seed: int) -> dict[str, Any]:
    from dbsope.ope.dlmdp import DLMDPConfig, RolloutConfig, evaluate_policies, fit_dlmdp
    from dbsope.ope.feedforward import FeedForwardConfig, fit_feedforward

    common = dict(action=action_encoding(env), n_steps=params["dlmdp_steps"], batch_size=params["dlmdp_batch_size"],
                  eval_every=min(params["dlmdp_eval_every"], params["dlmdp_steps"]), seed=seed,
                  patience=params["dlmdp_patience"])  # fmt: skip
    t0 = time.perf_counter()
    if family == "dlmdp":
        fit = fit_dlmdp(traj, DLMDPConfig(**common))  # type: ignore[arg-type]
    else:
        fit = fit_feedforward(traj, FeedForwardConfig(**common))  # type: ignore[arg-type]
    fit_s = time.perf_counter() - t0
    est = evaluate_policies(fit.model, targets, traj, RolloutConfig(n_episodes=params["model_rollouts"],
                                                                    horizon=horizon, seed=seed))  # fmt: skip
    return {"values": {family: [e.value for e in est]},
            "diagnostics": {"model_stderr": [e.stderr for e in est], "best_step": int(fit.best_step),
                            "steps_run": int(fit.history.step[-1]),
                            "fit_s": fit_s, "rollout_s": time.perf_counter() - t0 - fit_s}}  # fmt: skip


def dlmdp_plus_config(params: dict[str, int], env: EnvConfigT, gamma: float, horizon: int, seed: int) -> Any:
    """The DL-MDP+ configuration of Experiment 5.1 (``DLMDPPlusConfig`` defaults, the selected design)."""
    from dbsope.ope.dlmdp_plus import DLMDPPlusConfig

    return DLMDPPlusConfig(action=action_encoding(env), n_steps=params["plus_steps"],
                           eval_every=min(params["plus_eval_every"], params["plus_steps"]),
                           patience=params["plus_patience"], selection_horizon=horizon, gamma=float(gamma),
                           seed=seed)  # fmt: skip


def _plus(params: dict[str, int], env: EnvConfigT, traj: Trajectories, targets: list[Policy], horizon: int,
          seed: int) -> dict[str, Any]:
    from dbsope.ope.dlmdp_plus import evaluate_policies_plus, fit_dlmdp_plus

    pf = fit_dlmdp_plus(traj, dlmdp_plus_config(params, env, traj.gamma, horizon, seed))
    t0 = time.perf_counter()
    est = evaluate_policies_plus(pf.model, targets, traj, params["plus_rollouts"], horizon, seed)
    b = list(pf.kstep["step"]).index(pf.best_step)
    return {"values": {"dlmdp_plus": [e.value for e in est]},
            "diagnostics": {"model_stderr": [e.stderr for e in est], "best_step": int(pf.best_step),
                            "steps_run": int(pf.fit.history.step[-1]), "fit_s": pf.fit_s,
                            "rollout_s": time.perf_counter() - t0,
                            "heldout_kstep": {k: float(v[b]) for k, v in pf.kstep.items() if k != "step"},
                            "heldout_elbo": float(pf.fit.history.heldout_elbo[b]),
                            "active_latent_dims": int((pf.kl_dims[b] > 0.01).sum()),
                            "decoder_std": pf.decoder_std[b].tolist(),
                            "history": {**pf.fit.history.to_dict(), **{f"kstep_{k}": v.tolist() for k, v in
                                                                        pf.kstep.items() if k != "step"},
                                        "kl_dims": pf.kl_dims.tolist(), "decoder_std": pf.decoder_std.tolist()}}}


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
    cache.save_json(out / ESTIMATES_FILE, {
        "family": task.family, "targets": [s.name for s in task.targets], "values": res["values"],
        "diagnostics": res["diagnostics"], "n_tuples": int(traj.n_transitions), "n_episodes": int(traj.n_episodes),
        "episodes_per_behaviour": task.episodes_per_behaviour, "repetition": task.repetition, "seed": task.seed,
        "units": "raw discounted returns sum_t gamma^t r_t, gamma 0.5",
    })  # fmt: skip
    return {"n_tuples": int(traj.n_transitions), "estimator_s": time.perf_counter() - t0}
