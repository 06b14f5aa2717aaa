"""Confidence intervals and comparisons of evaluation results (pure NumPy, no SciPy needed).

Every table of the project gives a mean with the half-width of its 95 % confidence interval:
Student's t over episodes (or over training seeds), ``t_{0.975, n-1} * s / sqrt(n)``. Two policies
run on the same seeds are compared episode by episode (:func:`paired_difference`), which removes
the traffic's own variance from the comparison.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

_T975 = {
    1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262,
    10: 2.228, 11: 2.201, 12: 2.179, 13: 2.160, 14: 2.145, 15: 2.131, 16: 2.120, 17: 2.110,
    18: 2.101, 19: 2.093, 20: 2.086, 21: 2.080, 22: 2.074, 23: 2.069, 24: 2.064, 25: 2.060,
    26: 2.056, 27: 2.052, 28: 2.048, 29: 2.045, 30: 2.042, 40: 2.021, 50: 2.009, 60: 2.000,
    80: 1.990, 100: 1.984, 120: 1.980,
}
"""Two-sided 95 % quantiles of Student's t by degrees of freedom (standard tables)."""


def t_quantile_975(dof: int) -> float:
    """``t_{0.975}`` with ``dof`` degrees of freedom: exact from the table up to 30, linear in
    ``1/dof`` between the tabulated values above (error below 0.001), the normal 1.960 beyond."""
    if dof < 1:
        raise ValueError(f"dof={dof} must be >= 1")
    if dof in _T975:
        return _T975[dof]
    keys = sorted(_T975)
    if dof > keys[-1]:
        lo, hi, t_lo, t_hi = keys[-1], math.inf, _T975[keys[-1]], 1.95996
    else:
        hi = next(k for k in keys if k > dof)
        lo = max(k for k in keys if k < dof)
        t_lo, t_hi = _T975[lo], _T975[hi]
    w = (1.0 / lo - 1.0 / dof) / (1.0 / lo - (0.0 if math.isinf(hi) else 1.0 / hi))
    return t_lo + w * (t_hi - t_lo)


def ci95(values: Sequence[float]) -> float:
    """Half-width of the 95 % confidence interval of the mean of ``values`` (0 for one value)."""
    array = np.asarray(values, dtype=float)
    if array.size < 2:
        return 0.0
    return float(t_quantile_975(array.size - 1) * array.std(ddof=1) / math.sqrt(array.size))


def mean_ci95(values: Sequence[float]) -> tuple[float, float]:
    """``(mean, ci95 half-width)`` of ``values``."""
    if len(values) == 0:
        raise ValueError("no values to average")
    return float(np.mean(np.asarray(values, dtype=float))), ci95(values)


def paired_difference(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """Mean and ci95 of ``a - b`` taken episode by episode (the same seeds, in the same order)."""
    if len(a) != len(b):
        raise ValueError(f"paired samples of different lengths: {len(a)} and {len(b)}")
    return mean_ci95(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))


def gap_share(value: float, floor: float, ceiling: float) -> float:
    """Share of the ``floor``-to-``ceiling`` gap that ``value`` closes: 0 at the floor (``sumo``),
    1 at the ceiling (``overpass``); negative below the floor. NaN when the gap is empty."""
    gap = ceiling - floor
    if gap == 0:
        return math.nan
    return (value - floor) / gap
