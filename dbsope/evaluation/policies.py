"""The target policy of ``dbsope evaluate``: resolved from a ``--policy`` spec and checked against the problem.

Specs (``resolve_policy``):

- ``mypkg.mymodule:factory`` — a callable (called with no arguments) returning an object that speaks
  ``dbsope.policy.Policy``, or such an object itself; the working directory is searched last, so a
  ``my_controller.py`` next to the shell works without PYTHONPATH;
- ``checkpoint:PATH[,form=target|behaviour|deterministic]`` — a stored ``rl_checkpoint`` artifact directory of the
  repository's own agents (``data/rl_checkpoint/<key>``; default form "target", the form of Exp. 5.1's targets);
- built-in open-loop policies (``dbsope.agents.open_loop``): frequency ``periodic:HZ`` (one of the 13 allowed
  frequencies) and ``none`` (0 Hz); pattern ``periodic[:HZ][,sigma=S]`` (the evenly spaced pattern of the env's
  ``n_pulses``, i.e. 45 Hz; score noise σ, default 0.1 like the targets — σ = 0 makes the target a point density
  that no logged score vector hits).
"""

from __future__ import annotations

import importlib
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from dbsope.envs.core import FrequencyEnvConfig, PatternEnvConfig
from dbsope.policy import Policy
from dbsope.problems import problem_of

EnvConfigT = PatternEnvConfig | FrequencyEnvConfig
PATTERN_SIGMA = 0.1
"""Score noise of the built-in periodic pattern (the Gaussian smoothing of the pattern targets, mdp.md §5)."""
SPEC_FORMS = "mypkg.module:factory | checkpoint:PATH[,form=target|behaviour|deterministic] | periodic:HZ | none"


class EvaluateInputError(ValueError):
    """A bad input of ``dbsope evaluate``; the message names the parameter (the CLI prints it and exits 2)."""


def resolve_policy(spec: Any, env: EnvConfigT) -> Policy:
    """The Policy a ``--policy`` string names (module docstring), or ``spec`` itself when it is already a Policy."""
    if not isinstance(spec, str):
        if not isinstance(spec, Policy):
            raise EvaluateInputError(
                f"--policy: the policy must speak dbsope.policy.Policy (kind, act, log_prob), got {type(spec).__name__}"
            )
        return spec
    head, _, rest = spec.partition(":")
    opts = _options(rest)
    if head == "checkpoint":
        return _checkpoint(opts.pop("", ""), opts.pop("form", "target"), opts, env)
    if head in ("periodic", "none"):
        return _open_loop(head, opts, env)
    return _imported(head, rest, spec)


def _options(rest: str) -> dict[str, str]:
    """``"PATH,form=target"`` → {"": "PATH", "form": "target"}."""
    out: dict[str, str] = {}
    for i, part in enumerate(p for p in rest.split(",") if p):
        key, sep, value = part.partition("=")
        if sep and i > 0:
            out[key.strip()] = value.strip()
        else:
            out[""] = part
    return out


def _imported(module: str, attr: str, spec: str) -> Policy:
    if not module or not attr:
        raise EvaluateInputError(f"--policy must be one of {SPEC_FORMS}, got {spec!r}")
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise EvaluateInputError(f"--policy {spec!r}: module {module!r} does not import ({e})") from None
    obj: Any = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise EvaluateInputError(f"--policy {spec!r}: {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not isinstance(obj, Policy):
        if not callable(obj):
            raise EvaluateInputError(f"--policy {spec!r} is neither a Policy nor a callable returning one")
        obj = obj()
    if not isinstance(obj, Policy):
        raise EvaluateInputError(
            f"--policy {spec!r} returned {type(obj).__name__}, which does not speak "
            "dbsope.policy.Policy (attributes kind, act, log_prob)"
        )
    return obj


def _checkpoint(path: str, form: str, extra: dict[str, str], env: EnvConfigT) -> Policy:
    """An agent of ``dbsope.agents`` from its ``rl_checkpoint`` artifact directory (sha256 verified on read)."""
    from dbsope import cache
    from dbsope.agents import training as tr
    from dbsope.envs.core import RewardConfig

    if extra:
        raise EvaluateInputError(f"--policy checkpoint: options must be form=..., got {sorted(extra)}")
    d = Path(path)
    if not (d / cache.META_NAME).is_file():
        raise EvaluateInputError(
            f"--policy checkpoint:{path}: no artifact there (expected a directory "
            f"data/{tr.ARTIFACT_KIND}/<key> holding {cache.META_NAME})"
        )
    meta = json.loads((d / cache.META_NAME).read_text())
    if meta.get("kind") != tr.ARTIFACT_KIND:
        raise EvaluateInputError(
            f"--policy checkpoint:{path} is a {meta.get('kind')!r} artifact, not {tr.ARTIFACT_KIND}"
        )
    cfg = meta["config"]
    problem = problem_of(env).name
    if cfg["problem"] != problem:
        raise EvaluateInputError(f"--policy checkpoint:{path} is a {cfg['problem']} controller; --problem is {problem}")
    try:
        art = cache.Cache(d.parent.parent).load_key(tr.ARTIFACT_KIND, d.name)
    except (cache.CacheError, OSError) as e:
        raise EvaluateInputError(f"--policy checkpoint:{path}: unreadable artifact ({type(e).__name__}: {e})") from None
    reward = RewardConfig(**cfg["env"]["reward"])
    agent = tr.new_agent(
        problem, cfg["config_name"], int(cfg["seed"]), tr.state_scale_of(reward), env_gamma=float(cfg["env"]["gamma"])
    )
    agent.load_weights(tr.load_weights(art))
    try:
        pol = agent.policy(form)
    except ValueError as e:
        raise EvaluateInputError(f"--policy checkpoint form: {e}") from None
    pol.name = f"{cfg['config_name']}@{cfg['episode']}"
    return pol  # type: ignore[no-any-return]


def _open_loop(head: str, opts: dict[str, str], env: EnvConfigT) -> Policy:
    from dbsope.agents.open_loop import FixedPattern, NoStimulation, PeriodicFrequency, evenly_spaced_pattern

    hz_text = opts.pop("", None)
    sigma_text = opts.pop("sigma", None)
    if opts:
        raise EvaluateInputError(f"--policy {head}: unknown options {sorted(opts)} (allowed: sigma, pattern only)")
    if isinstance(env, FrequencyEnvConfig):
        if sigma_text is not None:
            raise EvaluateInputError("--policy: sigma applies to the pattern problem only")
        if head == "none":
            return NoStimulation(env.freqs_hz)
        try:
            return PeriodicFrequency(float(hz_text or "nan"), env.freqs_hz)
        except ValueError as e:
            raise EvaluateInputError(f"--policy periodic:HZ: {e}") from None
    pattern_hz = env.n_pulses / (env.window_ms / 1000.0)
    if head == "none":
        raise EvaluateInputError(
            f"--policy none: the pattern problem delivers exactly n_pulses={env.n_pulses} pulses "
            f"per window; use periodic (= {pattern_hz:g} Hz)"
        )
    if hz_text is not None and float(hz_text) != pattern_hz:
        raise EvaluateInputError(
            f"--policy periodic:HZ on the pattern problem must be {pattern_hz:g} (n_pulses="
            f"{env.n_pulses} per {env.window_ms:g}-ms window), got {hz_text}"
        )
    sigma = PATTERN_SIGMA if sigma_text is None else float(sigma_text)
    try:
        return FixedPattern(evenly_spaced_pattern(env.n_pulses, env.n_slots), sigma=sigma)
    except ValueError as e:
        raise EvaluateInputError(f"--policy periodic sigma: {e}") from None


def check_policy(policy: Policy, env: EnvConfigT, states: np.ndarray, actions: np.ndarray) -> None:
    """``policy`` acts on ``states`` (B, 2, l) with actions of the problem's shape and finite log-probabilities,
    and ``log_prob`` of logged ``actions`` has shape (B,) with no nan / +inf; else an ``EvaluateInputError``."""
    problem = problem_of(env)
    kind = problem.kind
    if getattr(policy, "kind", None) != kind:
        raise EvaluateInputError(
            f"--policy: policy.kind must be {kind!r} for the "
            f"{problem.name} problem, got "
            f"{getattr(policy, 'kind', None)!r}"
        )
    B = len(states)
    try:
        a, lp = policy.act(states, np.random.default_rng(0))
        logged = np.asarray(policy.log_prob(states, actions))
    except Exception as e:  # a user's policy may fail in any way; name it
        raise EvaluateInputError(
            f"--policy: the policy failed on a batch of {B} logged states of shape "
            f"{states.shape[1:]}: "
            f"{type(e).__name__}: {e}"
        ) from None
    a, lp = np.asarray(a), np.asarray(lp)
    if kind == "discrete":
        n = len(env.freqs_hz)  # type: ignore[union-attr]
        if a.shape != (B,) or not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() >= n:
            raise EvaluateInputError(
                f"--policy: actions must be integer frequency indices of shape (B={B},) in "
                f"[0, {n}), "
                f"got shape {a.shape}, dtype {a.dtype}"
            )
    else:
        D = env.n_slots  # type: ignore[union-attr]
        if a.shape != (B, D):
            raise EvaluateInputError(
                f"--policy: actions must be score vectors of shape (B={B}, n_slots={D}), got {a.shape}"
            )
    if lp.shape != (B,) or not np.all(np.isfinite(lp)):
        raise EvaluateInputError(
            f"--policy: policy.act must return finite log-probabilities of shape (B={B},), got {lp.shape}"
        )
    if logged.shape != (B,) or np.isnan(logged).any() or (logged == np.inf).any():
        raise EvaluateInputError(
            f"--policy: policy.log_prob of logged actions must have shape (B={B},), finite "
            "or -inf, "
            f"got shape {logged.shape}"
        )


def describe(policy: Policy) -> str:
    """The policy's ``name``, else its repr, else (a default object repr) its module-qualified class."""
    name = getattr(policy, "name", None)
    if name:
        return str(name)
    cls = type(policy)
    return f"{cls.__module__}.{cls.__qualname__}" if cls.__repr__ is object.__repr__ else repr(policy)
