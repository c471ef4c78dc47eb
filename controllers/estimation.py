"""Steady-state Kalman filter on the plant augmented with output-disturbance integrators (offset-free tracking)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_discrete_are

from controllers._base import weight_matrix

__all__ = ["DisturbanceEstimator"]


class DisturbanceEstimator:
    """Estimate the state and a constant output disturbance from measurements, as MATLAB's MPC Toolbox does by default.

    Augmented model in deviations from the operating point::

        x+ = Ad x + Bd u + w_x,   d+ = d + w_d,   y = Cm x + d + v

    where ``Cm`` picks the measured quantities (the plant's outputs, or chosen
    states) and ``d`` is one integrator per measurement. The gain is the
    steady-state Kalman gain from the filtering Riccati equation
    (``scipy.linalg.solve_discrete_are``); each step predicts with the
    previous input and corrects with the current measurement.

    Parameters
    ----------
    plant : LinearPlant
        The nominal model.
    measured : sequence of str, optional
        State names to measure; the plant's outputs (``C x``) if None.
    process_noise : array_like, optional
        Covariance of ``[w_x, w_d]`` (diagonal or matrix); by default small on
        the states and 1 on the disturbances, in units of each measurement.
    measurement_noise : array_like, optional
        Covariance of ``v``; 1e-2 times the disturbance's by default.

    Raises
    ------
    ValueError
        For covariances that are not positive semidefinite (process) or
        definite (measurement), an unknown state name, or a choice of
        measurements that leaves the augmented system unobservable.
    """

    def __init__(self, plant: Any, measured: Sequence[str] | None = None, process_noise: ArrayLike | None = None, measurement_noise: ArrayLike | None = None) -> None:
        nx, nu = plant.n_states, plant.n_inputs
        if measured is None:
            c, self.measured = plant.c, tuple(plant.output_names)
        else:
            unknown = [m for m in measured if m not in plant.state_names]
            if unknown:
                raise ValueError(f"unknown measured state(s) {unknown}; valid names are {list(plant.state_names)}")
            c = np.eye(nx)[[plant.state_names.index(m) for m in measured]]
            self.measured = tuple(measured)
        nm = c.shape[0]
        self.a = np.block([[plant.ad, np.zeros((nx, nm))], [np.zeros((nm, nx)), np.eye(nm)]])
        self.b = np.vstack([plant.bd, np.zeros((nm, nu))])
        self.c = np.hstack([c, np.eye(nm)])
        rank = np.linalg.matrix_rank(np.vstack([self.c @ np.linalg.matrix_power(self.a, k) for k in range(nx + nm)]))
        if rank < nx + nm:
            raise ValueError(
                f"measuring {list(self.measured)} leaves the state + disturbance model unobservable (rank {rank} of {nx + nm}); "
                "measure other states, or fewer disturbances than measurements cannot be told apart"
            )
        default_process = np.concatenate([np.full(nx, 1e-4), np.ones(nm)])
        self.process_noise = weight_matrix(default_process if process_noise is None else process_noise, "process_noise", nx + nm, positive_definite=False)
        self.measurement_noise = weight_matrix(np.full(nm, 1e-2) if measurement_noise is None else measurement_noise, "measurement_noise", nm, positive_definite=True)
        # Prior (predicted) error covariance P and gain L = P C' (C P C' + R)^-1.
        self.prior_covariance = solve_discrete_are(self.a.T, self.c.T, self.process_noise, self.measurement_noise)
        innovation = self.c @ self.prior_covariance @ self.c.T + self.measurement_noise
        self.gain = np.linalg.solve(innovation, self.c @ self.prior_covariance).T
        self.posterior_covariance = (np.eye(nx + nm) - self.gain @ self.c) @ self.prior_covariance
        self._measure = c
        self._x_op, self._u_op = plant.x_op, plant.u_op
        self._y_op = c @ plant.x_op
        self.n_states, self.n_measured = nx, nm

    def initial(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Augmented estimate ``[dx, d]`` at an episode's start: the measured quantities explained by the state, no disturbance."""
        return np.concatenate([np.asarray(x, dtype=np.float64) - self._x_op, np.zeros(self.n_measured)])

    def measurement(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """What the estimator measures of an observed (absolute) state."""
        return self._measure @ np.asarray(x, dtype=np.float64)

    def update(self, estimate: NDArray[np.float64], u_prev: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """One step: predict with the applied input, correct with the measurement ``y`` (absolute)."""
        prior = self.a @ estimate + self.b @ (np.asarray(u_prev, dtype=np.float64) - self._u_op)
        innovation = (np.asarray(y, dtype=np.float64) - self._y_op) - self.c @ prior
        return prior + self.gain @ innovation

    def state(self, estimate: NDArray[np.float64]) -> NDArray[np.float64]:
        """Absolute state of an augmented estimate."""
        return self._x_op + estimate[: self.n_states]

    def disturbance(self, estimate: NDArray[np.float64]) -> NDArray[np.float64]:
        """Output disturbance of an augmented estimate."""
        return estimate[self.n_states :]
