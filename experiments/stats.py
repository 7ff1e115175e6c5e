"""Summary statistics over seeds, shared by the experiment commands and the report."""

from __future__ import annotations

import numpy as np

__all__ = ["mean_ci"]


def mean_ci(values) -> tuple[float, float, int]:
    """``(mean, 95 % CI half-width, n)``; the half-width is NaN for fewer than 2 values."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    if v.size < 2:
        return float(v.mean()), float("nan"), 1
    from scipy import stats

    half = stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size)
    return float(v.mean()), float(half), int(v.size)
