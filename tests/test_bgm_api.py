"""Determinism, input validation, failure reporting and recording cost of dbsope.bgm (issue 2, must-show 4, 5)."""

from __future__ import annotations

import numpy as np
import pytest

from dbsope.bgm import BrainBatch, SimulationError
from dbsope.bgm.params import VAR_INDEX


def test_brain_alone_equals_brain_in_batch_of_64_and_any_thread_count() -> None:
    """Brain i of a seed is bit-identical alone, in a batch of 64, with 1 or 2 threads (seed 5, 150 ms, 130 Hz)."""
    big = BrainBatch.from_seed("pd", seed=5, n_brains=64, n_threads=2)
    rb = big.run(150.0, dbs_hz=130.0)
    for i in (0, 37, 63):
        alone = BrainBatch("pd", [np.random.SeedSequence(5, spawn_key=(i,))], n_threads=1)
        ra = alone.run(150.0, dbs_hz=130.0)
        np.testing.assert_array_equal(alone.state[0], big.state[i])
        np.testing.assert_array_equal(ra.spike_steps[0], rb.spike_steps[i])
        np.testing.assert_array_equal(ra.gpi_v_1khz[0], rb.gpi_v_1khz[i])
    one = BrainBatch.from_seed("pd", seed=5, n_brains=8, n_threads=1)
    one.run(150.0, dbs_hz=130.0)
    np.testing.assert_array_equal(one.state, big.state[:8])


def test_different_seeds_give_different_brains() -> None:
    a = BrainBatch.from_seed("pd", seed=1, n_brains=2)
    assert not np.array_equal(a.state[0], a.state[1])
    assert not np.array_equal(a.iapp[0], a.iapp[1])


@pytest.mark.parametrize(
    "make,message",
    [
        (lambda: BrainBatch.from_seed("parkinson", seed=0, n_brains=1), "condition must be one of"),
        (lambda: BrainBatch.from_seed("pd", seed=0, n_brains=0), "n_brains must be >= 1"),
        (lambda: BrainBatch("pd", []), "at least 1 brain"),
        (lambda: BrainBatch.from_seed("pd", seed=0, n_brains=1, impl="numba"), "impl must be one of"),
        (lambda: BrainBatch.from_seed("pd", seed=0, n_brains=1).run(0.0), "duration_ms must be > 0"),
        (lambda: BrainBatch.from_seed("pd", seed=0, n_brains=1).run(-5.0), "duration_ms must be > 0"),
        (
            lambda: BrainBatch.from_seed("pd", seed=0, n_brains=1).run(10.0, dbs_hz=1000.0),
            r"dbs_hz must be in \[0, 1000\)",
        ),
        (
            lambda: BrainBatch.from_seed("pd", seed=0, n_brains=1).run(10.0, dbs_hz=-1.0),
            r"dbs_hz must be in \[0, 1000\)",
        ),
        (
            lambda: BrainBatch.from_seed("pd", seed=0, n_brains=1).run(10.0, pulse_onsets_ms=[np.array([10.0])]),
            r"pulse_onsets_ms\[0\]",
        ),
        (
            lambda: BrainBatch.from_seed("pd", seed=0, n_brains=1).run(10.0, pulse_onsets_ms=[np.array([-1.0])]),
            r"pulse_onsets_ms\[0\]",
        ),
        (
            lambda: BrainBatch.from_seed("pd", seed=0, n_brains=2).run(10.0, pulse_onsets_ms=[np.array([1.0])]),
            "one array per brain",
        ),
        (lambda: BrainBatch.from_seed("pd", seed=0, n_brains=1).run(10.0, record_voltages=["gpx1"]), "record_voltages"),
    ],
)
def test_bad_input_is_a_clear_error(make, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=message):
        make()


@pytest.mark.parametrize("impl", ["kernel", "reference"])
def test_non_finite_state_names_brain_and_time(impl: str) -> None:
    sim = BrainBatch.from_seed("pd", seed=0, n_brains=3, impl=impl)
    sim.state[1, VAR_INDEX["stn_ca"], 4] = np.nan
    with pytest.raises(SimulationError, match=r"brain 1: state became non-finite by t = 1\.00 ms"):
        sim.run(2.0)


def test_recording_for_the_mdp_costs_at_most_100_kB_per_brain_second() -> None:
    """Issue 2, must-show 4: spikes + GPi 1 kHz + pulse onsets, the busiest case (PD + 180 Hz), 4 brains × 2 s."""
    sim = BrainBatch.from_seed("pd", seed=0, n_brains=4)
    rec = sim.run(2000.0, dbs_hz=180.0)
    per_brain_second = rec.nbytes() / 4 / 2.0
    assert per_brain_second <= 100e3, f"recording costs {per_brain_second / 1e3:.1f} kB per brain-second"


def test_full_rate_voltages_on_request() -> None:
    sim = BrainBatch.from_seed("healthy", seed=0, n_brains=2)
    rec = sim.run(5.0, record_voltages=["th0", "gpi9"])
    assert rec.voltages is not None and rec.voltages.shape == (2, 500, 2)
    assert rec.t_full_ms is not None and rec.t_full_ms[0] == pytest.approx(0.01)
    np.testing.assert_allclose(rec.voltages[:, -1, 0], sim.state[:, VAR_INDEX["th_v"], 0], atol=1e-4)
    np.testing.assert_allclose(rec.voltages[:, -1, 1], sim.state[:, VAR_INDEX["gpi_v"], 9], atol=1e-4)
