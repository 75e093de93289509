"""The pattern search of issue 19: top-k sampling, determinism, a toy optimum, the objective, and the notebook."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dbsope.config import resolve
from dbsope.experiments.pattern_search import (
    BrainObjective,
    BrainObjectiveConfig,
    CEMConfig,
    burst_pattern,
    initial_probs,
    run_cem,
    sample_candidates,
    slots_to_pattern,
)
from dbsope.experiments.pattern_search_plan import PROFILES, PatternSearchConfig, burst_family, cem_config, run_plan
from dbsope.notebooks import run_notebook
from dbsope.policy import project_scores


def hamming_objective(target: np.ndarray):
    """Toy objective with a known optimum: the number of pulses outside ``target`` (0 exactly at it)."""
    calls: list[int] = []

    def f(patterns: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        calls.append(len(patterns))
        miss = (np.asarray(patterns) * (1 - target)).sum(axis=1).astype(np.float64)
        return miss, {"miss": miss}

    return f, calls


@pytest.mark.parametrize("n_slots,k", [(200, 90), (400, 90), (2000, 90), (200, 180), (10, 1), (10, 10)])
def test_candidates_are_exact_top_k_projections(n_slots: int, k: int) -> None:
    cfg = CEMConfig(n_slots, k, population=5, n_elite=2, seed=3)
    probs = np.random.default_rng(0).uniform(0.01, 0.99, n_slots)
    pats = sample_candidates(cfg, probs, iteration=2)
    assert pats.dtype == np.int8 and pats.shape == (5, n_slots)
    assert np.all(pats.sum(axis=1) == k) and set(np.unique(pats)) <= {0, 1}
    scores = np.random.default_rng(1).standard_normal((4, n_slots))
    proj = project_scores(scores, k)
    kth = np.sort(scores, axis=1)[:, -k]
    assert np.array_equal(proj.astype(bool), scores >= kth[:, None]), "top-k keeps exactly the k largest scores"


def test_injected_patterns_come_first_and_are_kept_exactly() -> None:
    fam = burst_family(200, 90)
    assert set(fam) == {"90x1", "45x2", "30x3", "18x5", "9x10", "2x45", "1x90"}
    assert fam["1x90"] == tuple(range(90)) and fam["45x2"][:4] == (0, 1, 4, 5)
    cfg = cem_config(resolve(PatternSearchConfig, PROFILES, "paper"), 10.0, 90)
    pats = sample_candidates(cfg, initial_probs(cfg), 0)
    for j, slots in enumerate(fam.values()):
        assert np.array_equal(pats[j], slots_to_pattern(slots, 200))
    assert not np.array_equal(sample_candidates(cfg, initial_probs(cfg), 1)[0], pats[0]), "only iteration 0 injects"


def test_burst_pattern_and_bad_input() -> None:
    p = burst_pattern(200, 90, 45)
    assert p.sum() == 90 and np.array_equal(np.flatnonzero(p)[:4], [0, 1, 4, 5])
    with pytest.raises(ValueError, match="n_bursts must divide n_pulses=90"):
        burst_pattern(200, 90, 4)
    with pytest.raises(ValueError, match="n_pulses must be in"):
        CEMConfig(200, 0)
    with pytest.raises(ValueError, match="n_elite must be in"):
        CEMConfig(200, 90, population=4, n_elite=5)
    with pytest.raises(ValueError, match="injected pattern needs n_pulses=3"):
        CEMConfig(10, 3, injected=((0, 1),))
    with pytest.raises(ValueError, match="disjoint"):
        PatternSearchConfig(train_seeds=(1, 2), heldout_seeds=(2, 3))
    with pytest.raises(ValueError, match="multiple of slot_ms"):
        BrainObjectiveConfig(seeds=(1,), slot_ms=3.0)


def test_deterministic_for_a_seed_whatever_the_batch_size() -> None:
    target = slots_to_pattern(range(0, 40, 5), 40)
    cfg = CEMConfig(40, 8, population=10, n_elite=3, n_iterations=4, seed=11)
    runs = []
    for batch in (None, 1, 3, 7):
        f, calls = hamming_objective(target)
        runs.append(run_cem(cfg, f, batch_size=batch))
        assert sum(calls) == 40 and (batch is None or max(calls) <= batch)
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            assert np.array_equal(a.patterns, b.patterns) and np.array_equal(a.scores, b.scores)
            assert np.array_equal(a.next_probs, b.next_probs)
    f, _ = hamming_objective(target)
    assert not np.array_equal(run_cem(CEMConfig(40, 8, 10, 3, 4, seed=12), f)[0].patterns, runs[0][0].patterns)


def test_finds_the_optimum_of_a_toy_objective() -> None:
    """60 slots, 12 pulses: C(60, 12) ≈ 1.4e12 patterns, a uniform sample misses ≈ 9.6 on average. Seed 0,
    population 40, 30 iterations (1 200 evaluations): the search must hit the exact target (score 0)."""
    target = slots_to_pattern(np.random.default_rng(5).choice(60, 12, replace=False), 60)
    f, _ = hamming_objective(target)
    res = run_cem(CEMConfig(60, 12, population=40, n_elite=8, n_iterations=30, smoothing=0.5, seed=0), f)
    assert res[0].scores.mean() > 7.0
    assert res[-1].best_score == 0.0 and np.array_equal(res[-1].best_pattern, target)
    best = [r.best_score for r in res]
    assert all(b1 <= b0 for b0, b1 in zip(best, best[1:])), "elitist: the best score never gets worse"


def test_warm_start_puts_the_mass_on_the_coarse_pattern() -> None:
    cfg = PatternSearchConfig()
    coarse = np.array(burst_family(200, 90)["45x2"]) * 10.0
    cem = cem_config(cfg, 2.0, 90, warm_onsets_ms=coarse, coarse_ms=10.0)
    p = initial_probs(cem)
    assert cem.n_slots == 1000 and cem.init_spread_slots == 5 and cem.injected[0] == tuple(int(x) for x in coarse / 2)
    assert abs(p.sum() - 90) < 0.1
    on = np.zeros(1000, dtype=bool)
    on[(np.asarray(cem.init_slots)[:, None] + np.arange(5)).ravel()] = True
    assert p[on].sum() > 0.9 * 90 * 0.9


def test_brain_objective_reuses_the_warm_state() -> None:
    """On the synthetic simulator: chunked scoring equals one batch, and repeated scoring gives the same numbers."""
    obj = BrainObjective(BrainObjectiveConfig(seeds=(1, 2, 3), simulator="synthetic"))
    pats = np.stack([burst_pattern(200, 90, n) for n in (90, 45, 1)])
    s_all, d_all = obj(pats)
    s_one = np.concatenate([obj(pats[i : i + 1])[0] for i in range(3)])
    assert np.array_equal(s_all, s_one) and d_all["e_bar"].shape == (3, 3, 3)
    e, b = obj.windows(dbs_hz=45.0)
    assert e.shape == b.shape == (3, 3)
    with pytest.raises(ValueError, match="exactly one"):
        obj.windows()
    with pytest.raises(ValueError, match="n_slots=200"):
        obj(np.ones((1, 100), dtype=np.int8))


def test_smoke_plan_is_resumable_and_validated(tmp_path: Path) -> None:
    cfg = resolve(PatternSearchConfig, PROFILES, "smoke")
    out = run_plan(cfg, tmp_path)
    stored = sorted(p.parent.name for p in (tmp_path / "pattern_search_iteration").glob("*/meta.json"))
    again = run_plan(cfg, tmp_path)
    assert sorted(p.parent.name for p in (tmp_path / "pattern_search_iteration").glob("*/meta.json")) == stored
    assert set(out["searches"]) == {"g10_k90", "g5_k90", "g2_k90", "g1_k90", "g10_k120", "g10_k90_local"}
    for name, s in out["searches"].items():
        assert len(s["onsets_ms"]) == s["n_pulses"] and np.all(np.diff(s["onsets_ms"]) > 0)
        assert s["onsets_ms"].min() >= 0 and s["onsets_ms"].max() < cfg.window_ms
        assert again["searches"][name]["heldout"]["e_bar"] == s["heldout"]["e_bar"]
    assert out["n_patterns_evaluated"] == 6 * 2 + 4 * 1 * 3 + 4 + 4
    local = out["searches"]["g10_k90_local"]
    assert local["start_slots"] == local["cem"]["injected"][0] and local["cem"]["init_weight"] == cfg.warm_weight


def test_notebook_smoke_writes_its_figure(tmp_path: Path) -> None:
    figures = tmp_path / "figures"
    run_notebook(
        "fig05_pattern_search", profile="smoke", figures_dir=figures, data_dir=tmp_path / "data", timeout_s=600
    )
    side = json.loads((figures / "fig05_pattern_search.json").read_text())
    assert set(side["best_patterns"]) == {"10", "5", "2", "1"}
    for bp in side["best_patterns"].values():
        assert len(bp["onsets_ms"]) == 90 and set(bp["heldout_e_bar"]) == {"mean", "sd"}
        assert set(bp["heldout_beta_bar"]) == {"mean", "sd"}
        assert not set(bp["search_seeds"]) & set(bp["validation_seeds"])
    assert side["n_patterns_evaluated"] > 0 and side["verdict"]
    for ext in ("png", "pdf"):
        assert (figures / f"fig05_pattern_search.{ext}").stat().st_size > 0
