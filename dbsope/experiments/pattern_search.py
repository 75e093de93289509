"""Black-box search over k-pulse DBS patterns: a cross-entropy method over slot probabilities (issue 19).

The pattern MDP (paper §3.1, eq. 2) stimulates with a binary slot vector that has exactly k ones per 2-s window. The
search asks what the best *fixed* such pattern earns in this model, i.e. what a pattern controller could reach at
most with an open-loop answer:

- **Sampling.** A slot-probability vector p (n_slots) defines the proposal: candidate j of iteration t is the top-k
  projection (``dbsope.policy.project_scores``) of log p + Gumbel noise drawn from ``SeedSequence(seed,
  spawn_key=(t, j))``, i.e. k slots drawn without replacement with weights p (Gumbel top-k). Candidates therefore
  do not depend on how many are evaluated at once.
- **Update.** The n_elite best of this iteration's candidates and the previous elites (the objective is
  deterministic, so a kept elite is never re-evaluated) give p ← (1 − α) p + α · mean(elite patterns), clipped to
  [p_floor, 1 − p_floor].
- **Objective** (``BrainObjective``): the mean window EI ē (mdp.md §2, §4; ``dbsope.envs.rewards.window_means`` of the
  MDP state) over training PD brains and windows 2..n_windows of stimulation with the pattern repeated every window,
  after the MDP's warm-up window without DBS (as the README's probe of hand-made patterns), plus
  ``beta_penalty`` × the mean of max(0, β̄ − ξ_β) / ξ_β over the same brain-windows: eq. (4)'s top reward r_a needs
  both ē < ξ_e and β̄ < ξ_β in a window, so a pattern that trades beta for EI is penalised. The warm-up is simulated
  once per brain; every candidate starts from a copy of that state, with the same SMC input (common random numbers).

``dbsope.experiments.pattern_search_plan`` runs the grids and pulse counts of issue 19 as cached artifacts.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from dbsope.config import KEY_NEUTRAL
from dbsope.envs.core import EnvConfig, make_simulator
from dbsope.envs.rewards import window_means
from dbsope.envs.state import StateTracker
from dbsope.policy import project_scores

Objective = Callable[[np.ndarray], "tuple[np.ndarray, dict[str, np.ndarray]]"]
"""patterns (C, n_slots) int8 → (scores (C,), per-candidate details); lower scores are better."""


@dataclass(frozen=True)
class CEMConfig:
    """Cross-entropy search over k-of-n slot patterns (see the module docstring)."""

    n_slots: int
    n_pulses: int
    population: int = 16
    """Candidates evaluated per iteration (injected patterns included in iteration 0)."""
    n_elite: int = 4
    n_iterations: int = 8
    smoothing: float = 0.5
    """α of the probability update."""
    p_floor: float = 1e-3
    seed: int = 0
    init_slots: tuple[int, ...] = ()
    """Slots of a warm-start pattern (e.g. the coarser grid's best); empty: uniform start p = k / n_slots."""
    init_weight: float = 0.0
    """Share of the initial probability mass put on (the neighbourhoods of) ``init_slots``."""
    init_spread_slots: int = 1
    """Each warm-start pulse spreads its mass over this many slots starting at it (a coarse slot's sub-slots)."""
    injected: tuple[tuple[int, ...], ...] = ()
    """Patterns (slot indices, k each) evaluated as the first candidates of iteration 0."""
    algorithm: str = "cem-gumbel-topk-elitist-v1"

    def __post_init__(self) -> None:
        if not 0 < self.n_pulses <= self.n_slots:
            raise ValueError(f"n_pulses must be in [1, n_slots={self.n_slots}], got {self.n_pulses}")
        if not 1 <= self.n_elite <= self.population:
            raise ValueError(f"n_elite must be in [1, population={self.population}], got {self.n_elite}")
        if self.n_iterations < 1:
            raise ValueError(f"n_iterations must be >= 1, got {self.n_iterations}")
        if not 0 < self.smoothing <= 1 or not 0 < self.p_floor < 0.5:
            raise ValueError(
                f"smoothing must be in (0, 1] and p_floor in (0, 0.5), got {self.smoothing}, {self.p_floor}"
            )
        if not 0 <= self.init_weight < 1 or self.init_spread_slots < 1:
            raise ValueError(
                f"init_weight must be in [0, 1) and init_spread_slots >= 1, got {self.init_weight}, "
                f"{self.init_spread_slots}"
            )
        if len(self.injected) > self.population:
            raise ValueError(f"at most population={self.population} injected patterns, got {len(self.injected)}")
        for name, slots in [("init_slots", self.init_slots), *(("injected", s) for s in self.injected)]:
            if slots and (len(set(slots)) != len(slots) or min(slots) < 0 or max(slots) >= self.n_slots):
                raise ValueError(f"{name} must hold distinct slot indices in [0, {self.n_slots}), got {slots}")
        for s in self.injected:
            if len(s) != self.n_pulses:
                raise ValueError(f"every injected pattern needs n_pulses={self.n_pulses} slots, got {len(s)}")


def slots_to_pattern(slots: Sequence[int], n_slots: int) -> np.ndarray:
    """The int8 (n_slots,) 0/1 vector with ones at ``slots``."""
    out = np.zeros(n_slots, dtype=np.int8)
    out[np.asarray(slots, dtype=np.int64)] = 1
    return out


def burst_pattern(n_slots: int, n_pulses: int, n_bursts: int) -> np.ndarray:
    """``n_bursts`` evenly spaced bursts of n_pulses / n_bursts consecutive slots (n_bursts = n_pulses: periodic on
    the grid; n_pulses / 2: pulse pairs; 1: one burst at the slot rate)."""
    if n_bursts < 1 or n_pulses % n_bursts:
        raise ValueError(f"n_bursts must divide n_pulses={n_pulses}, got {n_bursts}")
    length = n_pulses // n_bursts
    starts = (np.arange(n_bursts) * n_slots) // n_bursts
    if n_pulses > n_slots or np.any(np.diff(starts) < length):
        raise ValueError(f"{n_bursts} bursts of {length} pulses do not fit into {n_slots} slots")
    return slots_to_pattern((starts[:, None] + np.arange(length)).ravel(), n_slots)


def initial_probs(cfg: CEMConfig) -> np.ndarray:
    """p at iteration 0: uniform k / n, or mixed with the warm-start pattern's (spread) mass (sums to k)."""
    p = np.full(cfg.n_slots, cfg.n_pulses / cfg.n_slots)
    if cfg.init_slots:
        warm = np.zeros(cfg.n_slots)
        for s in cfg.init_slots:
            hi = min(s + cfg.init_spread_slots, cfg.n_slots)
            warm[s:hi] += 1.0 / (hi - s)
        p = (1 - cfg.init_weight) * p + cfg.init_weight * warm * (cfg.n_pulses / warm.sum())
    return np.clip(p, cfg.p_floor, 1 - cfg.p_floor)


def sample_candidates(cfg: CEMConfig, probs: np.ndarray, iteration: int) -> np.ndarray:
    """The population of ``iteration``: (population, n_slots) int8 patterns, k ones each (Gumbel top-k of p)."""
    logits = np.log(np.asarray(probs, dtype=np.float64))
    rows = []
    injected = cfg.injected if iteration == 0 else ()
    for j in range(cfg.population):
        if j < len(injected):
            rows.append(slots_to_pattern(injected[j], cfg.n_slots))
            continue
        rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(iteration, j)))
        rows.append(project_scores(logits + rng.gumbel(size=cfg.n_slots), cfg.n_pulses))
    return np.stack(rows)


@dataclass
class IterationResult:
    """One CEM iteration: the proposal it sampled from, what it evaluated, and the state carried on."""

    iteration: int
    probs: np.ndarray
    """(n_slots,) the proposal p this iteration sampled from."""
    patterns: np.ndarray
    """(population, n_slots) int8."""
    scores: np.ndarray
    details: dict[str, np.ndarray]
    elite_patterns: np.ndarray
    elite_scores: np.ndarray
    next_probs: np.ndarray

    @property
    def best_pattern(self) -> np.ndarray:
        return self.elite_patterns[0]

    @property
    def best_score(self) -> float:
        return float(self.elite_scores[0])


def cem_iteration(
    cfg: CEMConfig,
    iteration: int,
    probs: np.ndarray,
    objective: Objective,
    prev_elite: tuple[np.ndarray, np.ndarray] | None = None,
    batch_size: int | None = None,
) -> IterationResult:
    """Sample, evaluate (in chunks of ``batch_size``; the result does not depend on it), select, update."""
    patterns = sample_candidates(cfg, probs, iteration)
    step = len(patterns) if batch_size is None else batch_size
    if step < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    chunks = [objective(patterns[i : i + step]) for i in range(0, len(patterns), step)]
    scores = np.concatenate([c[0] for c in chunks]).astype(np.float64)
    details = {k: np.concatenate([c[1][k] for c in chunks]) for k in chunks[0][1]}
    pool_p, pool_s = patterns, scores
    if prev_elite is not None:
        pool_p, pool_s = np.concatenate([prev_elite[0], patterns]), np.concatenate([prev_elite[1], scores])
    order = np.argsort(pool_s, kind="stable")[: cfg.n_elite]
    elite_p, elite_s = pool_p[order], pool_s[order]
    nxt = (1 - cfg.smoothing) * np.asarray(probs) + cfg.smoothing * elite_p.mean(axis=0)
    return IterationResult(
        iteration,
        np.asarray(probs, dtype=np.float64),
        patterns,
        scores,
        details,
        elite_p,
        elite_s,
        np.clip(nxt, cfg.p_floor, 1 - cfg.p_floor),
    )


def run_cem(cfg: CEMConfig, objective: Objective, batch_size: int | None = None) -> list[IterationResult]:
    """All ``cfg.n_iterations`` iterations in memory (``pattern_search_plan`` runs them as cached artifacts)."""
    out: list[IterationResult] = []
    probs, elite = initial_probs(cfg), None
    for t in range(cfg.n_iterations):
        res = cem_iteration(cfg, t, probs, objective, elite, batch_size)
        out.append(res)
        probs, elite = res.next_probs, (res.elite_patterns, res.elite_scores)
    return out


@dataclass(frozen=True)
class BrainObjectiveConfig:
    """Where a pattern is scored: brains, windows and the grid (mdp.md §1-2)."""

    seeds: tuple[int, ...]
    """One brain per integer seed (``BrainBatch(condition, seeds)``)."""
    condition: Literal["healthy", "pd"] = "pd"
    slot_ms: float = 10.0
    window_ms: float = 2000.0
    state_period_ms: float = 100.0
    warmup_windows: int = 1
    n_windows: int = 4
    """Stimulated windows per evaluation, the pattern repeated in each."""
    skip_windows: int = 1
    """Leading stimulated windows left out of the score (windows 2-4: the first one is the transition)."""
    simulator: Literal["bgm", "synthetic"] = "bgm"
    xi_beta_mv2: float = 0.0
    """ξ_β of the beta penalty (the calibrated threshold of eq. 4); used only when ``beta_penalty`` > 0."""
    beta_penalty: float = 0.0
    precision: Literal["float64", "float32"] = field(default="float64", metadata=KEY_NEUTRAL)
    """The BGM kernel's arithmetic (``EnvConfig.precision``; float32 is the opt-in fast kernel)."""

    def __post_init__(self) -> None:
        if self.beta_penalty < 0 or (self.beta_penalty > 0 and not self.xi_beta_mv2 > 0):
            raise ValueError(
                f"beta_penalty must be >= 0, and > 0 needs xi_beta_mv2 > 0; got {self.beta_penalty}, {self.xi_beta_mv2}"
            )
        if len(self.seeds) < 1 or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be at least one distinct brain seed, got {self.seeds}")
        if not 0 <= self.skip_windows < self.n_windows:
            raise ValueError(f"skip_windows must be in [0, n_windows={self.n_windows}), got {self.skip_windows}")
        n = self.window_ms / self.slot_ms
        if self.slot_ms <= 0 or n != round(n):
            raise ValueError(f"window_ms ({self.window_ms}) must be a multiple of slot_ms ({self.slot_ms})")

    @property
    def n_slots(self) -> int:
        return int(round(self.window_ms / self.slot_ms))

    def env_config(self) -> EnvConfig:
        return EnvConfig(
            condition=self.condition,
            window_ms=self.window_ms,
            state_period_ms=self.state_period_ms,
            warmup_windows=self.warmup_windows,
            simulator=self.simulator,
            n_threads=1,
            precision=self.precision,
        )


class BrainObjective:
    """Scores patterns on warmed-up brains: every candidate runs on a copy of the same post-warm-up state."""

    def __init__(self, cfg: BrainObjectiveConfig) -> None:
        self.cfg = cfg
        self.sim = make_simulator(cfg.env_config(), cfg.seeds)
        self.tracker = StateTracker(len(cfg.seeds), state_period_ms=cfg.state_period_ms)
        for _ in range(cfg.warmup_windows):
            self.tracker.update(self.sim.run(cfg.window_ms, dbs_hz=0.0))
        self.n_brain_windows = 0
        """Stimulated brain-windows simulated so far (the warm-up not counted)."""

    def windows(
        self,
        *,
        onsets_ms: np.ndarray | None = None,
        dbs_hz: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """ē and β̄ (n_brains, n_windows − skip_windows) of one stimulation: pulse onsets (ms from each window's
        start, repeated every window) or periodic DBS at ``dbs_hz`` (phase continuing across windows)."""
        if (onsets_ms is None) == (dbs_hz is None):
            raise ValueError("give onsets_ms (a pattern) or dbs_hz (periodic DBS), exactly one")
        sim, tracker = copy.deepcopy((self.sim, self.tracker))
        B = len(self.cfg.seeds)
        stim = {"dbs_hz": float(dbs_hz)} if dbs_hz is not None else {"pulse_onsets_ms": [onsets_ms] * B}
        e, b = [], []
        for w in range(self.cfg.n_windows):
            e_w, b_w = window_means(tracker.update(sim.run(self.cfg.window_ms, **stim)))
            if w >= self.cfg.skip_windows:
                e.append(e_w)
                b.append(b_w)
        self.n_brain_windows += B * self.cfg.n_windows
        return np.stack(e, axis=1).astype(np.float64), np.stack(b, axis=1).astype(np.float64)

    def __call__(self, patterns: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The ``Objective``: mean ē over brains and scored windows per pattern (+ the beta penalty), details
        e_bar/beta_bar (C, B, W)."""
        p = np.asarray(patterns)
        if p.ndim != 2 or p.shape[1] != self.cfg.n_slots:
            raise ValueError(f"patterns must have shape (C, n_slots={self.cfg.n_slots}), got {p.shape}")
        out = [self.windows(onsets_ms=np.flatnonzero(row) * self.cfg.slot_ms) for row in p]
        e = np.stack([o[0] for o in out])
        b = np.stack([o[1] for o in out])
        score = e.mean(axis=(1, 2))
        if self.cfg.beta_penalty > 0:
            excess = np.maximum(0.0, b - self.cfg.xi_beta_mv2) / self.cfg.xi_beta_mv2
            score = score + self.cfg.beta_penalty * excess.mean(axis=(1, 2))
        return score, {"e_bar": e, "beta_bar": b}
