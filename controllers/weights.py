"""Quadratic weights: one checked constructor (:func:`weight_matrix`) and Bryson's rule."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from pam_envs.plant import Limits, LinearPlant

__all__ = ["bryson_weights", "weight_matrix"]


def weight_matrix(value: ArrayLike, name: str, size: int, *, positive_definite: bool) -> NDArray[np.float64]:
    """A symmetric weight matrix from a scalar, a diagonal or a matrix.

    Parameters
    ----------
    value : array_like, shape (), (size,) or (size, size)
        A scalar (times the identity), a diagonal, or the matrix.
    name : str
        The argument's name, for error messages.
    size : int
        Its dimension.
    positive_definite : bool
        Require definiteness (an input weight R) rather than semidefiniteness (a state weight Q).

    Returns
    -------
    ndarray, shape (size, size)

    Raises
    ------
    ValueError
        On a wrong shape, a non-finite or asymmetric matrix, or one that is not
        positive semidefinite (or definite, when asked); the message names ``name``.
    TypeError
        For a value that is not numbers.
    """
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"`{name}` must be a number, a diagonal or a matrix of numbers, got {value!r}") from None
    if array.ndim == 0:
        array = np.full(size, float(array))
    if array.ndim == 1:
        if array.shape != (size,):
            raise ValueError(
                f"`{name}` must be a scalar, a diagonal of length {size} or a ({size}, {size}) matrix, got shape {array.shape}"
            )
        array = np.diag(array)
    if array.shape != (size, size):
        raise ValueError(
            f"`{name}` must be a scalar, a diagonal of length {size} or a ({size}, {size}) matrix, got shape {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"`{name}` must be finite, got {array.tolist()}")
    if not np.allclose(array, array.T, rtol=1e-10, atol=0.0):
        raise ValueError(f"`{name}` must be symmetric, got {array.tolist()}")
    smallest = float(np.linalg.eigvalsh(array).min())
    # Relative to the matrix's scale: Q entries range from 1e-4 (A^-2) to 1e6 (m^-2) across the presets.
    tolerance = 1e-12 * max(1.0, float(np.abs(array).max()))
    if positive_definite and smallest <= tolerance:
        raise ValueError(f"`{name}` must be positive definite, its smallest eigenvalue is {smallest:.3g}")
    if smallest < -tolerance:
        raise ValueError(f"`{name}` must be positive semidefinite, its smallest eigenvalue is {smallest:.3g}")
    return array


def bryson_weights(plant: LinearPlant, limits: Limits) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Bryson's rule: ``Q_ii = 1 / dx_max^2`` per bounded state, ``R_jj = 1 / du_max^2``.

    ``dx_max`` is the largest distance from the operating point to the
    state's bounds (a state without bounds gets no weight) and ``du_max`` that
    of the input to the actuator limits.

    Parameters
    ----------
    plant : LinearPlant
        Gives the operating point.
    limits : Limits
        State bounds and actuator range.

    Returns
    -------
    q : ndarray, shape (nx, nx)
    r : ndarray, shape (nu, nu)
    """
    distance = np.maximum(np.abs(limits.state_lower - plant.x_op), np.abs(limits.state_upper - plant.x_op))
    q = np.where(np.isfinite(distance) & (distance > 0), 1.0 / np.square(np.where(np.isfinite(distance), distance, 1.0)), 0.0)
    u_distance = np.maximum(np.abs(limits.input_lower - plant.u_op), np.abs(limits.input_upper - plant.u_op))
    return np.diag(q), np.diag(1.0 / np.square(u_distance))
