"""Edges of dbsope.bgm.stimulus (bgm.md §5) that its full mutation run (docs/mutation.md) showed untested by the
stimulus tests: ``pattern_onsets``, the arbitrary pulse onsets of pattern control, and its error messages."""

from __future__ import annotations

import re

import numpy as np
import pytest

from dbsope.bgm.params import DT_MS
from dbsope.bgm.stimulus import pattern_onsets


def test_pattern_onsets_are_absolute_step_indices() -> None:
    """Onsets in ms from the window start become k0 + round(onset / dt), sorted, as int64 (dt = 0.01 ms)."""
    got = pattern_onsets(np.array([2.5, 0.0, 99.99]), 100.0, 5000, brain=0)
    assert got.dtype == np.int64
    assert got.tolist() == [5000, 5250, 14999]


def test_float32_onsets_round_at_their_exact_value() -> None:
    """The float32 onset 75.305 is 75.30500030517578 ms: 7530.50003 steps, nearest step 7531 (float32 division
    would give exactly 7530.5 and round it to the even 7530)."""
    on = np.array([75.305], dtype=np.float32)
    assert float(on[0]) / DT_MS > 7530.5
    assert pattern_onsets(on, 100.0, 0, brain=0).tolist() == [7531]


def test_onsets_on_one_step_are_refused_naming_the_first_five() -> None:
    """Six pairs of onsets 0.004 ms apart (each pair one Euler step): 6 distinct of 12, the first five repeated
    steps listed in ms."""
    on = np.array([0.0, 0.004, 1.0, 1.004, 2.0, 2.004, 3.0, 3.004, 4.0, 4.004, 5.0, 5.004])
    msg = (
        f"pulse_onsets_ms[3]: onsets must be distinct Euler steps ({DT_MS} ms); 6 distinct of 12, repeated at "
        f"{[k * DT_MS for k in (0, 100, 200, 300, 400)]} ms"
    )
    with pytest.raises(ValueError, match="^" + re.escape(msg) + "$"):
        pattern_onsets(on, 10.0, 0, brain=3)


def test_only_the_repeated_steps_are_named() -> None:
    """Steps 100, 101 (adjacent, distinct) and 300 twice: only 300 (3 ms) is repeated."""
    on = np.array([1.0, 1.01, 3.0, 3.001])
    with pytest.raises(ValueError, match=re.escape(f"3 distinct of 4, repeated at {[300 * DT_MS]} ms")):
        pattern_onsets(on, 10.0, 0, brain=0)


@pytest.mark.parametrize("onsets", [np.array([-0.01]), np.array([10.0]), np.array([np.nan]), np.zeros((1, 1))])
def test_onsets_outside_the_window_are_refused(onsets: np.ndarray) -> None:
    msg = "pulse_onsets_ms[1]: onsets must be a 1-D array of times in [0, duration_ms=10.0) ms"
    with pytest.raises(ValueError, match="^" + re.escape(msg) + "$"):
        pattern_onsets(onsets, 10.0, 0, brain=1)


def test_periodic_dbs_hands_only_the_onsets_of_its_window() -> None:
    """100 Hz is a pulse every 1000 steps: the window [0, 999] holds only the pulse at 0 (the next one, at 1000,
    belongs to the next window), the window [0, 1000] both."""
    from dbsope.bgm.stimulus import PeriodicDBS

    assert PeriodicDBS().onsets(100.0, 0, 999).tolist() == [0]
    assert PeriodicDBS().onsets(100.0, 0, 1000).tolist() == [0, 1000]


def test_as_csr_when_the_first_brain_has_no_pulse() -> None:
    from dbsope.bgm.stimulus import as_csr

    flat, ptr = as_csr([np.zeros(0, dtype=np.int64), np.array([5, 7], dtype=np.int64)])
    assert flat.tolist() == [5, 7] and ptr.tolist() == [0, 0, 2]
