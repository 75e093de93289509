"""A pinned regression digest of the simulator (issue 23, item 3).

This is a *pin*, not a fidelity check: the sha256 of one short run's output, recorded for the simulator's code
version ``dbsope.versions.SIMULATOR["bgm"]``. Any change of the kernel's numbers changes it. When a change is
intended, the simulator version is bumped (stored artifacts then miss, as they must) and the new digest is recorded
under the new version in ``PINS``; the test prints it. The run: 2 PD brains of seed 23, 150 ms without DBS then
50 ms at 130 Hz, kernel. Hashed: every spike's step and cell (int64) and the GPi 1-kHz trace rounded to 1e-3 mV
(rounding keeps the pin independent of float32 printing and last-bit differences of libm across machines).
"""

from __future__ import annotations

import hashlib

import numpy as np

from dbsope import versions
from dbsope.bgm import BrainBatch

PINS: dict[str, str] = {
    "2298872a98424e16": "156682c723331cf9f6abef51462ff2abecf5a3a1a955f4baa5afb04af5f8256e",
}
"""simulator version → sha256 of ``run_digest()``."""


def run_digest() -> str:
    sim = BrainBatch.from_seed("pd", seed=23, n_brains=2, impl="kernel")
    recs = [sim.run(150.0), sim.run(50.0, dbs_hz=130.0)]
    h = hashlib.sha256()
    for rec in recs:
        for b in range(rec.n_brains):
            h.update(np.ascontiguousarray(rec.spike_steps[b], dtype=np.int64).tobytes())
            h.update(np.ascontiguousarray(rec.spike_cells[b], dtype=np.int64).tobytes())
        gpi_mv_e3 = np.rint(rec.gpi_v_1khz.astype(np.float64) * 1000.0).astype(np.int64)
        h.update(np.ascontiguousarray(gpi_mv_e3).tobytes())
    return h.hexdigest()


def test_simulator_output_matches_the_pin_of_its_version() -> None:
    version = versions.SIMULATOR["bgm"]
    got = run_digest()
    assert version in PINS, (
        f"simulator version {version} has no pinned digest: record PINS[{version!r}] = {got!r} "
        "after checking the new outputs (fidelity tests) are intended"
    )
    assert got == PINS[version], (
        f"the simulator's output changed without a version bump: digest {got}, pinned {PINS[version]} for {version}. "
        "Bump versions.SIMULATOR['bgm'] if the change is intended (stored artifacts then miss) and pin the new digest"
    )
