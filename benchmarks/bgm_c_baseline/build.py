"""Build and load the libraries ``benchmarks/bgm_speed.py`` runs beside the kernel.

``bgm_baseline.c`` (``-O3 -march=native -ffast-math``) is the C baseline; ``kernel_at(rev)`` builds the kernel.c
of a git revision with the kernel's own flags (the "before" of a speed change). Libraries land in ``build/``
beside this file under names carrying the sha256 of source and flags. All export the kernel's ABI (``bgm_run``),
so within ``use_library(lib)`` a ``dbsope.bgm.BrainBatch`` runs on them unchanged.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import subprocess
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from unittest import mock

from dbsope.bgm import kernel

HERE = Path(__file__).parent
BASELINE_SOURCE = HERE / "bgm_baseline.c"
BASELINE_FLAGS = ("-O3", "-march=native", "-ffast-math", "-fopenmp", "-fPIC", "-shared")


def compile_library(source: bytes, flags: Sequence[str], stem: str) -> Path:
    """Compile C ``source`` with gcc and ``flags`` unless an up-to-date build exists; return the library's path."""
    tag = hashlib.sha256(source + " ".join(flags).encode()).hexdigest()[:16]
    out = HERE / "build" / f"{stem}_{tag}.so"
    if out.exists():
        return out
    out.parent.mkdir(exist_ok=True)
    src = out.with_suffix(".c")
    src.write_bytes(source)
    fd, tmp = tempfile.mkstemp(prefix=f".{stem}.", suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = [os.environ.get("CC", "gcc"), *flags, str(src), "-o", tmp, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        raise RuntimeError(f"building {stem} failed:\n{' '.join(cmd)}\n{proc.stderr}")
    os.replace(tmp, out)
    return out


def load(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    lib.bgm_run.restype = kernel.library().bgm_run.restype
    lib.bgm_run.argtypes = kernel.library().bgm_run.argtypes
    return lib


def baseline_path() -> Path:
    return compile_library(BASELINE_SOURCE.read_bytes(), BASELINE_FLAGS, "bgm_baseline")


def kernel_at(rev: str) -> Path:
    """The simulator kernel of git revision ``rev``, built with the current kernel's flags."""
    root = Path(kernel.__file__).resolve().parents[2]
    source = subprocess.run(
        ["git", "show", f"{rev}:dbsope/bgm/kernel.c"], cwd=root, capture_output=True, check=True
    ).stdout
    flags = [*kernel.compile_flags(), f'-DDBSOPE_SOURCE_ID="{rev}"']
    return compile_library(source, flags, "bgm_kernel_before")


def exp_symbols(path: Path) -> list[str]:
    """The exp routines a built library calls (which libmvec variant ``-march`` gave gcc on this machine)."""
    proc = subprocess.run(["nm", "-D", str(path)], capture_output=True, text=True)
    return sorted(line.split()[-1] for line in proc.stdout.splitlines() if "exp" in line.split()[-1])


@contextlib.contextmanager
def use_library(lib: ctypes.CDLL | None) -> Iterator[None]:
    """Within the block, ``BrainBatch(impl="kernel")`` runs on ``lib`` (None: the kernel itself)."""
    if lib is None:
        yield
        return
    with mock.patch.object(kernel, "library", lambda *_: lib):
        yield
