"""One set of floating-point kernels on every x86-64 CPU with AVX2, so that a fixed seed gives the same
numbers bit for bit on any such machine, not only on the one that ran it first.

NumPy and OpenBLAS choose their SIMD kernels when they load, by the CPU: on a CPU with AVX-512 they
run other code than on one with AVX2 only, whose sums and exponentials round differently in
the last bits, and a chaotic run (the crawler's gaits) then ends somewhere else. Measured with
``tools/numbers_check.py`` (48 fixed-seed runs, fingerprints recorded on an AVX2 CPU) on an AVX-512
CPU: 29 of 48 runs bit-identical as loaded, 43 with OpenBLAS's kernels pinned, 48 with NumPy's too.

``pin()`` runs first when npgpe is imported, before NumPy loads, and sets (where the user has not):

- ``OPENBLAS_CORETYPE=Haswell``: OpenBLAS's AVX2 kernels (its DYNAMIC_ARCH build picks by CPU);
- ``NPY_DISABLE_CPU_FEATURES``: NumPy's dispatched AVX-512 loops off (its AVX2 ones stay).

torch (the Stable-Baselines3 baselines) is left as it loads: with its own AVX2 kernels and MKL's
pinned the same way, one PPO run on the LQR was bit for bit the same twice on one AVX-512 CPU and
still not the number recorded on the other machine, so no pin of torch is claimed.

Child processes inherit the environment, so a run's workers, Ray's local workers and the tools'
subprocesses load the same kernels as the process that started them. It does nothing (and says so
in ``state()``) where it cannot hold for the whole process: NumPy already imported (a script that
imports numpy before npgpe keeps the CPU's own kernels, and so do its children), a CPU without AVX2
and FMA, or not x86-64 Linux. ``NPGPE_NATIVE_KERNELS=1`` leaves the CPU's own kernels on: faster
on the largest rungs of the cost ladder (docs/RESULTS.md), bit for bit only on the same kind of CPU.

Standard library only: it must run before anything that loads NumPy.
"""

from __future__ import annotations

import os
import platform
import sys
from importlib import metadata

OPT_OUT = "NPGPE_NATIVE_KERNELS"

#: NumPy ≥ 2.4 dispatches by x86-64 levels (X86_V3 = AVX2, X86_V4 = AVX-512); older releases by feature.
_NUMPY_AVX512 = {"new": "X86_V4 AVX512_ICL AVX512_SPR",
                 "old": "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL "
                        "AVX512_SPR"}

_state = "native"


def pinned_environment(numpy_version: str) -> dict[str, str]:
    """The variables that load the AVX2 kernels, for this NumPy release."""
    try:
        major, minor = (int(part) for part in numpy_version.split(".")[:2])
    except ValueError:
        major, minor = 2, 4
    return {"OPENBLAS_CORETYPE": "Haswell",
            "NPY_DISABLE_CPU_FEATURES": _NUMPY_AVX512["new" if (major, minor) >= (2, 4) else "old"]}


def cpu_has_avx2(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether the CPU runs AVX2 and FMA code (x86-64 Linux; False where it cannot tell)."""
    if sys.platform != "linux" or platform.machine() not in ("x86_64", "AMD64"):
        return False
    try:
        with open(cpuinfo, encoding="ascii", errors="replace") as file:
            for line in file:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return {"avx2", "fma"} <= flags
    except OSError:
        return False
    return False


def pin(environ=os.environ, numpy_loaded: bool | None = None, avx2: bool | None = None) -> str:
    """Set the AVX2 kernels' variables (those the user has not set) when they can hold for the whole
    process; return the state: "avx2" (pinned, here or by the parent), "native" or "native (why)"."""
    global _state
    if numpy_loaded is None:
        numpy_loaded = "numpy" in sys.modules
    try:
        wanted = pinned_environment(metadata.version("numpy"))
    except metadata.PackageNotFoundError:
        wanted = pinned_environment("2.4")
    if environ.get(OPT_OUT, "") not in ("", "0"):
        _state = f"native ({OPT_OUT})"
    elif all(environ.get(key) == value for key, value in wanted.items()):
        _state = "avx2"  # inherited from the process that started this one
    elif numpy_loaded:
        _state = "native (numpy was imported before npgpe)"
    elif not (cpu_has_avx2() if avx2 is None else avx2):
        _state = "native (no AVX2)"
    else:
        for key, value in wanted.items():
            environ.setdefault(key, value)
        _state = "avx2" if all(environ.get(key) == value for key, value in wanted.items()) else \
            "native (set by the user: " + ", ".join(f"{k}={environ[k]}" for k in wanted if environ[k] != wanted[k]) + ")"
    return _state


def state() -> str:
    """Which kernels this process loaded: "avx2" or "native (...)"; recorded in each run's versions."""
    return _state
