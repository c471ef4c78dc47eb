"""Argument checks with one message style: the argument's name, what it must be, and what it got.

Numbers arrive from users, command lines and config files as ``"0.1"``,
``[1, 2]`` or ``None``; numpy's and Python's own errors for those name
neither the argument nor the fix.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["array", "number", "shown"]


def _got(value: Any) -> str:
    return f"{type(value).__name__} {shown(value)}"


def shown(value: Any) -> str:
    """``repr(value)``, but an integer of hundreds of digits as its size (a message stays one line).

    Parameters
    ----------
    value : object

    Returns
    -------
    str
    """
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**18:
        return f"an integer of {len(str(abs(value)))} digits"
    return repr(value)


def number(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
    unit: str = "",
) -> float:
    """``value`` as a float (an int if ``integer``), checked: a finite real number within the range.

    Parameters
    ----------
    name : str
        The argument's name, for the message (e.g. ```duration```).
    value : object
    low, high : float, optional
        The range's ends (None: unbounded).
    low_open, high_open : bool
        Whether the ends are excluded.
    integer : bool
        Whether the value must be an integer.
    unit : str
        The unit, for the message.

    Returns
    -------
    float or int

    Raises
    ------
    TypeError
        For a value that is not a real number (a string, a list, None, a bool).
    ValueError
        For NaN, infinity, a non-integer where one is needed, or a value outside the range.
    """
    suffix = f" [{unit}]" if unit else ""
    wanted = "an integer" if integer else "a finite number"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be {wanted}{suffix}, got {_got(value)}")
    given = value
    try:
        value = float(value)
    except OverflowError:  # an int past float's range (1e308)
        value = math.inf
    if not math.isfinite(value):
        raise ValueError(f"{name} must be {wanted}{suffix}, got {shown(given)}")
    if integer and value != int(value):
        raise ValueError(f"{name} must be an integer, got {given}")
    inside = (low is None or (value > low if low_open else value >= low)) and (
        high is None or (value < high if high_open else value <= high)
    )
    if not inside:
        if high is None:
            span = f"{'>' if low_open else '>='} {low:g}"
        elif low is None:
            span = f"{'<' if high_open else '<='} {high:g}"
        else:
            span = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise ValueError(f"{name} must be {span}{suffix}, got {shown(given)}")
    return int(value) if integer else float(value)


def array(name: str, value: Any, *, shape: tuple[int, ...] | None = None, unit: str = "") -> NDArray[np.float64]:
    """``value`` as a finite float64 array (a number or a sequence of numbers), optionally of a shape.

    Parameters
    ----------
    name : str
    value : object
    shape : tuple of int, optional
        A shape the value must broadcast to.
    unit : str

    Returns
    -------
    ndarray of float64

    Raises
    ------
    TypeError
        For something that is not numbers (strings, dicts, ragged lists).
    ValueError
        For NaN or infinity, or a value that does not broadcast to ``shape``.
    """
    suffix = f" [{unit}]" if unit else ""
    try:
        converted = np.asarray(value, dtype=np.float64)
    except OverflowError:  # an int past float's range (1e308)
        raise ValueError(f"{name} must be finite{suffix}, got a number beyond float's range (1.8e308)") from None
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number or a sequence of numbers{suffix}, got {_got(value)}") from None
    if not np.all(np.isfinite(converted)):
        raise ValueError(f"{name} must be finite{suffix}, got {value!r}")
    if shape is not None:
        try:
            converted = np.broadcast_to(converted, shape).copy()
        except ValueError:
            raise ValueError(
                f"{name} must be a number or {shape[0] if shape else 1} values (one per channel), got shape {converted.shape}: {value!r}"
            ) from None
    return converted
