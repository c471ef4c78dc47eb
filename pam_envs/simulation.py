"""What advances a :class:`~pam_envs.tracking.TrackingEnv`'s true plant: the :class:`Simulator` protocol and the linear one.

A simulator maps ``z = [x, u, w, 1]`` to ``[x+, y+]`` for one env; its
``stack`` steps N of them on feature-major arrays, equal to each one's own step
bit for bit (the batched env, :mod:`pam_envs.vector`). The muscle's RK4 is
:mod:`pam_envs.muscle`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pam_envs.plant import LinearPlant

__all__ = ["LinearSimulator", "LinearStack", "Simulator", "SimulatorStack"]


class Simulator(Protocol):
    """What advances the true plant of a :class:`TrackingEnv` by one control step.

    The env hands it ``z = [x (nx), u (nu), w (nw), 1]`` (absolute state,
    applied input, disturbance) and reads back ``[x+ (nx), y+ (ny)]``: one
    vector in, one out, which is all a linear plant needs (one matrix product).
    """

    def reset(self) -> None:
        """Forget internal state that is not part of ``x`` (e.g. a hysteresis state)."""

    def step(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Advance one control step.

        Parameters
        ----------
        z : ndarray, shape (nx + nu + nw + 1,)
            ``[x, u, w, 1]`` (absolute).

        Returns
        -------
        ndarray, shape (nx + ny,)
            ``[x+, y+]``.
        """

    def output(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """The measured output.

        Parameters
        ----------
        x : array_like, shape (nx,)
            Absolute state.
        u : array_like, shape (nu,)
            Absolute input.

        Returns
        -------
        ndarray, shape (ny,)
        """

    @staticmethod
    def stack(simulators: Sequence[Any]) -> SimulatorStack:
        """Simulators of this kind stepped together (the batched env's :mod:`pam_envs.vector`).

        Parameters
        ----------
        simulators : sequence of Simulator

        Returns
        -------
        SimulatorStack
        """


class SimulatorStack(Protocol):
    """N simulators of one kind stepped together on feature-major arrays (``Simulator.stack`` builds one).

    Each entry of ``z`` (and of the result) is a row, each plant a column; the
    result must equal each simulator's own :meth:`Simulator.step` bit for bit.
    """

    def set(self, index: int, simulator: Any) -> None:
        """Replace plant ``index`` (a sub-env's new episode).

        Parameters
        ----------
        index : int
        simulator : Simulator
        """

    def step(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Advance every plant one control step.

        Parameters
        ----------
        z : ndarray, shape (nz, N)

        Returns
        -------
        ndarray, shape (nx + ny, N)
        """

    def output(self, x: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Every plant's measured output.

        Parameters
        ----------
        x : ndarray, shape (nx, N)
        u : ndarray, shape (nu, N)

        Returns
        -------
        ndarray, shape (ny, N)
        """


class LinearSimulator:
    """Exact zero-order-hold simulation of a :class:`~pam_envs.plant.LinearPlant`.

    One cached matrix maps ``z = [x, u, w, 1]`` (absolute) to ``[x+, y+]``::

        x+ = Ad x + Bd u + Ed w + (x_op - Ad x_op - Bd u_op)
        y+ = C x+ + D u + (y_op - C x_op - D u_op)

    The products are summed term by term in column order on Python floats,
    not by BLAS (whose kernels sum in an order of their own, with fused
    multiply-adds): :meth:`stack` then steps N plants with numpy's elementwise
    operations to the same last bit (the batched env's identity with this one).

    Parameters
    ----------
    plant : LinearPlant
        The plant to simulate (the nominal one, or a perturbed copy).
    """

    def __init__(self, plant: LinearPlant) -> None:
        self.plant = plant
        x_offset = plant.x_op - plant.ad @ plant.x_op - plant.bd @ plant.u_op
        y_offset = plant.y_op - plant.c @ plant.x_op - plant.d @ plant.u_op
        state_rows = np.hstack([plant.ad, plant.bd, plant.ed, x_offset[:, None]])
        output_rows = plant.c @ state_rows
        output_rows[:, plant.n_states : plant.n_states + plant.n_inputs] += plant.d
        output_rows[:, -1] += y_offset
        self.transition = np.vstack([state_rows, output_rows])
        self._step = _sum_in_order(self.transition)
        self._output_terms = (plant.y_op.tolist(), plant.c.tolist(), plant.x_op.tolist(), plant.d.tolist(), plant.u_op.tolist())

    def __reduce__(self) -> tuple[type[LinearSimulator], tuple[LinearPlant]]:
        # Rebuilt from the plant: the generated sum is a function of this process (it does not pickle).
        return (LinearSimulator, (self.plant,))

    def reset(self) -> None:
        """Nothing to forget: the state is all there is."""

    def step(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Advance one control step.

        Parameters
        ----------
        z : ndarray, shape (nx + nu + nw + 1,)
            ``[x, u, w, 1]`` in absolute units.

        Returns
        -------
        ndarray, shape (nx + ny,)
            ``[x+, y+]``.
        """
        return np.array(self._step(z.tolist()))

    def output(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """The output ``y = y_op + C (x - x_op) + D (u - u_op)``, summed in column order.

        Parameters
        ----------
        x : array_like, shape (nx,)
            Absolute state.
        u : array_like, shape (nu,)
            Absolute input.

        Returns
        -------
        ndarray, shape (ny,)
        """
        y_op, c, x_op, d, u_op = self._output_terms
        dx = [a - b for a, b in zip(np.asarray(x, dtype=np.float64).tolist(), x_op)]
        du = [a - b for a, b in zip(np.asarray(u, dtype=np.float64).tolist(), u_op)]
        out = []
        for y0, c_row, d_row in zip(y_op, c, d):
            acc = y0
            for m, v in zip(c_row, dx):
                acc += m * v
            for m, v in zip(d_row, du):
                acc += m * v
            out.append(acc)
        return np.array(out)

    @staticmethod
    def stack(simulators: Sequence[LinearSimulator]) -> LinearStack:
        """N linear simulators stepped together (see :class:`LinearStack`).

        Parameters
        ----------
        simulators : sequence of LinearSimulator
            Plants of the same sizes (perturbed copies of one, say).

        Returns
        -------
        LinearStack
        """
        return LinearStack(simulators)


@functools.lru_cache(maxsize=64)
def _compile_sums(rows: tuple[tuple[float, ...], ...]) -> Callable[[list[float]], list[float]]:
    # Straight-line code, one sum per row: Python evaluates `a*v0 + b*v1 + ...` left to right with a
    # rounding after each operation, as numpy's elementwise loops do in LinearStack.step; and at 0.9 us
    # for PAM-v0's 4 x 6 matrix it costs about what BLAS does (0.7 us), where a loop costs 2.5 us.
    # The float literals are repr()'s, which round-trip exactly.
    sums = ", ".join("(" + " + ".join(f"{m!r} * v[{j}]" for j, m in enumerate(row)) + ")" for row in rows)
    namespace: dict[str, Any] = {}
    exec(f"def sums(v):\n    return [{sums}]\n", namespace)  # generated from finite floats only
    return namespace["sums"]


def _sum_in_order(matrix: NDArray[np.float64]) -> Callable[[list[float]], list[float]]:
    """``matrix @ v`` summed term by term in column order, as a function of a list of floats."""
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"a simulated plant's matrices must be finite, got {matrix.tolist()}")
    return _compile_sums(tuple(tuple(row) for row in matrix.tolist()))


class LinearStack:
    """N :class:`LinearSimulator` plants in one numpy step, equal to each one's own step bit for bit.

    Arrays are feature-major, one row per state, input or output and one
    column per plant: numpy's elementwise loops then run along the batch
    (inner loops of length N, not of the few states), at memory speed.

    Parameters
    ----------
    simulators : sequence of LinearSimulator

    Attributes
    ----------
    transition : ndarray, shape (nz, nx + ny, N)
        Each plant's matrix, column ``j`` of every plant in ``transition[j]``.
    """

    def __init__(self, simulators: Sequence[LinearSimulator]) -> None:
        first = simulators[0].plant
        self.transition = np.ascontiguousarray(np.stack([s.transition for s in simulators], axis=-1).transpose(1, 0, 2))
        self._y_op = np.stack([s.plant.y_op for s in simulators], axis=-1)
        self._c = np.stack([s.plant.c for s in simulators], axis=-1).transpose(1, 0, 2).copy()
        self._x_op = np.stack([s.plant.x_op for s in simulators], axis=-1)
        self._d = np.stack([s.plant.d for s in simulators], axis=-1).transpose(1, 0, 2).copy()
        self._u_op = np.stack([s.plant.u_op for s in simulators], axis=-1)
        self._nz = self.transition.shape[0]
        self._shape = (first.n_states, first.n_inputs, first.n_outputs)

    def set(self, index: int, simulator: LinearSimulator) -> None:
        """Replace plant ``index`` (a sub-env drew new parameters at its reset).

        Parameters
        ----------
        index : int
        simulator : LinearSimulator
        """
        plant = simulator.plant
        self.transition[:, :, index] = simulator.transition.T
        self._y_op[:, index], self._c[:, :, index], self._x_op[:, index] = plant.y_op, plant.c.T, plant.x_op
        self._d[:, :, index], self._u_op[:, index] = plant.d.T, plant.u_op

    def step(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Advance every plant one control step.

        Parameters
        ----------
        z : ndarray, shape (nz, N)
            ``[x, u, w, 1]`` of every plant, one row per entry.

        Returns
        -------
        ndarray, shape (nx + ny, N)
        """
        t = self.transition
        acc = t[0] * z[0]
        for j in range(1, self._nz):
            acc += t[j] * z[j]
        return acc

    def output(self, x: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Every plant's output, as :meth:`LinearSimulator.output` sums it.

        Parameters
        ----------
        x : ndarray, shape (nx, N)
        u : ndarray, shape (nu, N)

        Returns
        -------
        ndarray, shape (ny, N)
        """
        nx, nu, _ = self._shape
        dx, du = x - self._x_op, u - self._u_op
        acc = self._y_op.copy()
        for j in range(nx):
            acc += self._c[j] * dx[j]
        for j in range(nu):
            acc += self._d[j] * du[j]
        return acc
