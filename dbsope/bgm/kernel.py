"""Build, load and call the compiled simulator kernel (kernel.c) through ctypes.

Why C and not numba: the model's cost is ≈ 330 exp() per network step (bgm.md §6). numba from PyPI has no SVML, so
its ``math.exp`` stays scalar (≈ 0.2 s per brain-second); gcc with ``#pragma omp declare simd`` on ``exp`` calls
glibc's vector exp (libmvec) across the lanes of a group of brains (kernel.c: brains as SIMD lanes). The C file is
one loop that reads like bgm.md; ctypes needs no build-time Python headers.

The shared library is built with gcc on first use (``make env`` triggers it at install time) into ``_build/`` beside
this file, or the user cache when the package directory is read-only. Its name carries the sha256 of the source and
flags, so an edited kernel.c is rebuilt, never silently stale. The default (float64) target is x86-64-v3 (AVX2)
wherever the CPU has it, so every such machine calls the same libmvec routine (``_ZGVdN4v_exp``) and gets
bit-identical results (``native``, i.e. AVX-512 here, measured no faster); other CPUs build for ``native``.
``DBSOPE_KERNEL_MARCH`` overrides the choice. ``precision="float32"`` is an opt-in second build of the same source
(float state, libmvec ``expf``, ``-march=native``): ≈ 3× faster, not bit-compatible with float64, so its artifacts
carry ``FLOAT32_VERSION``.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np

from dbsope.versions import FLOAT32, check_precision

SOURCE = Path(__file__).with_name("kernel.c")
ERR_OK = -1
ERR_SPIKE_OVERFLOW = -2
ERR_NO_MEMORY = -3


def _march() -> str:
    env = os.environ.get("DBSOPE_KERNEL_MARCH")
    if env:
        return env
    if platform.machine() not in ("x86_64", "AMD64"):
        return "native"
    return "x86-64-v3" if _X86_64_V3_FLAGS <= _cpu_flags() else "native"


_X86_64_V3_FLAGS = {"avx", "avx2", "fma", "bmi1", "bmi2", "f16c", "movbe"}


def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


FLOAT32_VERSION = FLOAT32
"""Simulator-version suffix for artifacts simulated with ``precision="float32"`` (``versions.SIMULATOR["bgm"]`` is
the float64 kernel's): a float32 run never shares a cache key with a float64 one."""


def compile_flags(precision: str = "float64") -> list[str]:
    """gcc flags of the kernel. float64 (the default) keeps every stored artifact's numbers: x86-64-v3 (AVX2)
    wherever the CPU has it, ``-ffp-contract=off``. float32 is opt-in and built for this CPU: ``-march=native``, on
    AVX-512 with 512-bit vectors (16 lanes: groups of 8 brains fill 5 vectors; measured faster than 8 lanes)."""
    base = ["-O3", "-fPIC", "-shared", "-fopenmp", "-fno-math-errno"]
    if check_precision(precision) == "float64":
        return [*base, "-ffp-contract=off", f"-march={_march()}"]
    wide = (
        platform.machine() in ("x86_64", "AMD64")
        and "avx512f" in _cpu_flags()
        and not os.environ.get("DBSOPE_KERNEL_MARCH")
    )
    march = os.environ.get("DBSOPE_KERNEL_MARCH", "native")
    vec = ["-mprefer-vector-width=512", "-DDBSOPE_VL=16"] if wide else ["-DDBSOPE_VL=8"]
    return [*base, f"-march={march}", "-fsingle-precision-constant", "-DDBSOPE_FLOAT32", *vec]


def _source_id(precision: str = "float64") -> str:
    h = hashlib.sha256(SOURCE.read_bytes())
    h.update(" ".join(compile_flags(precision)).encode())
    return h.hexdigest()[:16]


def _build_dirs() -> list[Path]:
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "dbsope" / "kernels"
    return [Path(__file__).with_name("_build"), cache]


def build(force: bool = False, precision: str = "float64") -> Path:
    """Compile kernel.c (if no up-to-date build exists) and return the shared library's path."""
    source_id = _source_id(precision)
    stem = "bgm_kernel" if precision == "float64" else f"bgm_kernel_{precision}"
    name = f"{stem}_{source_id}.so"
    for d in _build_dirs():
        if (d / name).exists() and not force:
            return d / name
    cc = os.environ.get("CC", "gcc")
    if shutil.which(cc) is None:
        raise RuntimeError(f"the simulator kernel needs a C compiler: {cc!r} not found (set CC or install gcc)")
    errors = []
    for d in _build_dirs():
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=".bgm_kernel.", suffix=".so", dir=d)
            os.close(fd)
        except OSError as e:
            errors.append(f"{d}: {e}")
            continue
        cmd = [cc, *compile_flags(precision), f'-DDBSOPE_SOURCE_ID="{source_id}"', str(SOURCE), "-o", tmp, "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            os.unlink(tmp)
            raise RuntimeError(f"building the simulator kernel failed:\n{' '.join(cmd)}\n{proc.stderr}")
        os.replace(tmp, d / name)
        for stale in d.glob(f"{stem}_*.so"):  # builds of older sources (a loaded library survives unlinking)
            if stale.name != name and stale.name[len(stem) + 1 :].count("_") == 0:
                stale.unlink(missing_ok=True)
        return d / name
    raise RuntimeError("no writable directory to build the simulator kernel in: " + "; ".join(errors))


_i64 = ctypes.c_int64
_ptr = ctypes.c_void_p


@lru_cache(maxsize=2)
def library(precision: str = "float64") -> ctypes.CDLL:
    lib = ctypes.CDLL(str(build(precision=precision)))
    lib.bgm_run.restype = _i64
    lib.bgm_run.argtypes = [
        _i64,
        _i64,
        _i64,
        ctypes.c_double,  # n_brains, n_steps, k0, dt
        _ptr,
        _ptr,  # state, iapp
        _ptr,
        _ptr,
        _ptr,  # smc_last, smc_on, smc_ptr
        _ptr,
        _ptr,
        _ptr,  # dbs_last, dbs_on, dbs_ptr
        ctypes.c_double,
        _i64,
        ctypes.c_double,
        _i64,  # smc_amp, smc_width, dbs_amp, dbs_width
        _ptr,
        _ptr,
        _i64,
        _i64,  # gpi_acc, gpi_out, n_blocks, block_steps
        _ptr,
        _ptr,
        _ptr,
        _i64,  # spk_step, spk_cell, spk_count, spk_cap
        _ptr,
        _i64,
        _ptr,  # rec_idx, n_rec, rec_out
        _ptr,
        ctypes.c_int,  # err, n_threads
    ]
    lib.dbsope_kernel_source_id.restype = ctypes.c_char_p
    if lib.dbsope_kernel_source_id().decode() != _source_id(precision):
        raise RuntimeError(
            "the loaded simulator kernel does not match kernel.c; rebuild with dbsope.bgm.kernel.build(force=True)"
        )
    return lib


def _p(a: np.ndarray, dtype: type, name: str) -> int:
    if a.dtype != dtype or not a.flags.c_contiguous or (not a.flags.writeable and name in _WRITTEN):
        raise TypeError(f"kernel argument {name} must be a C-contiguous writable {np.dtype(dtype)} array")
    return a.ctypes.data


_WRITTEN = {
    *("state", "smc_last", "dbs_last", "gpi_acc", "gpi_out"),
    *("spk_step", "spk_cell", "spk_count", "rec_out", "err"),
}


def default_threads() -> int:
    env = os.environ.get("DBSOPE_THREADS")
    return max(1, int(env)) if env else max(1, len(os.sched_getaffinity(0)))


def run(
    *,
    n_steps: int,
    k0: int,
    dt: float,
    state: np.ndarray,
    iapp: np.ndarray,
    smc_last: np.ndarray,
    smc_on: np.ndarray,
    smc_ptr: np.ndarray,
    dbs_last: np.ndarray,
    dbs_on: np.ndarray,
    dbs_ptr: np.ndarray,
    smc_amp: float,
    smc_width: int,
    dbs_amp: float,
    dbs_width: int,
    gpi_acc: np.ndarray,
    gpi_out: np.ndarray,
    block_steps: int,
    spk_step: np.ndarray,
    spk_cell: np.ndarray,
    spk_count: np.ndarray,
    rec_idx: np.ndarray,
    rec_out: np.ndarray,
    err: np.ndarray,
    n_threads: int | None = None,
    precision: str = "float64",
) -> None:
    """Advance every brain in place; the argument layout is bgm_run's in kernel.c (dbsope.bgm.batch builds it).
    ``precision="float32"`` runs the opt-in float32 kernel (state stays float64 between calls, float32 inside)."""
    n_brains = state.shape[0]
    lib = library(check_precision(precision)) if precision != "float64" else library()
    lib.bgm_run(
        n_brains,
        n_steps,
        k0,
        dt,
        _p(state, np.float64, "state"),
        _p(iapp, np.float64, "iapp"),
        _p(smc_last, np.int64, "smc_last"),
        _p(smc_on, np.int64, "smc_on"),
        _p(smc_ptr, np.int64, "smc_ptr"),
        _p(dbs_last, np.int64, "dbs_last"),
        _p(dbs_on, np.int64, "dbs_on"),
        _p(dbs_ptr, np.int64, "dbs_ptr"),
        smc_amp,
        smc_width,
        dbs_amp,
        dbs_width,
        _p(gpi_acc, np.float64, "gpi_acc"),
        _p(gpi_out, np.float32, "gpi_out"),
        gpi_out.shape[1],
        block_steps,
        _p(spk_step, np.int32, "spk_step"),
        _p(spk_cell, np.int16, "spk_cell"),
        _p(spk_count, np.int64, "spk_count"),
        spk_step.shape[1],
        _p(rec_idx, np.int32, "rec_idx"),
        rec_idx.shape[0],
        _p(rec_out, np.float32, "rec_out"),
        _p(err, np.int64, "err"),
        int(n_threads or default_threads()),
    )
