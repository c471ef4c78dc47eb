"""One check the safety paths share: whether an array holds only finite numbers, fast on the short vectors of a step."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["all_finite"]


def all_finite(values: NDArray[np.float64]) -> bool:
    """Whether every entry is finite (no NaN, no inf).

    One Python sum in the common case (a fraction of numpy's dispatch on a
    vector of a few entries): NaN and inf propagate through it, and a sum of
    finite values that overflows (entries past 1e307) is checked entry by entry.
    Unlike a dot product it never warns.

    Parameters
    ----------
    values : ndarray

    Returns
    -------
    bool
    """
    items = values.ravel().tolist()
    return math.isfinite(sum(items)) or all(map(math.isfinite, items))
