"""The default kernel is bit-identical to the kernel that made every stored artifact (issue 21, item 1).

``PINS`` holds, per brain, the sha256 of everything a run returns, bit for bit: spike steps and cells, the GPi
1-kHz trace (float32 bytes), recorded full-rate voltages (float32 bytes) and the final float64 state. They were
recorded from main's kernel (commit ae2fd83, 12 padded lanes per nucleus, one brain per OpenMP iteration) before the
kernel was re-laid out with brains as SIMD lanes, on this project's x86-64-v3 build (libmvec ``_ZGVdN4v_exp``). The
protocol mixes what the stages do: 9 PD brains of seed 5 with a different periodic DBS frequency each (0 to 180 Hz)
for 120 ms, then arbitrary pulse onsets for 60 ms, then 20 ms with voltages recorded; 5 healthy brains of seed 6 for
100 ms. Brain ``i`` must give its pin whatever the batch size (1, 3, 8, 9: full and partial SIMD groups) and thread
count. The pins hold for the default ``x86-64-v3`` target only (another ``DBSOPE_KERNEL_MARCH`` or a non-AVX2 CPU
calls another exp); there the tests are skipped. A second test recomputes part of a stored paper-profile artifact
(``open_loop_biomarkers``, made by main's kernel) and compares it bit for bit.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from dbsope.bgm import BrainBatch, kernel

PD_DBS_HZ = np.array([0.0, 130.0, 45.0, 180.0, 60.0, 0.0, 100.0, 20.0, 150.0])
PINS: dict[str, tuple[str, ...]] = {
    "pd": (
        "b356d0dd20c00c742c38a4e44714f801f125635f5040775d55d4d8dd2fb908c6",
        "a1f888ba4f39888880498b738deb0003750f23beee98c0a74b22f36847bb813c",
        "6b3c18d9ac502c29fcecb8299025d882f2f197170566a3bf9e2174690cbb5642",
        "36a488d80d5ec80661a5d0608814b919c7123257f8557517a223c097f2d4ba14",
        "b1311bcd864f8a4a6628662fbeb44a718704388711d834c7602697b645306e4f",
        "83d5e3cc4904484a8b35240533bb53f746c5558ce4015b09104e376cefe113d4",
        "f74d310201407088164b4e3ac1efa6a3ae3826c92015523873c5b6843fcf629a",
        "402887f7a03ba288909fb659d1f9b83d729c63caaa5aa2689a611b5ff57a8e11",
        "9ee9c43d27126755333048337632083d6b1a12acfff4a97d9af279322dcfe907",
    ),
    "healthy": (
        "a1d3df3ffa6d1132aee329b1fd1faef6e4c0e947c2fefd2853134de2a45a7555",
        "1acb9df9a9bc447097ea10e9bd27f101d2280eb0c1372006044b5a432ef5b50b",
        "0397495237ea0f8511d3d4f3b14fcde1e1f4c5bde642c6b0512aa634ab79c30e",
        "32bb4f0806f25eac37482112132d243bd4f298b860c3604d2b22bf86f9fe7e2d",
        "63738f090ea70e5c37be91a1857a870806c63272868a6defb22b13831d3c1cbc",
    ),
}
"""condition → per-brain sha256 of ``brain_digests`` (recorded from main's kernel)."""

pytestmark = pytest.mark.skipif(kernel._march() != "x86-64-v3", reason="pins recorded for the x86-64-v3 build")


def brain_digests(condition: str, n_brains: int, n_threads: int = 1) -> list[str]:
    """Per-brain sha256 over every output of the pinned protocol (module docstring)."""
    hs = [hashlib.sha256() for _ in range(n_brains)]
    if condition == "pd":
        sim = BrainBatch.from_seed("pd", seed=5, n_brains=n_brains, n_threads=n_threads)
        onsets = [np.arange(0.37 * b, 60.0, 6.1 + b) for b in range(n_brains)]
        recs = [
            sim.run(120.0, dbs_hz=PD_DBS_HZ[:n_brains]),
            sim.run(60.0, pulse_onsets_ms=onsets),
            sim.run(20.0, dbs_hz=130.0, record_voltages=["th0", "stn3", "gpe9", "gpi5"]),
        ]
    else:
        sim = BrainBatch.from_seed("healthy", seed=6, n_brains=n_brains, n_threads=n_threads)
        recs = [sim.run(100.0)]
    for rec in recs:
        for b, h in enumerate(hs):
            h.update(rec.spike_steps[b].astype(np.int64).tobytes())
            h.update(rec.spike_cells[b].astype(np.int64).tobytes())
            h.update(np.ascontiguousarray(rec.gpi_v_1khz[b]).tobytes())
            if rec.voltages is not None:
                h.update(np.ascontiguousarray(rec.voltages[b]).tobytes())
    for b, h in enumerate(hs):
        h.update(np.ascontiguousarray(sim.state[b]).tobytes())
    return [h.hexdigest() for h in hs]


@pytest.mark.parametrize(
    "condition,n_brains,n_threads",
    [("pd", 9, 1), ("pd", 9, 2), ("pd", 8, 2), ("pd", 3, 1), ("pd", 1, 1), ("healthy", 5, 1), ("healthy", 2, 2)],
)
def test_default_kernel_is_bit_identical_to_mains(condition: str, n_brains: int, n_threads: int) -> None:
    got = brain_digests(condition, n_brains, n_threads)
    want = PINS[condition][:n_brains]
    bad = [b for b in range(n_brains) if got[b] != want[b]]
    assert not bad, (
        f"{condition}: brains {bad} of a batch of {n_brains} ({n_threads} threads) differ from main's kernel"
    )


@pytest.mark.parametrize("key,condition,dbs_hz", [("pd_130hz", "pd", 130.0), ("healthy", "healthy", 0.0)])
def test_stored_open_loop_artifact_is_recomputed_bit_for_bit(key: str, condition: str, dbs_hz: float) -> None:
    """The stored paper-profile ``open_loop_biomarkers`` artifact (Figs. 5-6; main's kernel, 8 brains × 11 windows of
    2 s) against a recomputation on this kernel: brains 0-1, the warm-up window and the first two DBS windows, every
    float32 biomarker state bit for bit (12 simulated brain-seconds)."""
    from dbsope import cache, paths, versions
    from dbsope.envs.core import EnvConfig
    from dbsope.envs.open_loop import run_open_loop
    from dbsope.experiments.open_loop_runs import FIG_PROFILES, OpenLoopFigConfig

    cfg = OpenLoopFigConfig(**FIG_PROFILES["paper"])
    try:
        art = cache.load("open_loop_biomarkers", cfg, paths.repo_root() / "data", versions.simulated("bgm"))
    except cache.CacheMiss:
        pytest.skip("the paper-profile open_loop_biomarkers artifact is not in data/")
    stored = art.arrays("runs.npz")
    env_cfg = EnvConfig(window_ms=cfg.window_ms, state_period_ms=cfg.state_period_ms, impl=cfg.impl)
    got = run_open_loop(env_cfg, condition, dbs_hz, n_brains=2, n_windows=2, seed=cfg.seed)
    np.testing.assert_array_equal(got.seeds, stored[f"{key}.seeds"][:2])
    np.testing.assert_array_equal(got.warmup_states, stored[f"{key}.warmup_states"][:2])
    np.testing.assert_array_equal(got.states, stored[f"{key}.states"][:2, :2])


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_a_failing_brain_leaves_its_group_mates_untouched(precision: str) -> None:
    """Brain 1 of a group of 4 (8 in float32) turns non-finite: the error names it, the others advance exactly as
    in a batch without the fault, and its own state is left as it was before the call."""
    from dbsope.bgm import SimulationError
    from dbsope.bgm.params import VAR_INDEX

    n = 4 if precision == "float64" else 8
    clean = BrainBatch.from_seed("pd", seed=2, n_brains=n, n_threads=1, precision=precision)
    bad = BrainBatch.from_seed("pd", seed=2, n_brains=n, n_threads=1, precision=precision)
    bad.state[1, VAR_INDEX["stn_ca"], 4] = np.nan
    before = bad.state[1].copy()
    clean.run(3.0)
    with pytest.raises(SimulationError, match=r"brain 1: state became non-finite by t = 1\.00 ms"):
        bad.run(3.0)
    others = [b for b in range(n) if b != 1]
    np.testing.assert_array_equal(bad.state[others], clean.state[others])
    np.testing.assert_array_equal(bad.state[1], before)
