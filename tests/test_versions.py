"""Every stored artifact stays reachable: its key is re-derived from its meta and carries a version the code still
produces, and the Experiment 5.1 plan the code derives for the paper profile finds every artifact in ``data/``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dbsope import cache, paths, versions
from dbsope.config import config_hash
from dbsope.envs.fingerprint import simulator_sources_digest
from dbsope.experiments import ope_benchmark as ob
from dbsope.experiments import ope_estimates as est
from dbsope.experiments import ope_targets as tg

REPO_DATA = paths.repo_root() / "data"
METAS = sorted(REPO_DATA.glob("*/*/meta.json"))


def known_versions() -> set[str]:
    """Every code version the code can produce, over all artifact kinds (``versions.known_versions``)."""
    return set().union(*(versions.known_versions(kind) for kind in versions.ARTIFACT_VERSIONS))


def test_the_repository_ships_artifacts() -> None:
    assert len(METAS) >= 250, f"expected the paper-profile artifacts in {REPO_DATA}, found {len(METAS)}"


@pytest.mark.parametrize("meta_path", METAS, ids=lambda p: f"{p.parent.parent.name}/{p.parent.name[:8]}")
def test_stored_key_is_rederived_under_a_current_version(meta_path: Path) -> None:
    meta = json.loads(meta_path.read_text())
    kind, key = meta_path.parent.parent.name, meta_path.parent.name
    assert meta["code_version"] in known_versions(), f"{kind}/{key}: version {meta['code_version']} is orphaned"
    assert config_hash(meta["config"], meta["code_version"], kind=kind) == key


@pytest.mark.parametrize("problem", ["pattern", "frequency"])
def test_paper_plan_of_experiment_5_1_is_stored(problem: str) -> None:
    """The keys ``run_benchmark`` derives for the paper profile (behaviour data, ground truth, 6 estimator families ×
    15 cells incl. ``dlmdp_plus``) all exist."""
    cfg = ob.benchmark_config(problem, "paper")
    store = cache.Cache(REPO_DATA)
    targets, behaviours = ob.policy_specs(cfg, REPO_DATA)
    data_tasks = ob.behaviour_data_tasks(cfg, behaviours, REPO_DATA)
    data_keys = [store.key(tg.BEHAVIOUR_DATA_KIND, t, tg.simulation_code_version(t.env)) for t in data_tasks]
    n_b = len(behaviours)
    reps = [data_keys[r * n_b : (r + 1) * n_b] for r in range(cfg.n_repetitions)]
    keys = [(tg.BEHAVIOUR_DATA_KIND, k) for k in data_keys]
    keys += [
        (tg.GROUND_TRUTH_KIND, store.key(tg.GROUND_TRUTH_KIND, t, tg.simulation_code_version(t.env)))
        for t in ob.ground_truth_tasks(cfg, [*targets, *behaviours], REPO_DATA)
    ]
    keys += [
        (est.ESTIMATES_KIND, store.key(est.ESTIMATES_KIND, t, est.estimator_code_version(t.family)))
        for t in ob.estimate_tasks(cfg, targets, reps, REPO_DATA)
    ]
    missing = [f"{k}/{h}" for k, h in keys if not (REPO_DATA / k / h / cache.META_NAME).is_file()]
    assert len(keys) == 12 + 24 + 15 * len(est.FAMILIES) and not missing, (
        f"{len(missing)} of {len(keys)} planned keys not stored"
    )


@pytest.mark.parametrize("simulator", sorted(versions.SIMULATOR))
def test_simulator_sources_match_their_version(simulator: str) -> None:
    """An edit of the simulator, biomarker, state or reward sources must bump ``versions.SIMULATOR`` or be recorded
    as output-neutral in ``versions.SIMULATOR_SOURCES_DIGEST``."""
    digest = simulator_sources_digest(simulator)
    recorded = versions.SIMULATOR_SOURCES_DIGEST[simulator].get(versions.SIMULATOR[simulator], ())
    assert digest in recorded, (
        f"the {simulator} sources changed (digest {digest}); bump versions.SIMULATOR"
        f"[{simulator!r}] if simulated outputs change, else record the digest"
    )


def test_every_fingerprinted_source_moves_the_digest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Changing any one fingerprinted file changes the digest (a copy of the package, edited one file at a time)."""
    import shutil

    src = paths.repo_root() / "dbsope"
    shutil.copytree(src, tmp_path / "dbsope", ignore=shutil.ignore_patterns("_build", "__pycache__"))
    monkeypatch.setattr(paths, "repo_root", lambda: tmp_path)
    for sim in versions.SIMULATOR:
        base = simulator_sources_digest(sim)
        for name in (*versions.SIMULATOR_SOURCES[sim], *versions.STATE_SOURCES):
            f = tmp_path / "dbsope" / name
            original = f.read_bytes()
            f.write_bytes(original + b"\n")
            assert simulator_sources_digest(sim) != base, name
            f.write_bytes(original)
