"""Run profiles and typed, validated experiment configs (architecture.md §Profiles).

A figure or experiment declares a frozen dataclass of its parameters and, per profile, the values that differ
between profiles. ``resolve`` builds the config for one profile with optional per-field overrides, checking every
name and type, so a mistyped notebook parameter fails loudly instead of being ignored::

    from dataclasses import dataclass
    from dbsope.config import resolve, to_dict, config_hash

    @dataclass(frozen=True)
    class Fig02Config:
        duration_ms: float
        n_brains: int
        seed: int = 0

    PROFILES = {"smoke": {"duration_ms": 300.0, "n_brains": 1}, "paper": {"duration_ms": 1000.0, "n_brains": 3}}
    cfg = resolve(Fig02Config, PROFILES, profile="smoke", overrides={"seed": 3, "n_brains": None})
    # Fig02Config(duration_ms=300.0, n_brains=1, seed=3) -- an override of None means "from the profile"
    to_dict(cfg)                # {'duration_ms': 300.0, 'n_brains': 1, 'seed': 3} (sorted keys)
    config_hash(cfg, "0.1.0")   # sha256 hex of the canonical JSON of (kind, config, code version)

Profiles: ``smoke`` (CI sizes, each notebook in about a minute on 2 cores) and ``paper`` (the paper's sizes).

Field types understood: ``bool``, ``int``, ``float``, ``str``, ``Literal[...]``, ``X | None``, unions,
``tuple[X, ...]``, ``tuple[X, Y]`` and nested frozen dataclasses (given as a mapping). Coercions are the safe
ones only: an ``int`` (not a ``bool``) is accepted for a ``float`` field, numpy scalars become Python scalars, a
list becomes a tuple and a mapping becomes the nested dataclass. Everything else is an error:

- ``ValueError``: unknown profile, unknown or missing field name, a value outside a ``Literal``;
- ``TypeError``: a value of the wrong type (``"3"`` or ``True`` for an ``int``), or a non-dataclass ``cls``.

Each message names the parameter and the allowed names, values or type.

Runtime switch: ``DBSOPE_QUIET=1`` silences progress bars (``progress``) -- ``make test`` sets it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import types
import typing
from collections.abc import Iterable, Iterator, Mapping
from typing import Any, Literal, TypeVar, Union

import numpy as np

PROFILE_NAMES: tuple[str, ...] = ("smoke", "paper")
"""The run profiles every figure and experiment declares (a subset of them)."""

KEY_NEUTRAL: Mapping[str, bool] = types.MappingProxyType({"key_neutral": True})
"""Field metadata (``dataclasses.field(default=..., metadata=KEY_NEUTRAL)``) for a field added to a config after
artifacts were stored under it: while the field holds its default it is left out of ``canonical`` (and so of
``to_dict`` and ``config_hash``), so those artifacts keep their keys; ``from_dict`` restores the default."""

Profiles = Mapping[str, Mapping[str, Any]]
T = TypeVar("T")


def resolve(cls: type[T], profiles: Profiles, profile: str = "smoke", overrides: Mapping[str, Any] | None = None) -> T:
    """The ``cls`` config for ``profile``: defaults, then ``profiles[profile]``, then non-``None`` ``overrides``."""
    _require_dataclass(cls)
    if not isinstance(profile, str) or profile not in PROFILE_NAMES:
        raise ValueError(f"profile must be one of {list(PROFILE_NAMES)}, got {profile!r}")
    unknown_profiles = sorted(set(profiles) - set(PROFILE_NAMES))
    if unknown_profiles:
        raise ValueError(f"{cls.__name__} profiles {unknown_profiles} are not known; allowed: {list(PROFILE_NAMES)}")
    if profile not in profiles:
        raise ValueError(f"{cls.__name__} declares no profile {profile!r}; it declares {sorted(profiles)}")
    _check_names(cls, profiles[profile], f"profile {profile!r}")
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    _check_names(cls, given, "overrides")
    return from_dict(cls, {**profiles[profile], **given})


def from_dict(cls: type[T], values: Mapping[str, Any]) -> T:
    """Build and type-check ``cls(**values)`` (the inverse of ``to_dict``); missing fields take their defaults."""
    _require_dataclass(cls)
    _check_names(cls, values, "values")
    hints = typing.get_type_hints(cls)
    missing = [f.name for f in _init_fields(cls) if f.name not in values and _has_no_default(f)]
    if missing:
        raise ValueError(f"{cls.__name__} needs a value for {missing} (no default and none given)")
    checked = {name: _coerce(value, hints[name], f"{cls.__name__}.{name}") for name, value in values.items()}
    return cls(**checked)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Canonical JSON-able dict of a config dataclass (or mapping): sorted keys, nested dicts, tuples as lists."""
    out = canonical(cfg)
    if not isinstance(out, dict):
        raise TypeError(f"to_dict expects a dataclass instance or a mapping, got {type(cfg).__name__}")
    return out


def canonical(obj: Any) -> Any:
    """``obj`` as plain JSON types (dict with str keys, list, str, int, float, bool, None); raises on anything else."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        kept = [f.name for f in dataclasses.fields(obj) if not _neutral_default(obj, f)]
        return {name: canonical(getattr(obj, name)) for name in sorted(kept)}
    if isinstance(obj, Mapping):
        bad = [k for k in obj if not isinstance(k, str)]
        if bad:
            raise TypeError(f"config mapping keys must be str, got {bad!r}")
        return {k: canonical(obj[k]) for k in sorted(obj)}
    if isinstance(obj, (list, tuple)):
        return [canonical(v) for v in obj]
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, np.generic):
        return canonical(obj.item())
    if isinstance(obj, (int, float)):
        return obj
    raise TypeError(
        f"cannot put a {type(obj).__name__} into a config (allowed: dataclass, mapping, list, tuple, "
        "str, int, float, bool, None)"
    )


def canonical_json(obj: Any) -> str:
    """Compact JSON of ``canonical(obj)`` with sorted keys: equal configs give equal strings."""
    return json.dumps(canonical(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=True)


def config_hash(cfg: Any, code_version: str, kind: str = "") -> str:
    """sha256 hex of the canonical JSON of ``{"kind", "config", "code_version"}`` -- the artifact cache key.

    A dataclass and its ``to_dict`` give the same hash, so a key can be recomputed from a stored config dict.
    """
    if not isinstance(code_version, str) or not isinstance(kind, str):
        raise TypeError(f"code_version and kind must be str, got {type(code_version).__name__}, {type(kind).__name__}")
    payload = canonical_json({"kind": kind, "config": to_dict(cfg), "code_version": code_version})
    return hashlib.sha256(payload.encode("ascii")).hexdigest()


def quiet() -> bool:
    """True when ``DBSOPE_QUIET`` is set to anything but ``""``/``0``/``false``/``no`` (CI, ``make test``)."""
    return os.environ.get("DBSOPE_QUIET", "").strip().lower() not in ("", "0", "false", "no")


def progress(iterable: Iterable[T] | None = None, **tqdm_kwargs: Any) -> Any:
    """``tqdm(iterable, **tqdm_kwargs)``, disabled when ``quiet()``; use it for long loops (simulated seconds, ...)."""
    from tqdm.auto import tqdm

    tqdm_kwargs.setdefault("disable", quiet())
    return tqdm(iterable, **tqdm_kwargs)


# ---------------------------------------------------------------------------------------------------- internals
def _require_dataclass(cls: Any) -> None:
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"expected a dataclass type, got {cls!r}")


def _neutral_default(obj: Any, f: dataclasses.Field[Any]) -> bool:
    if not f.metadata.get("key_neutral") or f.default is dataclasses.MISSING:
        return False
    return bool(getattr(obj, f.name) == f.default)


def _init_fields(cls: type) -> list[dataclasses.Field[Any]]:
    return [f for f in dataclasses.fields(cls) if f.init]


def _has_no_default(f: dataclasses.Field[Any]) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _check_names(cls: type, values: Mapping[str, Any], source: str) -> None:
    if not isinstance(values, Mapping):
        raise TypeError(
            f"{cls.__name__} {source} must be a mapping of field names to values, got {type(values).__name__}"
        )
    allowed = [f.name for f in _init_fields(cls)]
    unknown = [k for k in values if k not in allowed]
    if unknown:
        raise ValueError(
            f"{cls.__name__} has no parameter {', '.join(map(repr, unknown))} (in {source}); allowed: {allowed}"
        )


def _type_name(tp: Any) -> str:
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """``value`` checked against annotation ``tp`` (and safely converted); ``where`` names it in errors."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return canonical(value) if not dataclasses.is_dataclass(value) else value
    if tp is type(None):
        if value is None:
            return None
        raise TypeError(f"{where} must be None, got {type(value).__name__} {value!r}")
    if origin is Literal:
        allowed = typing.get_args(tp)
        if isinstance(value, np.generic):
            value = value.item()
        if any(value == a and type(value) is type(a) for a in allowed):
            return value
        raise ValueError(f"{where} must be one of {list(allowed)}, got {value!r}")
    if origin is Union or origin is types.UnionType:
        errors: list[Exception] = []
        for member in typing.get_args(tp):
            try:
                return _coerce(value, member, where)
            except (TypeError, ValueError) as e:
                errors.append(e)
        value_errors = [e for e in errors if isinstance(e, ValueError)]
        if value_errors:
            raise value_errors[0]
        raise TypeError(f"{where} must be {_type_name(tp)}, got {type(value).__name__} {value!r}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (tuple, list)):
            raise TypeError(f"{where} must be {_type_name(tp)} (a tuple or list), got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise TypeError(f"{where} must be {_type_name(tp)} ({len(args)} items), got {len(value)} items {value!r}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, Mapping):
            return from_dict(tp, value)
        raise TypeError(f"{where} must be a {tp.__name__} or a mapping of its fields, got {type(value).__name__}")
    if tp is bool:
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        raise TypeError(f"{where} must be bool, got {type(value).__name__} {value!r}")
    if tp is int:
        if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
            return int(value)
        raise TypeError(f"{where} must be int, got {type(value).__name__} {value!r}")
    if tp is float:
        if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)):
            return float(value)
        raise TypeError(f"{where} must be float, got {type(value).__name__} {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise TypeError(f"{where} must be str, got {type(value).__name__} {value!r}")
    raise TypeError(
        f"{where} has an annotation dbsope.config does not check: {_type_name(tp)} (use bool, int, float, "
        "str, Literal, X | None, tuple[...] or a nested dataclass)"
    )


@contextlib.contextmanager
def environ(values: Mapping[str, str]) -> Iterator[None]:
    """Set environment variables (for this process and the processes it starts) and restore them afterwards."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
