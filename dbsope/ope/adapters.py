"""The existing estimators behind the :class:`dbsope.ope.base.Estimator` protocol: thin adapters over
``importance``, ``deis``, ``fqe`` / ``dr`` and the learned models (``dlmdp``, ``feedforward``); the algorithms stay
in their modules. Each adapter takes the settings its family declares in the registry (``params``) and an
:class:`~dbsope.ope.base.EstimatorContext`; the numbers are those of the functions they wrap, seed for seed.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

from dbsope.data import Trajectories
from dbsope.ope.base import EstimateResult, EstimatorContext, TargetEstimate
from dbsope.policy import Policy


class LoggedData:
    """Base of the estimators whose fit is per target: ``fit`` only keeps the data."""

    methods: tuple[str, ...] = ()

    def __init__(self, params: Mapping[str, int], context: EstimatorContext) -> None:
        self.params, self.context = dict(params), context
        self._traj: Trajectories | None = None

    def fit(self, trajectories: Trajectories) -> LoggedData:
        self._traj = trajectories
        return self

    @property
    def trajectories(self) -> Trajectories:
        if self._traj is None:
            raise RuntimeError(f"{type(self).__name__}.estimate called before fit(trajectories)")
        return self._traj


class ImportanceSampling(LoggedData):
    """PDIS, PDWIS (the paper's step-wise weighted IS [40]), trajectory IS and WIS (paper eqs. 43-45,
    ``dbsope.ope.importance``), with the final-step ESS of the PDWIS weights."""

    methods = ("pdis", "pdwis", "tis", "wis")

    def estimate(self, policies: Sequence[Policy]) -> EstimateResult:
        from dbsope.ope.importance import importance_sampling, target_logp

        traj = self.trajectories
        out: dict[str, list[TargetEstimate]] = {m: [] for m in self.methods}
        for pi in policies:
            lp = target_logp(traj, pi)
            for m in self.methods:
                res = importance_sampling(
                    traj.rewards,
                    traj.behavior_logp,
                    lp,
                    traj.gamma,
                    m,  # type: ignore[arg-type]
                    log_density=traj.kind == "scores",
                )
                diag = {"ess_final_step": res.ess} if m == "pdwis" else {}
                out[m].append(TargetEstimate(res.value, diagnostics=diag))
        return EstimateResult({m: tuple(v) for m, v in out.items()})


class DensityRatioIS(LoggedData):
    """DEIS, the state density-ratio estimator of Liu et al. [32] (paper eqs. 46-48, ``dbsope.ope.deis``): the
    targets' ratios are fitted side by side with seed ``context.seed`` (``deis_many``: shared bandwidth sample and
    minibatches, target k's network initialised from its own key k)."""

    methods = ("deis",)

    def estimate(self, policies: Sequence[Policy]) -> EstimateResult:
        from dbsope.ope.deis import DEISConfig, deis_many

        cfg = DEISConfig(n_steps=self.params["deis_steps"], batch_size=self.params["deis_batch_size"])
        fits = deis_many(self.trajectories, list(policies), cfg, seed=self.context.seed)
        ests = [TargetEstimate(res.value, diagnostics={"bandwidth": res.bandwidth}) for res in fits]
        return EstimateResult({"deis": tuple(ests)})


class FittedQ(LoggedData):
    """FQE and DR / WDR on that one Q fit (``dbsope.ope.fqe``, ``dbsope.ope.dr``); target k's Q is fitted with
    seed ``context.seed + k``, all targets side by side (``fqe_many``)."""

    methods = ("fqe", "dr", "wdr")

    def estimate(self, policies: Sequence[Policy]) -> EstimateResult:
        from dbsope.ope.dr import DRConfig, dr, wdr
        from dbsope.ope.fqe import FQEConfig, fqe_many
        from dbsope.ope.importance import target_logp

        p = self.params
        cfg = FQEConfig(
            n_iterations=p["fqe_iterations"],
            steps_per_iteration=p["fqe_steps_per_iteration"],
            batch_size=p["fqe_batch_size"],
            n_action_samples=p["fqe_action_samples"],
        )
        dr_cfg, traj = DRConfig(fqe=cfg), self.trajectories
        out: dict[str, list[TargetEstimate]] = {m: [] for m in self.methods}
        seeds = [self.context.seed + k for k in range(len(policies))]
        for pi, fit in zip(policies, fqe_many(traj, list(policies), cfg, seeds=seeds), strict=True):
            out["fqe"].append(TargetEstimate(fit.value, diagnostics={"fqe_final_td_loss": float(fit.loss_history[-1])}))
            lp = target_logp(traj, pi)
            out["dr"].append(TargetEstimate(dr(traj, pi, dr_cfg, fqe_result=fit, log_pi=lp).value))
            out["wdr"].append(TargetEstimate(wdr(traj, pi, dr_cfg, fqe_result=fit, log_pi=lp).value))
        return EstimateResult({m: tuple(v) for m, v in out.items()})


class LearnedModel:
    """A learned MDP fitted once, then ``model_rollouts`` rollouts per target of ``context.horizon`` steps from
    the logged initial states (paper §4.1, eqs. 16-25; ``dbsope.ope.dlmdp``). ``model`` is "dlmdp" (the paper's
    DL-MDP) or "feedforward" (its no-latent ablation, ``dbsope.ope.feedforward``); the standard error is the
    rollouts' Monte-Carlo error. The diagnostics hold the selected and last step and the training history (the
    held-out objective at every evaluation: the early stopping's selection, ``TrainingHistory``)."""

    def __init__(self, params: Mapping[str, int], context: EstimatorContext, model: str) -> None:
        if model not in ("dlmdp", "feedforward"):
            raise ValueError(f"model must be 'dlmdp' or 'feedforward', got {model!r}")
        if context.action is None:
            raise ValueError("the learned-model estimators need EstimatorContext.action (an ActionEncoding)")
        self.params, self.context, self.model = dict(params), context, model
        self.methods = (model,)
        self._fit: Any = None
        self._traj: Trajectories | None = None
        self._fit_s = 0.0

    def fit(self, trajectories: Trajectories) -> LearnedModel:
        from dbsope.ope.dlmdp import DLMDPConfig, fit_dlmdp
        from dbsope.ope.feedforward import FeedForwardConfig, fit_feedforward

        p = self.params
        common = dict(
            action=self.context.action,
            n_steps=p["dlmdp_steps"],
            batch_size=p["dlmdp_batch_size"],
            eval_every=min(p["dlmdp_eval_every"], p["dlmdp_steps"]),
            seed=self.context.seed,
            patience=p["dlmdp_patience"],
        )
        t0 = time.perf_counter()
        if self.model == "dlmdp":
            self._fit = fit_dlmdp(trajectories, DLMDPConfig(**common))  # type: ignore[arg-type]
        else:
            self._fit = fit_feedforward(trajectories, FeedForwardConfig(**common))  # type: ignore[arg-type]
        self._fit_s = time.perf_counter() - t0
        self._traj = trajectories
        return self

    def estimate(self, policies: Sequence[Policy]) -> EstimateResult:
        from dbsope.ope.dlmdp import RolloutConfig, evaluate_policies

        if self._fit is None or self._traj is None:
            raise RuntimeError("LearnedModel.estimate called before fit(trajectories)")
        t0 = time.perf_counter()
        rollout = RolloutConfig(
            n_episodes=self.params["model_rollouts"], horizon=self.context.horizon, seed=self.context.seed
        )
        est = evaluate_policies(self._fit.model, list(policies), self._traj, rollout)
        return EstimateResult(
            {self.model: tuple(TargetEstimate(e.value, e.stderr) for e in est)},
            {
                "best_step": int(self._fit.best_step),
                "steps_run": int(self._fit.history.step[-1]),
                "fit_s": self._fit_s,
                "rollout_s": time.perf_counter() - t0,
                "history": self._fit.history.to_dict(),
            },
        )


def dlmdp(params: Mapping[str, int], context: EstimatorContext) -> LearnedModel:
    return LearnedModel(params, context, "dlmdp")


def feedforward(params: Mapping[str, int], context: EstimatorContext) -> LearnedModel:
    return LearnedModel(params, context, "feedforward")


class LearnedModelPlus:
    """DL-MDP+ (docs/dlmdp_plus.md; ``dbsope.ope.dlmdp_plus``): the paper's encoder/decoder and κ-ELBO (eq. 21) as
    an ensemble with a bounded decoder σ, the checkpoint chosen by the held-out k-step return error on behaviour
    episodes (k = ``context.horizon``), then ``plus_rollouts`` mean-state rollouts per target (eqs. 16-17)."""

    methods = ("dlmdp_plus",)

    def __init__(self, params: Mapping[str, int], context: EstimatorContext) -> None:
        if context.action is None:
            raise ValueError("DL-MDP+ needs EstimatorContext.action (an ActionEncoding)")
        self.params, self.context = dict(params), context
        self._pf: Any = None
        self._traj: Trajectories | None = None

    def fit(self, trajectories: Trajectories) -> LearnedModelPlus:
        from dbsope.ope.dlmdp_plus import DLMDPPlusConfig, fit_dlmdp_plus

        p = self.params
        cfg = DLMDPPlusConfig(
            action=self.context.action,
            n_steps=p["plus_steps"],
            eval_every=min(p["plus_eval_every"], p["plus_steps"]),
            patience=p["plus_patience"],
            selection_horizon=self.context.horizon,
            gamma=float(trajectories.gamma),
            seed=self.context.seed,
        )
        self._pf, self._traj = fit_dlmdp_plus(trajectories, cfg), trajectories
        return self

    def estimate(self, policies: Sequence[Policy]) -> EstimateResult:
        from dbsope.ope.dlmdp_plus import evaluate_policies_plus

        pf, traj = self._pf, self._traj
        if pf is None or traj is None:
            raise RuntimeError("LearnedModelPlus.estimate called before fit(trajectories)")
        t0 = time.perf_counter()
        est = evaluate_policies_plus(
            pf.model, list(policies), traj, self.params["plus_rollouts"], self.context.horizon, self.context.seed
        )
        b = list(pf.kstep["step"]).index(pf.best_step)
        kstep = {k: v for k, v in pf.kstep.items() if k != "step"}
        history = {
            **pf.fit.history.to_dict(),
            **{f"kstep_{k}": v.tolist() for k, v in kstep.items()},
            "kl_dims": pf.kl_dims.tolist(),
            "decoder_std": pf.decoder_std.tolist(),
        }
        return EstimateResult(
            {"dlmdp_plus": tuple(TargetEstimate(e.value, e.stderr) for e in est)},
            {
                "best_step": int(pf.best_step),
                "steps_run": int(pf.fit.history.step[-1]),
                "fit_s": pf.fit_s,
                "rollout_s": time.perf_counter() - t0,
                "heldout_kstep": {k: float(v[b]) for k, v in kstep.items()},
                "heldout_elbo": float(pf.fit.history.heldout_elbo[b]),
                "active_latent_dims": int((pf.kl_dims[b] > 0.01).sum()),
                "decoder_std": pf.decoder_std[b].tolist(),
                "history": history,
            },
        )
