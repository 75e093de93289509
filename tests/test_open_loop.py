"""Open-loop policies follow the policy protocol with exact propensities (dbsope.policy, mdp.md §5)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from dbsope.agents import FixedPattern, NoStimulation, PeriodicFrequency, evenly_spaced_pattern
from dbsope.policy import DiscretePolicy, Policy, project_scores

STATES = np.zeros((4, 2, 20), dtype=np.float32)


def test_protocols() -> None:
    assert isinstance(PeriodicFrequency(45.0), DiscretePolicy)
    assert isinstance(NoStimulation(), DiscretePolicy)
    assert isinstance(FixedPattern(evenly_spaced_pattern()), Policy)


@pytest.mark.parametrize("freq_hz,index", [(0.0, 0), (45.0, 3), (90.0, 6), (180.0, 12)])
def test_periodic_frequency(freq_hz: float, index: int) -> None:
    pol = PeriodicFrequency(freq_hz)
    a, lp = pol.act(STATES, np.random.default_rng(0))
    assert a.tolist() == [index] * 4 and a.dtype == np.int64 and np.all(lp == 0.0)
    p = pol.probs(STATES)
    assert p.shape == (4, 13) and np.all(p.sum(axis=1) == 1.0) and np.all(p[:, index] == 1.0)
    np.testing.assert_array_equal(
        pol.log_prob(STATES, np.array([index, 0, index, 12])),
        [0.0, 0.0 if index == 0 else -np.inf, 0.0, 0.0 if index == 12 else -np.inf],
    )


def test_no_stimulation_is_zero_hz() -> None:
    assert NoStimulation().action == 0 and NoStimulation().freq_hz == 0.0


def test_evenly_spaced_pattern() -> None:
    p = evenly_spaced_pattern()
    assert p.shape == (200,) and p.sum() == 90 and p[0] == 1
    assert set(np.diff(np.flatnonzero(p)).tolist()) == {2, 3}  # 20-30 ms gaps: 45 Hz on the 10-ms grid
    with pytest.raises(ValueError, match="n_pulses"):
        evenly_spaced_pattern(201)


def test_fixed_pattern_deterministic() -> None:
    pat = evenly_spaced_pattern()
    pol = FixedPattern(pat, n_pulses=90)
    a, lp = pol.act(STATES, np.random.default_rng(0))
    assert a.shape == (4, 200) and a.dtype == np.float32 and np.all(lp == 0.0)
    np.testing.assert_array_equal(project_scores(a, 90), np.broadcast_to(pat, (4, 200)))
    other = a.copy()
    other[1, 0] = 0.5
    assert pol.log_prob(STATES, other).tolist() == [0.0, -np.inf, 0.0, 0.0]


def test_fixed_pattern_gaussian_density() -> None:
    pat = evenly_spaced_pattern()
    pol = FixedPattern(pat, sigma=0.1)
    a, lp = pol.act(STATES, np.random.default_rng(3))
    ref = scipy.stats.multivariate_normal(mean=pat.astype(float), cov=0.01 * np.eye(200)).logpdf(a.astype(float))
    np.testing.assert_allclose(lp, ref, rtol=1e-5)
    np.testing.assert_array_equal(project_scores(a, 90), np.broadcast_to(pat, (4, 200)))  # σ = 0.1 flips nothing
    b, _ = pol.act(STATES, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)  # same stream, same scores


def test_fixed_pattern_errors() -> None:
    with pytest.raises(ValueError, match="exactly n_pulses=90"):
        FixedPattern(evenly_spaced_pattern(89), n_pulses=90)
    with pytest.raises(ValueError, match="0/1"):
        FixedPattern(np.full(200, 0.5))
    with pytest.raises(ValueError, match="sigma"):
        FixedPattern(evenly_spaced_pattern(), sigma=-1.0)
    with pytest.raises(ValueError, match=r"shape \(B=4, 200\)"):
        FixedPattern(evenly_spaced_pattern()).log_prob(STATES, np.zeros((4, 199)))
    with pytest.raises(ValueError, match=r"states must have shape \(B, 2, l\)"):
        FixedPattern(evenly_spaced_pattern()).act(np.zeros((4, 20)), np.random.default_rng(0))
