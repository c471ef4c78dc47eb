"""The safety filter's terminal set: the states from which holding an input keeps every bound forever (Gilbert and Tan)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linprog

__all__ = ["held_input_rows", "held_input_set"]


def held_input_set(
    ad: NDArray[np.float64],
    bounded: NDArray[np.int_],
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    margin: float,
    max_steps: int = 20000,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The states from which holding an input keeps the bounds forever: rows ``F [e; xs] <= f``.

    For an equilibrium ``xs`` (any, in deviations) and the error ``e = x - xs``,
    holding the input gives ``x_j = xs + Ad^j e``. The set is
    ``{(e, xs): lower <= C (xs + Ad^j e) <= upper for all j >= 0, C xs within margin}``
    with ``C`` the bounded states: Gilbert and Tan's maximal output admissible
    set, which is finitely determined when ``Ad`` is stable and the
    equilibrium is kept strictly inside. The rows of step ``j`` are added
    until all of them are implied by the earlier ones (one LP each, SciPy's
    HiGHS); redundant rows are left out.

    Parameters
    ----------
    ad : ndarray, shape (nx, nx)
        The model's state matrix (stable).
    bounded : ndarray of int
        Indices of the bounded states.
    lower, upper : ndarray, shape (len(bounded),)
        Their bounds in deviations from the operating point (``+-inf`` where one side is open).
    margin : float
        The equilibrium's distance from each bound, as a fraction of the span.
    max_steps : int
        Give up after this many steps.

    Returns
    -------
    f_matrix : ndarray, shape (rows, 2 nx)
    f_vector : ndarray, shape (rows,)

    Raises
    ------
    ValueError
        If ``Ad`` is not stable, or the set is not determined within ``max_steps`` steps.
    """
    return _held_input_set(
        ad.tobytes(), ad.shape[0], tuple(bounded.tolist()), lower.tobytes(), upper.tobytes(), margin, max_steps
    )


def held_input_rows(
    ad: NDArray[np.float64],
    bounded: NDArray[np.int_],
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    margin: float,
    steps: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The rows of :func:`held_input_set` for steps ``0 .. steps`` and the equilibrium's margin, none left out.

    Parameters
    ----------
    ad, bounded, lower, upper, margin
        As :func:`held_input_set`.
    steps : int
        The last step checked.

    Returns
    -------
    f_matrix : ndarray, shape (rows, 2 nx)
    f_vector : ndarray, shape (rows,)
    """
    nx = ad.shape[0]
    pick = np.eye(nx)[np.asarray(bounded, dtype=int)]
    span = _spans(lower, upper)
    inner_upper = np.where(np.isfinite(upper), upper - margin * span, np.inf)
    inner_lower = np.where(np.isfinite(lower), lower + margin * span, -np.inf)
    xs_block = np.hstack([np.zeros((pick.shape[0], nx)), pick])
    matrices = [xs_block[np.isfinite(inner_upper)], -xs_block[np.isfinite(inner_lower)]]
    vectors = [inner_upper[np.isfinite(inner_upper)], -inner_lower[np.isfinite(inner_lower)]]
    power = np.eye(nx)
    for _ in range(steps + 1):
        rows, values = _step_rows(pick, power, lower, upper)
        matrices.append(rows)
        vectors.append(values)
        power = ad @ power
    return np.vstack(matrices), np.concatenate(vectors)


def _spans(lower: NDArray[np.float64], upper: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each bound's span, or its magnitude (at least 1) where one side is open."""
    return np.where(
        np.isfinite(upper - lower), upper - lower, np.maximum(np.abs(np.where(np.isfinite(lower), lower, upper)), 1.0)
    )


def _step_rows(
    pick: NDArray[np.float64], power: NDArray[np.float64], lower: NDArray[np.float64], upper: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``lower <= C (xs + Ad^j e) <= upper`` as rows on ``[e; xs]``, where finite."""
    block = np.hstack([pick @ power, pick])
    rows, values = [], []
    for sign, bound in ((1.0, upper), (-1.0, -lower)):
        finite = np.isfinite(bound)
        rows.append(sign * block[finite])
        values.append(bound[finite])
    return np.vstack(rows), np.concatenate(values)


@lru_cache(maxsize=16)
def _held_input_set(
    ad_bytes: bytes, nx: int, bounded: tuple[int, ...], lower_bytes: bytes, upper_bytes: bytes, margin: float, max_steps: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    ad = np.frombuffer(ad_bytes).reshape(nx, nx)
    lower, upper = np.frombuffer(lower_bytes), np.frombuffer(upper_bytes)
    radius = float(np.abs(np.linalg.eigvals(ad)).max())
    if radius >= 1.0:
        raise ValueError(f"holding an input keeps the bounds only on a stable model; this one has spectral radius {radius:.6g}")
    pick = np.eye(nx)[list(bounded)]
    # Step 0 and the equilibrium's margin; then each step's rows that the earlier ones do not imply.
    matrix, vector = held_input_rows(ad, np.array(bounded, dtype=int), lower, upper, margin, 0)
    power = np.eye(nx)
    for _ in range(max_steps):
        power = ad @ power
        candidates, bounds = _step_rows(pick, power, lower, upper)
        new = []
        for row, bound in zip(candidates, bounds):
            result = linprog(-row, A_ub=matrix, b_ub=vector, bounds=(None, None), method="highs")
            # Unbounded (status 3) or above the bound: this row cuts the set.
            if result.status != 0 or -result.fun > bound + 1e-9 * max(1.0, abs(bound)):
                new.append((row, bound))
        if not new:
            matrix.setflags(write=False)
            vector.setflags(write=False)
            return matrix, vector
        matrix = np.vstack([matrix, [r for r, _ in new]])
        vector = np.concatenate([vector, [b for _, b in new]])
    raise ValueError(f"the held-input set was not determined within {max_steps} steps; raise `margin` (now {margin})")
