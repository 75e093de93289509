"""Code versions of the stored artifacts: one literal per stage (docs/architecture.md §Versions).

An artifact's cache key hashes its kind, its config and its code version (``dbsope.config.config_hash``). The code
version names what the artifact's numbers depend on beyond the config. It is semantic: bump the literal (any new
string) when an edit changes what the stage computes; an edit that changes nothing computed (documentation, error
messages, a refactor) keeps it, so the stored artifacts in ``data/`` stay valid. The values below are the ones the
stored paper-profile artifacts were made with; ``tests/test_versions.py`` checks that every artifact in ``data/``
carries one of them and is found under the key the code derives.

The simulator is guarded twice: ``SIMULATOR_SOURCES_DIGEST`` records the sha256 of the sources behind each
simulator version, and a test fails when those sources change until either the version is bumped (outputs change)
or the new digest is recorded as output-neutral.
"""

from __future__ import annotations

from collections.abc import Callable

BASE = "0.1.0"
"""Prefix of every stored code version, and the version of the stages without one of their own (controllers,
their evaluation, metrics). Deliberately not ``dbsope.__version__``: a release does not orphan stored artifacts."""

SIMULATOR: dict[str, str] = {"bgm": "2298872a98424e16", "synthetic": "bbe93afb1209e358"}
"""Version of each simulator ("bgm", the basal-ganglia model; "synthetic", the smoke stand-in) together with the
biomarker, state and reward code every simulated artifact depends on."""

SIMULATOR_SOURCES: dict[str, tuple[str, ...]] = {
    "bgm": ("bgm/params.py", "bgm/stimulus.py", "bgm/batch.py", "bgm/kernel.py", "bgm/kernel.c", "bgm/reference.py"),
    "synthetic": ("envs/synthetic.py",),
}
STATE_SOURCES: tuple[str, ...] = ("bgm/biomarkers.py", "envs/state.py", "envs/rewards.py")
"""Sources (under ``dbsope/``) behind every simulated artifact, whatever the simulator."""

SIMULATOR_SOURCES_DIGEST: dict[str, dict[str, tuple[str, ...]]] = {
    "bgm": {
        "2298872a98424e16": (
            "5a768ef4dd1e9f8305db85565f2ebb08adf47dafbce9861cb1a48e3bee33998b",
            "7beedc8e470b704a4f3407163cc18c18d0d75f07498e8dd48bfc0ee39fcd62e8",  # input validation (issue 18)
            "aaa003b768e1800c42c384b79c1fa46c245034b7019b8d2edbec92a0eacf37ee",  # docs/ reference in kernel.c
            # brains as SIMD lanes, opt-in float32 (issue 21): float64 bit-identical, pinned by
            # tests/test_bgm_kernel_identity.py
            "23cac6746352af2a20e4ae4c104f97f80952282bbde42e3cfc8ed3c890d3d08c",
            # ruff format of the Python sources and two renamed locals (issue 17): no code change
            "fdc1479bec8b378efc8de4374c5c13c09e23d98a949423c6f988f8a757458c84",
            # one precision check and constant, in versions.py (no code path changed)
            "1e18e3130fc0221ef7e78a996f092d78b3bfaa58ac1240799f343cf86be31117",
        )
    },
    "synthetic": {
        "bbe93afb1209e358": (
            "36ea6aaf36466b565733c93575848acc338338b3dc74b8309df488dfd18a39cc",
            "2ba41541da0cebdf500b23a4b859be85f8ec6c67b48bfa064df2da11588b04a6",
            "b6b0059c610fa15c153191a1bc3e7c71bea3e8952db6ab4c45a3a08d5d328957",  # ruff format (issue 17)
        )
    },  # reward-config validation
}
"""simulator → version → the source digests (``dbsope.envs.fingerprint.simulator_sources_digest``) known to give
that version's outputs. Add a digest here only for an edit that provably changes no simulated number."""

FLOAT32 = "f32.1"
"""Suffix of the simulator version of artifacts simulated with the opt-in float32 kernel
(``EnvConfig.precision="float32"``; equal to ``dbsope.bgm.kernel.FLOAT32_VERSION``): float32 and float64 artifacts
never share a code version. The float64 default has no suffix, so every stored artifact keeps its version."""

PRECISIONS: tuple[str, ...] = ("float64", "float32")


def check_precision(precision: object) -> str:
    """``precision`` itself if it is one of ``PRECISIONS``, else a ValueError naming it and the allowed values."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    return str(precision)


OPE_SIMULATION_STAGE = "ope1"
"""Experiment 5.1's simulated stages (behaviour data, ground truth), on top of the simulator's version."""

ALGORITHM1 = "fa88bcb11ea3ff38"
"""The Algorithm 1 loop (``dbsope.experiments.ope_rl``), on top of the simulator's version."""

ESTIMATOR_STAGE = "est1"
ESTIMATORS: dict[str, str] = {
    "dlmdp": "src.8703a427f705",
    "is": "src.d0b9250f28a5",
    "deis": "batched1",
    "fqe": "batched2",
    "feedforward": "src.4182279b4cb0",
    "tpdis": "tpdis.1",
    "dlmdp_plus": "plus2",
}
"""Experiment 5.1 estimator families (``dbsope.experiments.ope_estimates``). The stored values are the sha256
prefixes of the sources as they were when the paper-profile estimates were made; from now on they are bumped by
hand ("deis", "fqe": "batched1", the 20 targets fitted side by side, issue 21; "fqe": "batched2", π's actions drawn
from its distribution with float32 noise, not act's draws, issue 21)."""


DLMDP_DIAGNOSIS = "diag1"
"""The Fig. 8 diagnosis fits of the paper's DL-MDP on stored behaviour data (``dbsope.experiments.ope_diagnosis``)."""


def simulated(simulator: str, precision: str = "float64") -> str:
    """The code version of an artifact simulated with ``simulator`` ("bgm" or "synthetic") at ``precision``
    ("float64", the default, or "float32": ``+FLOAT32`` appended)."""
    if simulator not in SIMULATOR:
        raise ValueError(f"simulator must be one of {sorted(SIMULATOR)}, got {simulator!r}")
    check_precision(precision)
    suffix = f"+{FLOAT32}" if precision == "float32" else ""
    return f"{BASE}+sim.{SIMULATOR[simulator]}{suffix}"


def estimator(family: str) -> str:
    """The code version of an Experiment 5.1 estimate artifact of ``family``."""
    if family not in ESTIMATORS:
        raise ValueError(f"estimator family must be one of {sorted(ESTIMATORS)}, got {family!r}")
    return f"{BASE}+{ESTIMATOR_STAGE}+{ESTIMATORS[family]}"


def base() -> str:
    """The code version of the stages without one of their own (controllers, their evaluation, metric tables)."""
    return BASE


def dlmdp_diagnosis() -> str:
    """The code version of the Fig. 8 diagnosis fits (``dbsope.experiments.ope_diagnosis``)."""
    return f"{BASE}+{DLMDP_DIAGNOSIS}"


def ope_simulation(simulator: str, precision: str = "float64") -> str:
    """The code version of Experiment 5.1's simulated stages (behaviour data, ground truth)."""
    return f"{simulated(simulator, precision)}+{OPE_SIMULATION_STAGE}"


def algorithm1(simulator: str, precision: str = "float64") -> str:
    """The code version of an Algorithm 1 run (``dbsope.experiments.ope_rl``)."""
    return f"{simulated(simulator, precision)}+alg1.{ALGORITHM1}"


ARTIFACT_VERSIONS: dict[str, Callable[..., str]] = {
    "rl_checkpoint": base,
    "rl_evaluation": base,
    "ope_metrics": base,
    "xi_beta_calibration": simulated,
    "open_loop_biomarkers": simulated,
    "closed_loop_biomarkers": simulated,
    "rollout_chunk": simulated,
    "ope_behaviour_data": ope_simulation,
    "ope_ground_truth": ope_simulation,
    "ope_rl_run": algorithm1,
    "ope_estimates": estimator,
    "dlmdp_diagnosis": dlmdp_diagnosis,
    "pattern_search_iteration": simulated,
    "pattern_search_validation": simulated,
}
"""Every artifact kind the package writes → the function of its code version; its arguments are what the version
depends on: nothing (``base``), the simulator ("bgm", "synthetic") and its precision, or the estimator family."""

_SIMULATED_ARGUMENTS = tuple((s, p) for s in SIMULATOR for p in PRECISIONS)
VERSION_ARGUMENTS: dict[Callable[..., str], tuple[tuple[str, ...], ...]] = {
    base: ((),),
    dlmdp_diagnosis: ((),),
    simulated: _SIMULATED_ARGUMENTS,
    ope_simulation: _SIMULATED_ARGUMENTS,
    algorithm1: _SIMULATED_ARGUMENTS,
    estimator: tuple((f,) for f in ESTIMATORS),
}
"""The arguments each version function takes, for the versions the code can produce."""


def artifact_version(kind: str, *args: str) -> str:
    """The code version of an artifact of ``kind`` (``ARTIFACT_VERSIONS``)."""
    if kind not in ARTIFACT_VERSIONS:
        raise ValueError(f"artifact kind must be one of {sorted(ARTIFACT_VERSIONS)}, got {kind!r}")
    return ARTIFACT_VERSIONS[kind](*args)


def known_versions(kind: str) -> set[str]:
    """Every code version the code can produce for artifacts of ``kind``."""
    fn = ARTIFACT_VERSIONS[kind]
    return {fn(*a) for a in VERSION_ARGUMENTS[fn]}
