"""One LLVM per process: keep triton out where Mesa's has been loaded.

Mesa's OpenGL (dm_control's renderer with ``MUJOCO_GL=egl`` or ``osmesa`` on a machine without a GPU
driver: llvmpipe) loads the system's libLLVM when ``npgpe`` imports dm_control. triton, which
``torch._dynamo`` imports at the first optimizer step, carries its own LLVM, and the two in one
process segfault there (measured: torch 2.14.1 from PyPI, triton 3.8.0, Debian 12's libLLVM-15,
``MUJOCO_GL=egl``: ``import npgpe`` then any torch optimizer step). Training on the CPU never needs
triton (it compiles GPU kernels), so the project's torch entry points (``npgpe.integrations.sb3``,
tools/sb3_baselines.py) call :func:`keep_triton_out` first: where libLLVM is loaded and triton is
not, triton is marked absent and torch goes on without it.
"""

from __future__ import annotations

import sys
from pathlib import Path

MAPS = Path("/proc/self/maps")  # the libraries mapped into this process (Linux)


def llvm_loaded(maps: Path = MAPS) -> bool:
    """Whether a system libLLVM is mapped into this process (False where /proc cannot say)."""
    try:
        return "/libLLVM" in maps.read_text()
    except OSError:
        return False


def keep_triton_out() -> bool:
    """Mark triton absent (``sys.modules["triton"] = None``: ``import triton`` raises ImportError) if
    libLLVM is loaded and triton is not yet imported; True if it did so."""
    if "triton" in sys.modules or not llvm_loaded():
        return False
    sys.modules["triton"] = None
    return True
