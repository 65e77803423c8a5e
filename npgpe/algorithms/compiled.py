"""Compiled kernels for the large controllers (numba, optional: ``pip install -e ".[fast]"``).

Eq. (5) in numpy is a running sum over C's n rows, one vector addition per row: at n = 840 (Ant's
linear policy) those n calls cost more than the arithmetic. The kernel here does the same arithmetic
in the same order in one pass over C (read once, g written once, the running sum T held in one row
of n numbers); the GPOMDP update (z̃ and θ, Algorithm 1's lines 6 and 7) is one pass over θ's d
numbers where numpy makes five. Their results are the numpy path's bit for bit (tests/algorithms/test_compiled.py)
and a run gives the same numbers with or without numba (for finite inputs: NaN payloads may differ,
and the kernels raise no floating-point warnings). Shapes are checked by the callers, which take the
numpy path for anything but the layouts below. The numpy code in ``distributions`` stays the
reference and the path taken where numba is not installed, for small n (where it is already fast and
a compile would cost more than it saves), or with ``NPGPE_COMPILED=0``.
"""

from __future__ import annotations

import os

import numpy as np

#: Controllers with fewer parameters use the numpy path (no compile; microseconds per step already).
COMPILED_FROM = 32

try:
    if os.environ.get("NPGPE_COMPILED", "1") == "0":
        raise ImportError("NPGPE_COMPILED=0")
    import numba
except ImportError:
    numba = None


def _jit(function):
    """numba's nopython compile, cached on disk where numba can write its cache (else compiled per process)."""
    options = {"fastmath": False, "boundscheck": False, "nogil": True}
    try:
        return numba.njit(cache=True, **options)(function)
    except RuntimeError:  # "cannot cache function ...: no locator available" (no writable cache directory)
        return numba.njit(cache=False, **options)(function)


def available() -> bool:
    """Whether the compiled kernels can be used in this process."""
    return numba is not None


if numba is not None:
    @_jit
    def natural_cholesky_gradient_row(xi, packed, c_xi, out, running):  # pragma: no cover (compiled)
        """``distributions.natural_cholesky_gradient`` for one trial: ξ (n,), C packed (n(n+1)/2,); Cᵀξ
        into ``c_xi`` (n,) and eq. (5) into ``out`` (n(n+1)/2,); ``running`` (n,) is workspace. All
        contiguous (row slices as 1-D arrays are what lets the inner loop run in SIMD).

        Row i from the last up: T_ij = ξ_i C_ij + T_{i+1,j} (j > i), T_ii = ξ_i C_ii, and
        g_ij = ξ_i T_ij − ½(ξ_i² + 1) C_ij; T_0 = Cᵀξ.
        """
        n = xi.shape[0]
        for i in range(n - 1, -1, -1):
            start = i * n - i * (i - 1) // 2
            x = xi[i]
            decay = 0.5 * (x * x + 1.0)
            c = packed[start]
            t = x * c
            running[i] = t
            out[start] = x * t - decay * c
            row, out_row, tail = packed[start + 1:start + n - i], out[start + 1:start + n - i], running[i + 1:]
            for j in range(n - i - 1):
                c = row[j]
                t = x * c + tail[j]
                tail[j] = t
                out_row[j] = x * t - decay * c
        c_xi[:] = running

    @_jit
    def gpomdp_step(theta, trace, eligibility, beta, advantage, step_sizes, new_theta, new_trace):  # pragma: no cover
        """``GPOMDP.reinforce``'s arithmetic for a baseline of one number per trial, in one pass:
        z̃' = β z̃ + g and θ' = θ + ((r − b) α_i) z̃' into ``new_trace`` and ``new_theta``; whether
        every entry of θ' is finite (the caller re-checks θ' the numpy way, after the exploration
        floor, when it is not)."""
        finite = True
        trials, d = theta.shape
        for k in range(trials):
            a = advantage[k]
            for i in range(d):
                t = trace[k, i] * beta + eligibility[k, i]
                new_trace[k, i] = t
                x = theta[k, i] + (a * step_sizes[i]) * t
                new_theta[k, i] = x
                finite &= np.isfinite(x)  # a non-finite z̃' makes θ' non-finite too (0 · inf is NaN)
        return finite
else:
    natural_cholesky_gradient_row = gpomdp_step = None
