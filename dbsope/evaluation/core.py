"""``dbsope.evaluate``: every registered off-policy estimator on one target policy, with bootstrap intervals,
diagnostics and, on request, the simulated truth (paper §5.1; ope.md §2-6).

The estimators are those of ``dbsope.ope.registry`` (a newly registered family is picked up as it is), built as
Experiment 5.1 builds them (``ope_estimates.estimator``: the profile's ``EstimatorSettings``, rollouts and T_gt of
``ope_benchmark``), so on the stored paper data with the stored seed the numbers are those of the stored
``ope_estimates`` artifacts for target 0 (DEIS and FQE fit target k of Exp. 5.1 with seed + k; here the one target
is k = 0).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dbsope.data import Trajectories
from dbsope.evaluation import intervals
from dbsope.evaluation.policies import EvaluateInputError, check_policy, describe, resolve_policy
from dbsope.evaluation.sources import Setup, load_data, make_setup, support
from dbsope.policy import Policy

COLUMNS: tuple[str, ...] = (
    "method",
    "family",
    "label",
    "estimate",
    "stderr",
    "ci_low",
    "ci_high",
    "ci_method",
    "ess",
    "top1pct_weight_share",
    "heldout_fit",
    "support_warning",
    "fit_s",
    "ci_s",
    "diagnostics",
)
"""The documented columns (``docs/evaluate.md``); with ground truth also ``truth_mean``, ``truth_se``,
``error`` (estimate − truth_mean) and ``abs_error``."""
TRUTH_COLUMNS: tuple[str, ...] = ("truth_mean", "truth_se", "error", "abs_error")
DEFAULT_BOOTSTRAP = 2000
_BOOT = 61
"""Seed stream of the bootstrap: family i of the registry resamples with SeedSequence(seed, (61, i)), whichever
families run."""


@dataclass(frozen=True)
class Selection:
    """One registry family and the methods of it to report."""

    family: str
    methods: tuple[str, ...]


def select_estimators(names: str | Sequence[str] = "all") -> list[Selection]:
    """``"all"`` or method / family names (a method name wins where a name is both, e.g. ``fqe``), in registry
    order; an ``EvaluateInputError`` lists the allowed names."""
    from dbsope.ope import registry

    wanted = [n.strip() for n in (names.split(",") if isinstance(names, str) else names) if n.strip()]
    methods = {m.name: f.name for f in registry.FAMILIES for m in f.methods}
    families = {f.name: f.method_names for f in registry.FAMILIES}
    if wanted in ([], ["all"]):
        return [Selection(f.name, f.method_names) for f in registry.FAMILIES]
    chosen: dict[str, set[str]] = {}
    for n in wanted:
        if n in methods:
            chosen.setdefault(methods[n], set()).add(n)
        elif n in families:
            chosen.setdefault(n, set()).update(families[n])
        else:
            allowed = ["all", *methods, *(f for f in families if f not in methods)]
            raise EvaluateInputError(f"--estimators: unknown estimator {n!r}; allowed: {', '.join(allowed)}")
    return [
        Selection(f.name, tuple(m for m in f.method_names if m in chosen[f.name]))
        for f in registry.FAMILIES
        if f.name in chosen
    ]


def evaluate(
    policy: Policy | str,
    problem: str = "frequency",
    data: Any = "paper:12000",
    *,
    estimators: str | Sequence[str] = "all",
    ground_truth: int | None = None,
    ci: float = 0.95,
    n_bootstrap: int = DEFAULT_BOOTSTRAP,
    refit_bootstrap: int = 0,
    seed: int | None = None,
    profile: str = "paper",
    repetition: int = 0,
    data_dir: str | Path | None = None,
) -> Any:
    """One row per estimator method (``COLUMNS``; ``TRUTH_COLUMNS`` too with ``ground_truth``) as a pandas
    DataFrame; ``df.attrs`` holds the run's description (problem, policy, data, support, seed, ground truth).

    ``policy``: a Policy or a ``--policy`` spec (``dbsope.evaluation.policies``); ``data``: ``paper:N``, a
    ``PATH.npz`` or a Trajectories (``dbsope.evaluation.sources``); ``ci``: the interval's level; ``n_bootstrap``
    resamples of the weight families' interval (0: none); ``refit_bootstrap`` B > 0 also refits every other family
    B times for its interval (B fits: minutes on paper data); ``seed``: the estimators' seed (default: Exp. 5.1's
    seed of ``repetition``, ``ope_benchmark.estimator_seed``); ``ground_truth``: N simulated episodes of the policy,
    truncated at T_gt, on Exp. 5.1's ground-truth brains (common random numbers with the stored truths)."""
    import pandas as pd

    if not 0.0 < ci < 1.0:
        raise EvaluateInputError(f"--ci must be in (0, 1), got {ci}")
    for name, v in (("n_bootstrap", n_bootstrap), ("refit_bootstrap", refit_bootstrap)):
        if not isinstance(v, int) or v < 0 or v == 1:
            raise EvaluateInputError(f"{name} must be 0 or an int >= 2, got {v!r}")
    if ground_truth is not None and (not isinstance(ground_truth, int) or ground_truth < 2):
        raise EvaluateInputError(
            f"--ground-truth must be an int >= 2 (episodes, for a standard error), got {ground_truth!r}"
        )
    selection = select_estimators(estimators)
    setup = make_setup(problem, profile, data_dir)
    traj, data_info = load_data(data, setup, repetition)
    pi = resolve_policy(policy, setup.env)
    flat = traj.states.reshape((-1,) + traj.state_shape)
    rows_b = min(len(flat), 64)
    flat_actions = traj.actions.reshape((-1,) + traj.actions.shape[2:])
    check_policy(pi, setup.env, flat[:rows_b], flat_actions[:rows_b])
    if seed is None:
        from dbsope.experiments.ope_benchmark import estimator_seed

        seed = estimator_seed(setup.benchmark, repetition)
    from dbsope.ope.importance import target_logp

    lp = target_logp(traj, pi)
    sup = support(traj, pi, setup, lp)
    wdiag = intervals.weight_diagnostics(traj.behavior_logp, lp)
    from dbsope.ope import registry

    order = [f.name for f in registry.FAMILIES]
    rows: list[dict[str, Any]] = []
    for sel in selection:
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_BOOT, order.index(sel.family))))
        rows += _family_rows(sel, setup, traj, pi, lp, seed, ci, n_bootstrap, refit_bootstrap, rng, wdiag, sup)
    df = pd.DataFrame(rows, columns=list(COLUMNS))
    truth = None
    if ground_truth is not None:
        truth = simulate_truth(pi, setup, ground_truth)
        df["truth_mean"], df["truth_se"] = truth["mean"], truth["se"]
        df["error"] = df["estimate"] - truth["mean"]
        df["abs_error"] = df["error"].abs()
    df.attrs.update(
        problem=setup.problem,
        profile=profile,
        policy=describe(pi),
        data=data_info,
        seed=int(seed),
        ci=ci,
        n_bootstrap=n_bootstrap,
        refit_bootstrap=refit_bootstrap,
        horizon_T_gt=setup.horizon,
        support=sup,
        weight_diagnostics=wdiag,
        ground_truth=truth,
        units="raw discounted returns sum_t gamma^t r_t, never per-step normalised",
    )
    return df


def _family_rows(
    sel: Selection,
    setup: Setup,
    traj: Trajectories,
    pi: Policy,
    lp: np.ndarray,
    seed: int,
    ci: float,
    n_bootstrap: int,
    refit_b: int,
    rng: np.random.Generator,
    wdiag: dict[str, float],
    sup: dict[str, Any],
) -> list[dict[str, Any]]:
    from dbsope.ope import registry

    fam = registry.family(sel.family)
    t0 = time.perf_counter()
    est = _estimator(sel.family, setup, seed).fit(traj)
    res = est.estimate([pi])
    fit_s = time.perf_counter() - t0
    heldout = heldout_fit(est)
    weight = sel.family in intervals.WEIGHT_FAMILIES
    t1 = time.perf_counter()
    boot: dict[str, np.ndarray] = {}
    if weight and n_bootstrap:
        boot = intervals.weight_bootstrap(
            lambda d, p: _values(sel.family, setup, seed, d, p),
            traj,
            lp,
            intervals.resample_indices(traj.n_episodes, n_bootstrap, rng),
        )
        ci_method = f"bootstrap over episodes (weights resampled), B={n_bootstrap}"
    elif not weight and refit_b:
        boot = intervals.refit_bootstrap(
            lambda d, s: _values(sel.family, setup, s, d, pi),
            traj,
            seed,
            intervals.resample_indices(traj.n_episodes, refit_b, rng),
        )
        ci_method = f"refit bootstrap over episodes, B={refit_b}"
    else:
        ci_method = (
            "none (bootstrap off: n_bootstrap=0)"
            if weight
            else "none (too costly: one fit per resample; pass --refit-ci B)"
        )
    ci_s = time.perf_counter() - t1
    labels = {m.name: m.label for m in fam.methods}
    rows = []
    for m in sel.methods:
        e = res.estimates[m][0]
        lo, hi = intervals.percentile_interval(boot[m], ci) if m in boot else (math.nan, math.nan)
        diag = {k: _plain(v) for k, v in {**res.diagnostics, **e.diagnostics}.items()}
        if heldout is not None:
            diag["heldout_fit_name"] = heldout[0]
        if m in boot:
            diag["bootstrap_se"] = float(np.std(boot[m], ddof=1))
        rows.append(
            {
                "method": m,
                "family": sel.family,
                "label": labels[m],
                "estimate": float(e.value),
                "stderr": math.nan if e.stderr is None else float(e.stderr),
                "ci_low": lo,
                "ci_high": hi,
                "ci_method": ci_method,
                "ess": wdiag["ess"] if weight else math.nan,
                "top1pct_weight_share": wdiag["top1pct_weight_share"] if weight else math.nan,
                "heldout_fit": math.nan if heldout is None else heldout[1],
                "support_warning": sup["warning"] if weight else None,
                "fit_s": fit_s,
                "ci_s": ci_s,
                "diagnostics": diag,
            }
        )
    return rows


def _estimator(family: str, setup: Setup, seed: int) -> Any:
    from dbsope.experiments import ope_estimates as oe

    params = setup.benchmark.estimators.family_params(family)
    return oe.estimator(family, params, setup.env, setup.horizon, seed)


def _values(family: str, setup: Setup, seed: int, traj: Trajectories, pi: Any) -> dict[str, float]:
    res = _estimator(family, setup, seed).fit(traj).estimate([pi])
    return {m: float(v[0].value) for m, v in res.estimates.items()}


def heldout_fit(est: Any) -> tuple[str, float] | None:
    """A learned model's held-out fit: the held-out ELBO (eq. 21, per transition) of the selected checkpoint, for
    the estimators that keep a ``dlmdp.FitResult``; None for the others."""
    fit = getattr(est, "_fit", None)
    hist = getattr(fit, "history", None)
    if hist is None or not hasattr(hist, "heldout_elbo"):
        return None
    at = np.flatnonzero(np.asarray(hist.step) == int(fit.best_step))
    i = int(at[0]) if at.size else int(np.argmax(hist.heldout_objective))
    return "heldout_elbo_per_transition", float(hist.heldout_elbo[i])


def simulate_truth(policy: Policy, setup: Setup, n_episodes: int, batch_size: int = 8) -> dict[str, Any]:
    """J(π) (eq. 6) from ``n_episodes`` simulated episodes truncated at T_gt (mdp.md §6), on Exp. 5.1's
    ground-truth brains; a progress bar counts simulated brain-seconds."""
    import dataclasses

    from dbsope.config import progress
    from dbsope.envs.core import make_env
    from dbsope.envs.rollout import rollout
    from dbsope.experiments import ope_targets as tg
    from dbsope.experiments.ope_benchmark import GT_STREAM

    env_cfg = dataclasses.replace(setup.env, horizon=setup.horizon)
    env = make_env(env_cfg)
    seed = tg.stage_seed(setup.benchmark.seed, GT_STREAM)
    per_episode = tg.brain_seconds(env_cfg, 1, setup.horizon)
    t0 = time.perf_counter()
    parts = []
    with progress(total=per_episode * n_episodes, desc="ground truth", unit="brain-s") as bar:
        for lo in range(0, n_episodes, batch_size):
            n = min(batch_size, n_episodes - lo)
            parts.append(
                rollout(
                    env, policy, n, seed=seed, batch_size=batch_size, n_steps=setup.horizon, first_episode=lo
                ).episode_returns()
            )
            bar.update(per_episode * n)
    returns = np.concatenate(parts)
    return {
        "mean": float(returns.mean()),
        "se": float(returns.std(ddof=1) / math.sqrt(len(returns))),
        "n_episodes": n_episodes,
        "T_gt": setup.horizon,
        "tail_bound": tg.tail_bound(env_cfg, setup.horizon),
        "simulator": env_cfg.simulator,
        "brain_seconds": per_episode * n_episodes,
        "wall_s": time.perf_counter() - t0,
        "returns": returns.tolist(),
    }


def _plain(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v
