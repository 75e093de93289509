"""The problem, the logged data and the support check of ``dbsope evaluate``.

``Setup`` fixes everything Experiment 5.1 fixes for a problem at a profile (``ope_benchmark.benchmark_config``):
the behaviour environment, T_gt (the model rollouts' and the ground truth's horizon, mdp.md §6), the estimator
settings and the seeds. Data (``load_data``):

- ``PROFILE:N`` (``paper:12000``): the stored behaviour data of that profile's Exp. 5.1 with N tuples, i.e. the
  first k = N / (4·T) episodes of each of the 4 behaviours of one repetition (``first_k_per_policy``), exactly the
  data of the stored estimates at that size;
- ``PATH.npz``: the user's own log in the ``dbsope.data.Trajectories`` schema (``Trajectories.save`` writes it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dbsope.data import Trajectories
from dbsope.envs.core import PatternEnvConfig
from dbsope.evaluation.policies import EnvConfigT, EvaluateInputError
from dbsope.policy import Policy
from dbsope.problems import PROBLEM_NAMES, problem_of

PROBLEMS: tuple[str, ...] = PROBLEM_NAMES


@dataclass(frozen=True)
class Setup:
    """Problem ``problem`` as Exp. 5.1 runs it at ``profile`` (see the module docstring)."""

    problem: str
    profile: str
    benchmark: Any
    """The ``OPEBenchmarkConfig``."""
    env: EnvConfigT
    """The behaviour environment, ξ_β resolved."""
    horizon: int
    """T_gt."""
    data_dir: str


def make_setup(problem: str, profile: str, data_dir: str | Path | None) -> Setup:
    from dbsope import paths
    from dbsope.experiments import ope_benchmark as ob

    if problem not in PROBLEMS:
        raise EvaluateInputError(f"--problem must be one of {list(PROBLEMS)}, got {problem!r}")
    if profile not in ob.PROFILES:
        raise EvaluateInputError(f"--profile must be one of {sorted(ob.PROFILES)}, got {profile!r}")
    root = str(paths.data_dir(data_dir))
    cfg = ob.benchmark_config(problem, profile)
    return Setup(problem, profile, cfg, ob.behaviour_env(cfg, root), ob.gt_steps(cfg), root)


def load_data(spec: Any, setup: Setup, repetition: int = 0) -> tuple[Trajectories, dict[str, Any]]:
    """(data, description) of a ``--data`` spec (module docstring) or a Trajectories object, checked against the
    problem (``check_data``)."""
    if isinstance(spec, Trajectories):
        traj, info = spec, {"source": "Trajectories object"}
    elif isinstance(spec, (str, Path)) and ":" in str(spec) and str(spec).split(":", 1)[0] in ("paper", "smoke"):
        traj, info = _stored(str(spec), setup, repetition)
    elif isinstance(spec, (str, Path)):
        path = Path(spec)
        if path.suffix != ".npz" or not path.is_file():
            raise EvaluateInputError(
                f"--data must be paper:N, smoke:N or an existing PATH.npz (Trajectories.save), got {str(spec)!r}"
            )
        try:
            traj = Trajectories.load(path)
        except (OSError, ValueError, KeyError) as e:
            raise EvaluateInputError(
                f"--data {path}: not a readable Trajectories file ({type(e).__name__}: {e})"
            ) from None
        info = {"source": str(path)}
    else:
        raise EvaluateInputError(f"data must be paper:N, a PATH.npz or a Trajectories, got {type(spec).__name__}")
    check_data(traj, setup)
    info.update(
        n_episodes=traj.n_episodes, horizon=traj.horizon, n_tuples=traj.n_transitions, gamma=traj.gamma, kind=traj.kind
    )
    return traj, info


def _stored(spec: str, setup: Setup, repetition: int) -> tuple[Trajectories, dict[str, Any]]:
    from dbsope import cache
    from dbsope.experiments import ope_benchmark as ob
    from dbsope.experiments import ope_targets as tg

    profile, _, n_text = spec.partition(":")
    cfg = setup.benchmark
    if profile != setup.profile:
        raise EvaluateInputError(f"--data {spec} is {profile}-profile data; pass --profile {profile}")
    per = len(tg.tr.config_names(setup.problem)) * cfg.behaviour_horizon
    sizes = [k * per for k in cfg.data_sizes]
    if not n_text.isdigit() or int(n_text) % per or not 1 <= int(n_text) // per <= cfg.n_behaviour_episodes:
        raise EvaluateInputError(
            f"--data {profile}:N needs N = 4 behaviours x k episodes x {cfg.behaviour_horizon} "
            f"steps with 1 <= k <= {cfg.n_behaviour_episodes} (the stored sizes: {sizes}), "
            f"got {n_text!r}"
        )
    if not 0 <= repetition < cfg.n_repetitions:
        raise EvaluateInputError(f"--repetition must be in [0, {cfg.n_repetitions}), got {repetition}")
    k = int(n_text) // per
    store = cache.Cache(setup.data_dir)
    _, behaviours = ob.policy_specs(cfg, setup.data_dir)
    tasks = [t for t in ob.behaviour_data_tasks(cfg, behaviours, setup.data_dir) if t.repetition == repetition]
    version = tg.simulation_code_version(tasks[0].env)
    keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, version) for t in tasks]
    try:
        parts = [tg.load_behaviour_data(store.load_key(tg.BEHAVIOUR_DATA_KIND, key)) for key in keys]
    except (cache.CacheMiss, FileNotFoundError) as e:
        raise EvaluateInputError(
            f"--data {spec}: the {profile}-profile behaviour data of repetition {repetition} "
            f"is not stored in {setup.data_dir} ({e}); run python -m "
            f"dbsope.experiments.ope_benchmark --problem {setup.problem} --profile {profile}"
        ) from None
    traj = Trajectories.concatenate(parts).first_k_per_policy(k)
    return traj, {
        "source": spec,
        "repetition": repetition,
        "episodes_per_behaviour": k,
        "behaviour_keys": keys,
        "behaviours": [b.name for b in behaviours],
    }


def check_data(traj: Trajectories, setup: Setup) -> None:
    """The data is of ``setup``'s problem (action kind, action and state shapes, γ) and logs finite behaviour
    log-probabilities; else an ``EvaluateInputError`` naming ``--data``."""
    env = setup.env
    problem = problem_of(env)
    pattern = isinstance(env, PatternEnvConfig)
    kind = problem.kind
    if traj.kind != kind:
        other = next(p for p in PROBLEM_NAMES if p != problem.name)
        raise EvaluateInputError(
            f"--data holds {traj.kind!r} actions, data of the {other} problem; --problem "
            f"{setup.problem} needs {kind!r} actions"
        )
    if traj.state_shape[:1] != (2,) or len(traj.state_shape) != 2:
        raise EvaluateInputError(
            f"--data states must have shape (n, T, 2, l) (EI and beta, paper eq. 1), got {traj.states.shape}"
        )
    n_slots = getattr(env, "n_slots", None)
    if pattern and traj.actions.shape[2] != n_slots:
        raise EvaluateInputError(
            f"--data score actions must have n_slots={n_slots} columns, got {traj.actions.shape[2]}"
        )
    if not pattern:
        n = len(env.freqs_hz)  # type: ignore[union-attr]
        if traj.actions.min() < 0 or traj.actions.max() >= n:
            raise EvaluateInputError(
                f"--data frequency actions must be indices in [0, {n}), got "
                f"[{traj.actions.min()}, {traj.actions.max()}]"
            )
    if not np.isclose(traj.gamma, env.gamma):
        raise EvaluateInputError(f"--data has gamma={traj.gamma}, the {setup.problem} MDP's is {env.gamma}")
    blp = np.asarray(traj.behavior_logp, dtype=np.float64)
    if not np.isfinite(blp).all():
        bad = int((~np.isfinite(blp)).sum())
        raise EvaluateInputError(
            f"--data behavior_logp (log mu(u_t|s_t), logged at collection time) must be finite "
            f"for every logged step; {bad} of {blp.size} are missing (nan) or -inf"
        )


def support(traj: Trajectories, policy: Policy, setup: Setup, target_logp: np.ndarray) -> dict[str, Any]:
    """Where the target acts outside what the behaviour data covers (importance sampling is then biased):

    - frequency: the actions the target gives probability > 0 (``probs`` if it has it, else 16 samples per
      logged state) that no logged step took: their propensity under the behaviour is 0 as far as the data
      shows; ``target_mass_unlogged`` is the target's mean probability of them over the logged states;
    - pattern: the behaviour's Gaussian score noise gives every score vector a positive density (full support),
      so there is no such gap; a target with zero density at every logged action (σ = 0) leaves IS undefined.

    ``zero_weight_share``: logged steps where π(u_t|s_t) = 0 (their episodes' weights vanish from there on)."""
    zero = float(np.mean(np.isneginf(target_logp)))
    out: dict[str, Any] = {"zero_weight_share": zero, "warning": None}
    if traj.kind == "scores":
        out["note"] = "full support: the behaviour's Gaussian score noise gives every score vector positive density"
        if zero == 1.0:
            out["warning"] = (
                "the target has zero density at every logged score vector (a point density, e.g. "
                "sigma=0): importance weights are all 0, IS estimates are undefined (reported as 0)"
            )
        return out
    states = traj.states.reshape((-1,) + traj.state_shape)
    n_actions = len(setup.env.freqs_hz)  # type: ignore[union-attr]
    if hasattr(policy, "probs"):
        p = np.asarray(policy.probs(states), dtype=np.float64)
    else:
        rng = np.random.default_rng(0)
        draws = np.concatenate([policy.act(states, rng)[0] for _ in range(16)])
        p = np.bincount(draws.astype(np.int64), minlength=n_actions)[None, :] / len(draws)
    logged = np.bincount(traj.actions.ravel(), minlength=n_actions) > 0
    used = p.max(axis=0) > 0
    unlogged = np.flatnonzero(used & ~logged)
    freqs = [float(setup.env.freqs_hz[i]) for i in unlogged]  # type: ignore[union-attr]
    mass = float(p[:, ~logged].sum(axis=1).mean()) if unlogged.size else 0.0
    out.update(unlogged_actions_hz=freqs, target_mass_unlogged=mass)
    if unlogged.size:
        out["warning"] = (
            f"the target takes {freqs} Hz, which the behaviour data never took (zero behaviour "
            f"propensity as far as the data shows); {mass:.1%} of the target's probability is there, "
            "and importance sampling cannot see it"
        )
    return out
