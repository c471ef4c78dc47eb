"""One step's arithmetic on Python floats (one env) or on numpy rows (a batch of envs), for code written once for both.

The single env steps on Python floats (with one or two entries, a numpy call
costs more than the arithmetic); the batched env steps N envs on arrays. Code
written once takes an :class:`Arithmetic` and calls its few branchy
operations; everything else (``+ - * /``, ``abs``, comparisons) is the same
on both, and numpy rounds as Python's floats do, so both give the same numbers
to the last bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

__all__ = ["ARRAYS", "FLOATS", "Arithmetic"]


class Arithmetic(NamedTuple):
    """The operations that branch on floats and select on arrays.

    Attributes
    ----------
    tanh : callable
        The C library's tanh (on arrays too: numpy's SIMD tanh differs in the last bit).
    unit : callable
        ``q`` clipped to [-1, 1].
    excess : callable
        ``(v, low, high)``: how far ``v`` lies outside [low, high] (0 inside).
    positive : callable
        ``max(v, 0)``.
    stops : callable
        ``(s, v, low, high) -> (s, v)``: inelastic end stops; hitting one kills the velocity into it.
    sin : callable
        The C library's sine (on arrays too, as ``tanh``).
    """

    tanh: Callable[[Any], Any]
    unit: Callable[[Any], Any]
    excess: Callable[[Any, Any, Any], Any]
    positive: Callable[[Any], Any]
    stops: Callable[[Any, Any, Any, Any], tuple[Any, Any]]
    sin: Callable[[Any], Any] = math.sin


def _stops(s: float, v: float, low: float, high: float) -> tuple[float, float]:
    if s < low:
        return low, (v if v > 0.0 else 0.0)
    if s > high:
        return high, (v if v < 0.0 else 0.0)
    return s, v


def _stops_array(
    s: NDArray[np.float64], v: NDArray[np.float64], low: Any, high: Any
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    below = s < low
    above = ~below & (s > high)
    s = np.where(below, low, np.where(above, high, s))
    return s, np.where(below, np.where(v > 0.0, v, 0.0), np.where(above, np.where(v < 0.0, v, 0.0), v))


def _tanh_array(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.fromiter(map(math.tanh, x.tolist()), dtype=np.float64, count=x.size)


def _sin_array(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.fromiter(map(math.sin, x.tolist()), dtype=np.float64, count=x.size)


FLOATS = Arithmetic(
    tanh=math.tanh,
    unit=lambda q: -1.0 if q < -1.0 else 1.0 if q > 1.0 else q,
    excess=lambda v, low, high: v - high if v > high else low - v if v < low else 0.0,
    positive=lambda v: v if v > 0.0 else 0.0,
    stops=_stops,
)
"""On Python floats: one env."""
ARRAYS = Arithmetic(
    tanh=_tanh_array,
    unit=lambda q: np.where(q < -1.0, -1.0, np.where(q > 1.0, 1.0, q)),
    excess=lambda v, low, high: np.where(v > high, v - high, np.where(v < low, low - v, 0.0)),
    positive=lambda v: np.where(v > 0.0, v, 0.0),
    stops=_stops_array,
    sin=_sin_array,
)
"""On numpy rows, one entry per env: a batch."""
