"""The whole-run EI at its boundaries, against an independent transcription of the original rule (issue 23, item 5).

``original_ei`` below is written from bgm.md §7.1 (the original ``calculateEI`` of So, Kent & Grill 2012) as the
original loops it: b1 = the first pulse with onset >= 200 ms, b2 = the last with onset <= tmax − 25 ms, then per
cell and scored pulse the counts A and B with their edge rule for b2, the per-cell error divided by b2 − b1 + 1
and the mean over cells. It shares no code with ``dbsope.bgm.biomarkers``.

Boundary cases: an onset exactly at 200 ms and one exactly at tmax − 25 ms (must be scored), spikes exactly at
t_p, t_p + 25 and t_{p+1}; then ``N_TRAINS`` = 300 random trains (seed 2323) on the 0.01-ms grid of the simulator
(times k·0.01 ms, as ``Recording`` produces them), half of them with a pulse at exactly 200 ms and half with tmax
exactly 25 ms after a pulse, compared to rtol 1e-12.
"""

from __future__ import annotations

import numpy as np
import pytest

from dbsope.bgm.biomarkers import error_index

N_CELLS = 10
N_TRAINS = 300


def original_ei(spikes: list[list[float]], onsets: list[float], tmax: float) -> float:
    """calculateEI, loop for loop (bgm.md §7.1); 0-based indices; NaN where the original divides by zero."""
    b1 = next((p for p in range(len(onsets)) if onsets[p] >= 200), None)
    b2 = next((p for p in reversed(range(len(onsets))) if onsets[p] <= tmax - 25), None)
    if b1 is None or b2 is None or b2 < b1:
        return float("nan")
    e = []
    for compare in spikes:
        err = 0
        for p in range(b1, b2 + 1):
            t = onsets[p]
            if p != b2:
                a = [s for s in compare if s >= t and s < t + 25]
                b = [s for s in compare if s >= t + 25 and s < onsets[p + 1]]
            elif b2 == len(onsets) - 1:
                a = [s for s in compare if s >= t and s < tmax]
                b = []
            else:
                a = [s for s in compare if s >= t and s < onsets[p + 1]]
                b = [s for s in compare if s >= t + 25 and s < onsets[p + 1]]
            if len(a) == 0 or len(a) > 1:
                err += 1
            err += len(b)
        e.append(err / (b2 - b1 + 1))
    return sum(e) / len(e)


def _flat(spikes: list[list[float]]) -> tuple[np.ndarray, np.ndarray]:
    times = [t for cell in spikes for t in cell]
    cells = [c for c, cell in enumerate(spikes) for _ in cell]
    return np.array(times, dtype=np.float64), np.array(cells, dtype=np.int64)


def _dbsope(spikes: list[list[float]], onsets: list[float], tmax: float) -> float:
    return error_index(*_flat(spikes), np.array(onsets), tmax)


def _one_good_spike_each(onsets: list[float], skip: set[int] = frozenset()) -> list[list[float]]:
    """Every cell fires once, 5 ms after each pulse, except after the pulses in ``skip`` (a miss there)."""
    return [[t + 5.0 for i, t in enumerate(onsets) if i not in skip] for _ in range(N_CELLS)]


def test_pulse_exactly_at_200_ms_is_scored() -> None:
    """Pulses at 150, 200, 300 ms; every cell misses the 200-ms pulse: one error of two scored pulses per cell."""
    onsets, tmax = [150.0, 200.0, 300.0], 400.0
    spikes = _one_good_spike_each(onsets, skip={1})
    assert original_ei(spikes, onsets, tmax) == 0.5
    assert _dbsope(spikes, onsets, tmax) == 0.5
    grid = [15000 * 0.01, 20000 * 0.01, 30000 * 0.01]  # the same train as Recording.smc_onsets_ms holds it
    assert _dbsope(_one_good_spike_each(grid, skip={1}), grid, tmax) == 0.5


def test_pulse_just_before_200_ms_is_not_scored() -> None:
    onsets, tmax = [150.0, 199.99, 300.0], 400.0
    spikes = _one_good_spike_each(onsets, skip={1})
    assert original_ei(spikes, onsets, tmax) == 0.0 == _dbsope(spikes, onsets, tmax)


def test_pulse_exactly_at_tmax_minus_25_is_scored() -> None:
    """Pulses at 250, 375 ms, tmax = 400: the last one is scored (its A runs to tmax) and every cell misses it."""
    onsets, tmax = [250.0, 375.0], 400.0
    spikes = _one_good_spike_each(onsets, skip={1})
    assert original_ei(spikes, onsets, tmax) == 0.5
    assert _dbsope(spikes, onsets, tmax) == 0.5
    grid, tmax_grid = [25000 * 0.01, 37500 * 0.01], 40000 * 0.01
    assert _dbsope(_one_good_spike_each(grid, skip={1}), grid, tmax_grid) == 0.5


def test_pulse_just_after_tmax_minus_25_is_not_scored() -> None:
    onsets, tmax = [250.0, 375.01], 400.0
    spikes = _one_good_spike_each(onsets, skip={1})
    assert original_ei(spikes, onsets, tmax) == 0.0 == _dbsope(spikes, onsets, tmax)


def test_last_scored_pulse_with_later_pulses_uses_the_quirk() -> None:
    """b2 = the 360-ms pulse (the 390-ms one is after tmax − 25): its A runs to t_{p+1} = 390, B as usual."""
    onsets, tmax = [250.0, 360.0, 390.0], 400.0
    spikes = [[255.0, 362.0, 389.0]] + [[255.0, 365.0]] * (N_CELLS - 1)  # cell 0: 2 in A of b2, 1 of them in B
    want = original_ei(spikes, onsets, tmax)
    assert want == pytest.approx((2 / 2 + 0) / N_CELLS)
    assert _dbsope(spikes, onsets, tmax) == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("offset_ms", [0.0, 24.99, 25.0, 60.0])
def test_spikes_on_window_edges(offset_ms: float) -> None:
    """A spike exactly at t_p counts in A, exactly at t_p + 25 in B, exactly at t_{p+1} in the next pulse's A."""
    onsets, tmax = [200.0, 260.0, 320.0], 400.0
    spikes = [[200.0 + offset_ms] + [t + 5.0 for t in onsets[1:]] for _ in range(N_CELLS)]
    assert _dbsope(spikes, onsets, tmax) == pytest.approx(original_ei(spikes, onsets, tmax), rel=1e-12)


def _random_case(rng: np.random.Generator, i: int) -> tuple[list[list[float]], list[float], float]:
    steps = np.cumsum(rng.integers(2000, 12000, size=14))  # intervals 20-120 ms, in 0.01-ms steps
    if i % 2 == 0:  # a pulse exactly at 200 ms
        steps = steps - steps[np.argmin(np.abs(steps - 20000))] + 20000
    steps = steps[steps >= 0]
    if i % 4 < 2:  # tmax exactly 25 ms after a pulse
        tmax_steps = int(steps[rng.integers(len(steps) // 2, len(steps))]) + 2500
    else:
        tmax_steps = int(rng.integers(int(steps[-1]) // 2, int(steps[-1]) + 5000))
    spikes = []
    for _ in range(N_CELLS):
        near = [
            int(s) + int(d)
            for s in steps
            for d in rng.choice([0, 2500, rng.integers(0, 2500), rng.integers(2500, 6000)], size=rng.integers(0, 3))
        ]
        spikes.append(sorted(k * 0.01 for k in set(near)))
    return spikes, [int(s) * 0.01 for s in steps], tmax_steps * 0.01


def test_random_grid_trains_match_the_original_rule() -> None:
    rng = np.random.default_rng(2323)
    n_compared = n_at_200 = n_at_end = 0
    for i in range(N_TRAINS):
        spikes, onsets, tmax = _random_case(rng, i)
        want, got = original_ei(spikes, onsets, tmax), _dbsope(spikes, onsets, tmax)
        if np.isnan(want):
            assert np.isnan(got), f"train {i}: the original scores no pulse, dbsope gives {got}"
            continue
        assert got == pytest.approx(want, rel=1e-12, abs=1e-15), f"train {i}: dbsope {got} vs original {want}"
        n_compared += 1
        n_at_200 += 200.0 in onsets
        n_at_end += any(t == tmax - 25 for t in onsets)
    assert n_compared >= 250 and n_at_200 >= 100 and n_at_end >= 50, (n_compared, n_at_200, n_at_end)
