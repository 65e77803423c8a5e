"""Summaries over independent trials or seeds, written once for the tools, the plots and the reports."""

from __future__ import annotations

import math

import numpy as np


def standard_error(x, axis: int = 0) -> np.ndarray | float:
    """s / √n along ``axis`` (sample standard deviation, ddof = 1); 0 with a single sample."""
    x = np.asarray(x, dtype=float)
    n = x.shape[axis]
    if n < 2:
        return np.zeros(np.delete(x.shape, axis)) if x.ndim > 1 else 0.0
    return x.std(axis=axis, ddof=1) / math.sqrt(n)


def mean_se(x) -> dict[str, float | int]:
    """{"mean", "se", "n"} of the finite values of ``x`` (se NaN with fewer than two, mean NaN with none)."""
    x = np.asarray(x, dtype=float).ravel()
    x = x[np.isfinite(x)]
    return {"mean": float(x.mean()) if len(x) else float("nan"),
            "se": float(standard_error(x)) if len(x) > 1 else float("nan"), "n": int(len(x))}


def welch_t(a, b) -> float:
    """Welch's t of mean(a) − mean(b): the difference over √(s_a²/n_a + s_b²/n_b) (NaN where both samples
    are constant)."""
    a, b = (np.asarray(x, dtype=float).ravel() for x in (a, b))
    spread = math.hypot(standard_error(a), standard_error(b))
    return float((a.mean() - b.mean()) / spread) if spread > 0 else float("nan")


def interquartile_mean(x) -> float:
    """IQM of the finite values of ``x``: the mean of what is left after cutting ⌊n/4⌋ values from
    each end of the sorted sample (the 25 % trimmed mean; Agarwal et al., NeurIPS 2021, recommend it
    over the mean for few seeds, as robust to outliers and less noisy than the median). NaN with none."""
    x = np.sort(np.asarray(x, dtype=float).ravel())
    x = x[np.isfinite(x)]
    if not len(x):
        return float("nan")
    cut = len(x) // 4
    return float(x[cut:len(x) - cut].mean())
