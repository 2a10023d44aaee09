"""The environment every stage runs in, decided in one place (no numpy or torch imported here).

A stage's numbers must not depend on who launched it (a shell, ``dvc repro``, a Dask worker) nor,
on x86-64 with AVX2 or newer, on the CPU. :func:`stage_env` turns any caller's environment into
the stage's:

* **dropped**: glibc allocator settings (``MALLOC_*``, ``GLIBC_TUNABLES``). Dask's nanny puts
  ``MALLOC_TRIM_THRESHOLD_=65536`` into its workers' environment; a stage that inherits it
  returns freed memory to the kernel after every step and runs at half speed (10x the page
  faults, a third of its time in the kernel).
* **pinned** (:data:`PINNED`): one CPU thread per numeric library, and the code paths that the
  numeric libraries pick by CPU, so that an AVX-512 machine computes what an AVX2 one does:
  OpenBLAS (numpy's and scipy's BLAS/LAPACK: its kernel choice per CPU is what changed the
  simulated ZS0 tracks on another machine), numpy's own SIMD dispatch (AVX-512 groups off),
  ATen's vectorised kernels, oneDNN's ISA, and MKL's GEMM (conditional numerical reproducibility,
  its cross-vendor branch). Training also runs without oneDNN (:func:`pipeline.train.run.deterministic`).
  Off x86-64 (or without AVX2) only the thread and hash-seed settings are pinned: bit-identity across
  machines is then not claimed.

:func:`pin_stage` re-executes a stage started as a program (``python -m pipeline.stages.<name>``)
when its environment differs, before numpy or torch are imported: glibc reads its allocator
settings, and the libraries their dispatch settings, once at start-up. ``run.json`` records
:func:`pinned_settings`.
"""
from __future__ import annotations

import functools
import os
import platform
import sys
from collections.abc import Mapping

#: Variables removed from a stage's environment: exact names and prefixes.
DROPPED_PREFIXES: tuple[str, ...] = ("MALLOC_",)
DROPPED: tuple[str, ...] = ("GLIBC_TUNABLES",)

#: Set on every machine: single-threaded numeric libraries, a fixed hash seed.
THREADS: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "PYTHONHASHSEED": "0",
}

#: Set on x86-64 with AVX2 and FMA: the numeric code paths of an AVX2 machine, whatever the CPU.
X86_AVX2: dict[str, str] = {
    "OPENBLAS_CORETYPE": "Haswell",  # numpy's and scipy's OpenBLAS kernels (DYNAMIC_ARCH)
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",  # numpy >= 2.4 dispatch groups above AVX2
    "ATEN_CPU_CAPABILITY": "avx2",  # torch's vectorised CPU kernels
    "ONEDNN_MAX_CPU_ISA": "AVX2",  # torch's oneDNN (mkldnn) convolutions
    "DNNL_MAX_CPU_ISA": "AVX2",  # the same, oneDNN's older name
    # MKL's conditional numerical reproducibility branch (torch's GEMM): SSE2 without the approximate
    # reciprocals, the branch Intel gives for Intel and non-Intel CPUs alike (its AVX2 branch is Intel-only: on an
    # AMD EPYC, MKL_CBWR=AVX2 ran MKL's automatic branch and every training number differed from an Intel Xeon's)
    "MKL_CBWR": "COMPATIBLE",
}


@functools.cache
def _cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def cpu_pinnable() -> bool:
    """Whether this machine gets :data:`X86_AVX2` (x86-64 with AVX2 and FMA)."""
    return platform.machine().lower() in ("x86_64", "amd64") and {"avx2", "fma"} <= _cpu_flags()


def pinned() -> dict[str, str]:
    """The variables a stage gets on this machine, with their values."""
    return {**THREADS, **(X86_AVX2 if cpu_pinnable() else {})}


def stage_env(env: Mapping[str, str]) -> dict[str, str]:
    """``env`` with the allocator settings dropped and :func:`pinned` set (a new dict)."""
    out = {k: v for k, v in env.items() if k not in DROPPED and not k.startswith(DROPPED_PREFIXES)}
    out.update(pinned())
    return out


def pinned_settings() -> dict[str, str | None]:
    """What this process runs with, for ``run.json``: every pinned variable and any allocator
    setting (None where unset), plus whether the CPU pins apply here."""
    names = sorted({*THREADS, *X86_AVX2, *DROPPED,
                    *(k for k in os.environ if k.startswith(DROPPED_PREFIXES))})
    return {"cpu_pinned": "yes" if cpu_pinnable() else "no (not x86-64 with AVX2)",
            **{k: os.environ.get(k) for k in names}}


def pin_stage(module: str) -> None:
    """:func:`pin_process` when ``module`` runs as ``__main__`` (``python -m pipeline.stages.<name>``);
    a no-op on import (tests; ``h2c-stage`` pins in its own callback)."""
    if module == "__main__":
        pin_process()


def pin_process() -> None:
    """Re-execute this process, the same command line, in :func:`stage_env` when its environment
    differs; a no-op once it is right."""
    env = stage_env(os.environ)
    if env == dict(os.environ):
        return
    argv = list(getattr(sys, "orig_argv", None) or [sys.executable, *sys.argv])
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *argv[1:]], env)
