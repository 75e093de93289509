"""Issue 19's pattern searches, run as resumable cached artifacts, and their held-out validation.

- 90 pulses per 2-s window on the 10-ms grid (the pattern MDP's 200 slots, paper eq. 2), searched from a uniform
  proposal with the hand-made burst family (periodic on the grid, pulse pairs, triplets, ..., one burst) injected
  into iteration 0; then the 5-, 2- and 1-ms grids, each warm-started from the previous grid's best pattern.
- The efficiency curve: 120, 150 and 180 pulses per window on the 10-ms grid, next to periodic DBS at the same rates.
- Validation: every search's best pattern, periodic DBS at k / 2 s Hz, the injected burst patterns, and no DBS (PD
  and healthy) on held-out brains whose seeds no search used; ē and β̄ per brain are means over windows 2-4.

Every CEM iteration is an artifact ``pattern_search_iteration`` and every validation run ``pattern_search_validation``
(``dbsope.cache``), so an interrupted run resumes where it stopped. ``python -m dbsope.experiments.pattern_search_plan
--profile paper`` runs the whole plan (in the background, one thread) and prints its progress.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dbsope import cache, versions
from dbsope.config import KEY_NEUTRAL, Profiles, resolve
from dbsope.experiments.pattern_search import (
    BrainObjective,
    BrainObjectiveConfig,
    CEMConfig,
    IterationResult,
    burst_pattern,
    cem_iteration,
    initial_probs,
)

ITERATION_KIND = "pattern_search_iteration"
VALIDATION_KIND = "pattern_search_validation"
BURST_LENGTHS: tuple[int, ...] = (1, 2, 3, 5, 10)
"""Injected hand-made patterns: bursts of these many consecutive slots, evenly spaced (1: periodic on the grid),
plus two bursts and one burst of k / 2 and k pulses."""


@dataclass(frozen=True)
class PatternSearchConfig:
    """The whole plan of issue 19 (profiles in ``PROFILES``)."""

    simulator: Literal["bgm", "synthetic"] = "bgm"
    train_seeds: tuple[int, ...] = (1901, 1902, 1903, 1904)
    heldout_seeds: tuple[int, ...] = (1911, 1912, 1913, 1914, 1915, 1916, 1917, 1918)
    grids_ms: tuple[float, ...] = (10.0, 5.0, 2.0, 1.0)
    """Slot grids searched with ``n_pulses``; the first is the MDP's, each later one warm-starts from the one before."""
    n_pulses: int = 90
    efficiency_pulses: tuple[int, ...] = (120, 150, 180)
    """Further pulse counts per window, searched on the first grid (the efficiency curve)."""
    window_ms: float = 2000.0
    n_windows: int = 4
    skip_windows: int = 1
    population: int = 24
    n_elite: int = 6
    n_iterations: int = 16
    """Of the first (uniform-start) search of ``n_pulses`` pulses."""
    fine_population: int = 16
    fine_n_elite: int = 4
    fine_n_iterations: int = 6
    efficiency_population: int = 12
    efficiency_n_elite: int = 3
    efficiency_n_iterations: int = 6
    smoothing: float = 0.5
    beta_penalty: float = 1.0
    """Search objective: mean ē + beta_penalty × mean max(0, β̄ − ξ_β) / ξ_β (ξ_β calibrated, eq. 4)."""
    warm_weight: float = 0.9
    """Share of the finer grid's initial proposal on the coarser best pattern (spread over each coarse slot)."""
    seed: int = 19
    local_refinement: bool = True
    """After the plan: a local search on the first grid (fine-search sizes) from the injected pattern with the
    lowest training ē whatever its β̄ (training numbers only), in case the β penalty hid a pattern near ξ_e."""
    precision: Literal["float64", "float32"] = field(default="float64", metadata=KEY_NEUTRAL)
    """The BGM kernel's arithmetic (``dbsope.envs.core.EnvConfig.precision``; float32 is the opt-in fast kernel)."""

    def __post_init__(self) -> None:
        if set(self.train_seeds) & set(self.heldout_seeds):
            raise ValueError(
                f"train_seeds and heldout_seeds must be disjoint, both hold "
                f"{sorted(set(self.train_seeds) & set(self.heldout_seeds))}"
            )
        if not self.grids_ms:
            raise ValueError("grids_ms must name at least one grid (ms)")

    def objective(
        self, seeds: tuple[int, ...], slot_ms: float, condition: str = "pd", xi_beta_mv2: float | None = None
    ) -> BrainObjectiveConfig:
        """Validation objectives (``xi_beta_mv2`` None) carry no penalty; the search's carry ``beta_penalty``."""
        penalty = {} if xi_beta_mv2 is None else {"xi_beta_mv2": xi_beta_mv2, "beta_penalty": self.beta_penalty}
        return BrainObjectiveConfig(
            seeds=seeds,
            condition=condition,
            slot_ms=slot_ms,  # type: ignore[arg-type]
            window_ms=self.window_ms,
            n_windows=self.n_windows,
            skip_windows=self.skip_windows,
            simulator=self.simulator,
            precision=self.precision,
            **penalty,
        )


def calibrated_xi_beta(cfg: PatternSearchConfig, data_dir: str | Path | None) -> float:
    """ξ_β of eq. (4) for this simulator and window (the cached ``xi_beta_calibration`` artifact)."""
    from dbsope.envs.calibration import CalibrationConfig, load_or_calibrate

    cal = CalibrationConfig(window_ms=cfg.window_ms, simulator=cfg.simulator, precision=cfg.precision)
    return load_or_calibrate(cal, data_dir=data_dir).xi_beta_mv2


PROFILES: Profiles = {
    "smoke": {
        "simulator": "synthetic",
        "train_seeds": (1901, 1902),
        "heldout_seeds": (1911, 1912),
        "efficiency_pulses": (120,),
        "population": 6,
        "n_elite": 2,
        "n_iterations": 2,
        "fine_population": 4,
        "fine_n_elite": 2,
        "fine_n_iterations": 1,
        "efficiency_population": 4,
        "efficiency_n_elite": 2,
        "efficiency_n_iterations": 1,
    },
    "paper": {},
}


def burst_family(n_slots: int, n_pulses: int) -> dict[str, tuple[int, ...]]:
    """The injected hand-made patterns (``BURST_LENGTHS``, two bursts, one burst) that fit, as slot tuples, by name
    ("<bursts>x<pulses per burst>", e.g. "45x2" for pulse pairs)."""
    counts = [n_pulses // L for L in BURST_LENGTHS if n_pulses % L == 0] + [2, 1]
    out: dict[str, tuple[int, ...]] = {}
    for nb in dict.fromkeys(c for c in counts if n_pulses % c == 0):
        try:
            out[f"{nb}x{n_pulses // nb}"] = tuple(int(s) for s in np.flatnonzero(burst_pattern(n_slots, n_pulses, nb)))
        except ValueError:
            continue
    return out


def onsets_to_slots(onsets_ms: np.ndarray, slot_ms: float) -> tuple[int, ...]:
    return tuple(int(s) for s in np.round(np.asarray(onsets_ms) / slot_ms).astype(np.int64))


def cem_config(
    cfg: PatternSearchConfig,
    grid_ms: float,
    n_pulses: int,
    warm_onsets_ms: np.ndarray | None = None,
    coarse_ms: float | None = None,
) -> CEMConfig:
    """The CEM settings of one search: uniform start with the burst family, or warm-started from a coarser best."""
    n_slots = int(round(cfg.window_ms / grid_ms))
    if warm_onsets_ms is not None and coarse_ms is not None:
        warm = onsets_to_slots(warm_onsets_ms, grid_ms)
        family = burst_family(n_slots, n_pulses)
        pairs = [family[n] for n in (f"{n_pulses // L}x{L}" for L in (2, 3)) if n in family]
        return CEMConfig(
            n_slots,
            n_pulses,
            cfg.fine_population,
            cfg.fine_n_elite,
            cfg.fine_n_iterations,
            cfg.smoothing,
            seed=cfg.seed,
            init_slots=warm,
            init_weight=cfg.warm_weight,
            init_spread_slots=int(round(coarse_ms / grid_ms)),
            injected=(warm, *pairs),
        )
    eff = n_pulses != cfg.n_pulses
    pop, elite, iters = (
        (cfg.efficiency_population, cfg.efficiency_n_elite, cfg.efficiency_n_iterations)
        if eff
        else (cfg.population, cfg.n_elite, cfg.n_iterations)
    )
    return CEMConfig(
        n_slots,
        n_pulses,
        pop,
        elite,
        iters,
        cfg.smoothing,
        seed=cfg.seed,
        injected=tuple(burst_family(n_slots, n_pulses).values())[:pop],
    )


def _load_iteration(art: cache.Artifact, cem: CEMConfig, t: int) -> IterationResult:
    a = art.arrays("iteration.npz")

    def pats(slots: np.ndarray) -> np.ndarray:
        out = np.zeros((len(slots), cem.n_slots), dtype=np.int8)
        np.put_along_axis(out, slots.astype(np.int64), 1, axis=1)
        return out

    return IterationResult(
        t,
        a["probs"],
        pats(a["slots"]),
        a["scores"],
        {"e_bar": a["e_bar"], "beta_bar": a["beta_bar"]},
        pats(a["elite_slots"]),
        a["elite_scores"],
        a["next_probs"],
    )


def _slots(patterns: np.ndarray) -> np.ndarray:
    return np.stack([np.flatnonzero(r) for r in patterns]).astype(np.int16)


def run_search(
    cfg: PatternSearchConfig,
    cem: CEMConfig,
    obj_cfg: BrainObjectiveConfig,
    data_dir: str | Path | None,
    log: Callable[[str], None] = lambda s: None,
) -> list[IterationResult]:
    """All iterations of one search; each is loaded if stored, else computed from the previous one and stored."""
    objective: list[BrainObjective] = []
    probs, elite, out = initial_probs(cem), None, []
    version = versions.simulated(cfg.simulator, cfg.precision)
    for t in range(cem.n_iterations):

        def compute(d: Path, t: int = t, probs: np.ndarray = probs, elite: Any = elite) -> dict[str, Any]:
            if not objective:
                objective.append(BrainObjective(obj_cfg))
            c0, n0 = time.process_time(), objective[0].n_brain_windows
            res = cem_iteration(cem, t, probs, objective[0], elite)
            cache.save_arrays(
                d / "iteration.npz",
                {
                    "probs": res.probs,
                    "slots": _slots(res.patterns),
                    "scores": res.scores,
                    **res.details,
                    "elite_slots": _slots(res.elite_patterns),
                    "elite_scores": res.elite_scores,
                    "next_probs": res.next_probs,
                },
            )
            return {
                "cpu_s": round(time.process_time() - c0, 3),
                "brain_windows": objective[0].n_brain_windows - n0,
                "best_score": res.best_score,
            }

        art = cache.get_or_compute(
            ITERATION_KIND,
            {"cem": cem, "objective": obj_cfg, "iteration": t},
            compute,
            data_dir=data_dir,
            code_version=version,
        )
        res = _load_iteration(art, cem, t)
        log(
            f"n_slots={cem.n_slots} k={cem.n_pulses} it={t}: best score {res.best_score:.4f}, "
            f"population {np.min(res.scores):.4f}-{np.max(res.scores):.4f} ({art.stats.get('cpu_s', 0)} cpu-s)"
        )
        out.append(res)
        probs, elite = res.next_probs, (res.elite_patterns, res.elite_scores)
    return out


def validate(
    cfg: PatternSearchConfig,
    stimulus: dict[str, Any],
    data_dir: str | Path | None,
    condition: str = "pd",
    slot_ms: float = 10.0,
) -> dict[str, Any]:
    """Held-out ē and β̄ of one stimulation ({"onsets_ms": [...]} or {"dbs_hz": f}): per brain the mean of windows
    2..n_windows, then mean and sd (ddof 1) over the held-out brains."""
    obj_cfg = cfg.objective(cfg.heldout_seeds, slot_ms, condition)
    stim = {k: (tuple(float(x) for x in v) if k == "onsets_ms" else float(v)) for k, v in stimulus.items()}

    def compute(d: Path) -> dict[str, Any]:
        obj = BrainObjective(obj_cfg)
        arg = {"onsets_ms": np.asarray(stim["onsets_ms"])} if "onsets_ms" in stim else {"dbs_hz": stim["dbs_hz"]}
        e, b = obj.windows(**arg)
        cache.save_arrays(d / "windows.npz", {"e_bar": e, "beta_bar": b})
        return {"brain_windows": obj.n_brain_windows}

    art = cache.get_or_compute(
        VALIDATION_KIND,
        {"objective": obj_cfg, "stimulus": stim},
        compute,
        data_dir=data_dir,
        code_version=versions.simulated(cfg.simulator, cfg.precision),
    )
    w = art.arrays("windows.npz")
    e, b = w["e_bar"].mean(axis=1), w["beta_bar"].mean(axis=1)

    def sd(x: np.ndarray) -> float:
        return float(x.std(ddof=1)) if x.size > 1 else 0.0

    return {
        "e_bar": {"mean": float(e.mean()), "sd": sd(e)},
        "beta_bar": {"mean": float(b.mean()), "sd": sd(b)},
        "per_brain_e_bar": e,
        "per_brain_beta_bar": b,
        "brain_window_e_bar_min": float(w["e_bar"].min()),
    }


def _summary(iters: list[IterationResult], cem: CEMConfig, obj_cfg: BrainObjectiveConfig) -> dict[str, Any]:
    """Progress per iteration and the best pattern's training numbers (its objective, ē and β̄)."""
    scores = np.concatenate([r.scores for r in iters])
    e = np.concatenate([r.details["e_bar"] for r in iters]).mean(axis=(1, 2))
    b = np.concatenate([r.details["beta_bar"] for r in iters]).mean(axis=(1, 2))
    n = np.cumsum([len(r.scores) for r in iters])
    best_so_far = [int(np.argmin(scores[:m])) for m in n]
    best_idx = best_so_far[-1]
    return {
        "grid_ms": obj_cfg.slot_ms,
        "n_pulses": cem.n_pulses,
        "n_slots": cem.n_slots,
        "n_patterns_evaluated": int(n[-1]),
        "progress": {
            "n_evaluated": n,
            "best_score": np.array([r.best_score for r in iters]),
            "best_e_bar": e[best_so_far],
            "best_beta_bar": b[best_so_far],
            "population_median_e_bar": np.array(
                [float(np.median(r.details["e_bar"].mean(axis=(1, 2)))) for r in iters]
            ),
            "min_e_bar_any_beta": np.minimum.accumulate(e)[n - 1],
        },
        "onsets_ms": np.flatnonzero(np.concatenate([r.patterns for r in iters])[best_idx]) * obj_cfg.slot_ms,
        "train_score": float(scores[best_idx]),
        "train_e_bar": float(e[best_idx]),
        "train_beta_bar": float(b[best_idx]),
        "injected_train_e_bar": e[: len(cem.injected)],
        "injected_train_beta_bar": b[: len(cem.injected)],
        "cem": asdict(cem),
    }


def run_plan(
    cfg: PatternSearchConfig, data_dir: str | Path | None = None, log: Callable[[str], None] = lambda s: None
) -> dict[str, Any]:
    """Every search, in order (grids of ``n_pulses``, then the efficiency pulse counts), and the validation runs."""
    searches: dict[str, dict[str, Any]] = {}
    warm, coarse = None, None
    xi_beta = calibrated_xi_beta(cfg, data_dir)
    plan = [(g, cfg.n_pulses) for g in cfg.grids_ms] + [(cfg.grids_ms[0], k) for k in cfg.efficiency_pulses]

    def search(cem: CEMConfig, grid: float) -> dict[str, Any]:
        obj_cfg = cfg.objective(cfg.train_seeds, grid, xi_beta_mv2=xi_beta)
        s = _summary(run_search(cfg, cem, obj_cfg, data_dir, log), cem, obj_cfg)
        s["heldout"] = validate(cfg, {"onsets_ms": s["onsets_ms"]}, data_dir, slot_ms=grid)
        log(
            f"  grid {grid:g} ms, k={cem.n_pulses}: train ē {s['train_e_bar']:.4f}; held-out ē "
            f"{s['heldout']['e_bar']['mean']:.4f} ± {s['heldout']['e_bar']['sd']:.4f}, β̄ "
            f"{s['heldout']['beta_bar']['mean']:.2f} ± {s['heldout']['beta_bar']['sd']:.2f}"
        )
        return s

    for i, (grid, k) in enumerate(plan):
        fine = 0 < i < len(cfg.grids_ms)
        s = search(cem_config(cfg, grid, k, warm if fine else None, coarse if fine else None), grid)
        searches[f"g{grid:g}_k{k}"] = s
        if i < len(cfg.grids_ms):
            warm, coarse = s["onsets_ms"], grid
    if cfg.local_refinement:
        g0 = cfg.grids_ms[0]
        s0 = searches[f"g{g0:g}_k{cfg.n_pulses}"]
        start = tuple(s0["cem"]["injected"][int(np.argmin(s0["injected_train_e_bar"]))])
        cem = CEMConfig(
            s0["n_slots"],
            cfg.n_pulses,
            cfg.fine_population,
            cfg.fine_n_elite,
            cfg.fine_n_iterations,
            cfg.smoothing,
            seed=cfg.seed,
            init_slots=start,
            init_weight=cfg.warm_weight,
            injected=(start,),
        )
        searches[f"g{g0:g}_k{cfg.n_pulses}_local"] = {**search(cem, g0), "start_slots": start}
    n_slots0 = int(round(cfg.window_ms / cfg.grids_ms[0]))
    periodic = {
        k: validate(cfg, {"dbs_hz": k * 1000.0 / cfg.window_ms}, data_dir)
        for k in (cfg.n_pulses, *cfg.efficiency_pulses)
    }
    references = {
        "pd_no_dbs": validate(cfg, {"dbs_hz": 0.0}, data_dir),
        "healthy_no_dbs": validate(cfg, {"dbs_hz": 0.0}, data_dir, condition="healthy"),
    }
    for name, slots in burst_family(n_slots0, cfg.n_pulses).items():
        references[f"bursts_{name}"] = validate(cfg, {"onsets_ms": np.asarray(slots) * cfg.grids_ms[0]}, data_dir)
    log("validation done")
    return {
        "searches": searches,
        "periodic": periodic,
        "references": references,
        "n_patterns_evaluated": int(sum(s["n_patterns_evaluated"] for s in searches.values())),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--profile", default="paper", choices=sorted(PROFILES))
    ap.add_argument("--data-dir", default="")
    ap.add_argument("--precision", default="float64", choices=["float64", "float32"], help="the BGM kernel's")
    args = ap.parse_args(argv)
    cfg = resolve(PatternSearchConfig, PROFILES, args.profile, overrides={"precision": args.precision})
    t0 = time.time()
    out = run_plan(cfg, args.data_dir or None, log=lambda s: print(f"[{time.time() - t0:7.0f} s] {s}", flush=True))
    print(f"patterns evaluated: {out['n_patterns_evaluated']}", flush=True)


if __name__ == "__main__":
    main()
