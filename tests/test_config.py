"""dbsope.config: profiles, overrides, canonical dicts, hashes and every error path."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pytest

from dbsope.config import (
    KEY_NEUTRAL,
    PROFILE_NAMES,
    canonical_json,
    config_hash,
    from_dict,
    progress,
    quiet,
    resolve,
    to_dict,
)


@dataclass(frozen=True)
class Inner:
    width_ms: float = 10.0
    k: int = 2


@dataclass(frozen=True)
class Fig02Config:
    duration_ms: float
    n_brains: int
    seed: int = 0
    mode: Literal["pattern", "frequency"] = "pattern"
    freqs_hz: tuple[float, ...] = (15.0, 30.0)
    pair: tuple[int, str] = (1, "a")
    limit: int | None = None
    verbose: bool = False
    inner: Inner = Inner()


PROFILES = {"smoke": {"duration_ms": 300.0, "n_brains": 1}, "paper": {"duration_ms": 1000.0, "n_brains": 3}}


def test_profiles_and_defaults() -> None:
    assert PROFILE_NAMES == ("smoke", "paper")
    smoke = resolve(Fig02Config, PROFILES, "smoke")
    paper = resolve(Fig02Config, PROFILES, profile="paper")
    assert (smoke.duration_ms, smoke.n_brains, smoke.seed) == (300.0, 1, 0)
    assert (paper.duration_ms, paper.n_brains) == (1000.0, 3)
    assert resolve(Fig02Config, PROFILES) == smoke


def test_overrides_win_and_none_means_from_profile() -> None:
    cfg = resolve(Fig02Config, PROFILES, "paper", overrides={"seed": 3, "n_brains": None, "duration_ms": 50})
    assert cfg.seed == 3 and cfg.n_brains == 3
    assert cfg.duration_ms == 50.0 and isinstance(cfg.duration_ms, float)  # int accepted for float, stored as float


def test_safe_coercions() -> None:
    cfg = resolve(
        Fig02Config,
        PROFILES,
        "smoke",
        overrides={
            "n_brains": np.int64(4),
            "duration_ms": np.float32(2.5),
            "freqs_hz": [15, 45.0],
            "pair": [2, "b"],
            "inner": {"k": 5},
            "limit": 7,
            "verbose": np.bool_(True),
        },
    )
    assert type(cfg.n_brains) is int and cfg.n_brains == 4
    assert type(cfg.duration_ms) is float
    assert cfg.freqs_hz == (15.0, 45.0) and all(type(f) is float for f in cfg.freqs_hz)
    assert cfg.pair == (2, "b")
    assert cfg.inner == Inner(width_ms=10.0, k=5)
    assert cfg.limit == 7 and cfg.verbose is True


@pytest.mark.parametrize(
    ("overrides", "error", "words"),
    [
        ({"n_brain": 2}, ValueError, ["n_brain", "allowed", "n_brains", "duration_ms"]),
        ({"n_brains": "3"}, TypeError, ["Fig02Config.n_brains", "int", "str"]),
        ({"n_brains": True}, TypeError, ["n_brains", "int", "bool"]),
        ({"n_brains": 2.0}, TypeError, ["n_brains", "int", "float"]),
        ({"duration_ms": "300"}, TypeError, ["duration_ms", "float"]),
        ({"duration_ms": False}, TypeError, ["duration_ms", "float", "bool"]),
        ({"verbose": 1}, TypeError, ["verbose", "bool", "int"]),
        ({"mode": "patern"}, ValueError, ["mode", "pattern", "frequency"]),
        ({"freqs_hz": 15.0}, TypeError, ["freqs_hz", "tuple"]),
        ({"freqs_hz": [15.0, "x"]}, TypeError, ["freqs_hz[1]", "float"]),
        ({"pair": [1]}, TypeError, ["pair", "2 items"]),
        ({"limit": "7"}, TypeError, ["limit", "int | None"]),
        ({"inner": {"kk": 1}}, ValueError, ["Inner", "kk", "width_ms"]),
        ({"inner": 3}, TypeError, ["inner", "Inner"]),
    ],
)
def test_override_errors_name_the_parameter(overrides: dict, error: type[Exception], words: list[str]) -> None:
    with pytest.raises(error) as info:
        resolve(Fig02Config, PROFILES, "smoke", overrides=overrides)
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_profile_errors() -> None:
    with pytest.raises(ValueError, match=r"profile must be one of \['smoke', 'paper'\], got 'smok'"):
        resolve(Fig02Config, PROFILES, "smoke".replace("e", ""))
    with pytest.raises(ValueError, match="declares no profile 'paper'"):
        resolve(Fig02Config, {"smoke": PROFILES["smoke"]}, "paper")
    with pytest.raises(ValueError, match=r"profiles \['fast'\] are not known"):
        resolve(Fig02Config, {**PROFILES, "fast": {}}, "smoke")
    with pytest.raises(ValueError, match=r"no parameter 'n_brain' \(in profile 'paper'\)"):
        resolve(Fig02Config, {"smoke": PROFILES["smoke"], "paper": {"n_brain": 3, "duration_ms": 1.0}}, "paper")
    with pytest.raises(ValueError, match=r"needs a value for \['n_brains'\]"):
        resolve(Fig02Config, {"smoke": {"duration_ms": 1.0}}, "smoke")
    with pytest.raises(TypeError, match="expected a dataclass type"):
        resolve(dict, PROFILES, "smoke")  # type: ignore[arg-type]


def test_unsupported_annotation_is_reported() -> None:
    @dataclass(frozen=True)
    class Bad:
        table: dict = None  # type: ignore[assignment]

    with pytest.raises(TypeError, match="Bad.table has an annotation dbsope.config does not check"):
        from_dict(Bad, {"table": {}})


def test_to_dict_round_trip_and_canonical_json() -> None:
    cfg = resolve(Fig02Config, PROFILES, "smoke", overrides={"seed": 5})
    d = to_dict(cfg)
    assert d == {
        "duration_ms": 300.0,
        "n_brains": 1,
        "seed": 5,
        "mode": "pattern",
        "freqs_hz": [15.0, 30.0],
        "pair": [1, "a"],
        "limit": None,
        "verbose": False,
        "inner": {"width_ms": 10.0, "k": 2},
    }
    assert from_dict(Fig02Config, d) == cfg
    assert list(d) == sorted(d)  # canonical: sorted keys
    assert canonical_json(cfg) == canonical_json(d) == canonical_json(dict(reversed(list(d.items()))))
    with pytest.raises(TypeError, match="cannot put a ndarray"):
        to_dict({"a": np.zeros(2)})
    with pytest.raises(TypeError, match="keys must be str"):
        to_dict({1: 2})


def test_config_hash_is_stable_and_sensitive() -> None:
    cfg = resolve(Fig02Config, PROFILES, "smoke")
    h = config_hash(cfg, "0.1.0")
    assert len(h) == 64 and int(h, 16) >= 0
    assert h == config_hash(to_dict(cfg), "0.1.0") == config_hash(resolve(Fig02Config, PROFILES, "smoke"), "0.1.0")
    others = {
        config_hash(cfg, "0.1.1"),
        config_hash(cfg, "0.1.0", kind="trajectories"),
        config_hash(resolve(Fig02Config, PROFILES, "smoke", overrides={"seed": 1}), "0.1.0"),
        config_hash(resolve(Fig02Config, PROFILES, "smoke", overrides={"duration_ms": 300.0000001}), "0.1.0"),
    }
    assert h not in others and len(others) == 4
    with pytest.raises(TypeError, match="code_version and kind must be str"):
        config_hash(cfg, 1)  # type: ignore[arg-type]


def test_quiet_switch(monkeypatch: pytest.MonkeyPatch) -> None:
    for value, expected in [("1", True), ("yes", True), ("", False), ("0", False), ("false", False)]:
        monkeypatch.setenv("DBSOPE_QUIET", value)
        assert quiet() is expected
        assert progress(range(3)).disable is expected
    monkeypatch.delenv("DBSOPE_QUIET")
    assert quiet() is False


def test_paths_follow_overrides_then_env_then_repo(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    from dbsope import paths

    root = paths.repo_root()
    assert (root / "dbsope" / "paths.py").is_file()
    assert paths.data_dir() == (tmp_path / "data").resolve()  # conftest points the tests at tmp dirs
    assert paths.figures_dir(tmp_path / "x") == (tmp_path / "x").resolve()
    assert paths.figures_dir("") == (tmp_path / "figures").resolve()  # "" (a notebook default) means "not given"
    monkeypatch.delenv("DBSOPE_DATA_DIR")
    monkeypatch.delenv("DBSOPE_NOTEBOOKS_DIR", raising=False)
    assert paths.data_dir() == root / "data" and paths.notebooks_dir() == root / "notebooks"


@dataclass(frozen=True)
class Fig02ConfigGrown(Fig02Config):
    """Fig02Config with a field added later, key-neutral at its default."""

    jitter_ms: float = field(default=0.0, metadata=KEY_NEUTRAL)


def test_a_key_neutral_field_at_its_default_keeps_the_old_key() -> None:
    old = resolve(Fig02Config, PROFILES, "smoke")
    grown = resolve(Fig02ConfigGrown, PROFILES, "smoke")
    assert "jitter_ms" not in to_dict(grown) and to_dict(grown) == to_dict(old)
    assert config_hash(grown, "0.1.0") == config_hash(old, "0.1.0")
    assert from_dict(Fig02ConfigGrown, to_dict(old)) == grown  # the default comes back
    moved = resolve(Fig02ConfigGrown, PROFILES, "smoke", overrides={"jitter_ms": 0.5})
    assert to_dict(moved)["jitter_ms"] == 0.5 and config_hash(moved, "0.1.0") != config_hash(old, "0.1.0")
    assert from_dict(Fig02ConfigGrown, to_dict(moved)) == moved
