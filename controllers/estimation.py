"""Offset-free tracking: a steady-state Kalman filter with disturbance integrators, and the observer a policy composes it in.

:class:`DisturbanceEstimator` is the filter; :class:`StateObserver` turns an
env's observation into the one a linear controller acts on (estimated state,
previous input, reference shifted by the estimated disturbance) and keeps
each env's estimate. :func:`make_observer` is how policies build one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_discrete_are

from controllers.weights import weight_matrix

if TYPE_CHECKING:
    from pam_envs.plant import LinearPlant

__all__ = ["DisturbanceEstimator", "StateObserver", "make_observer"]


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

    def __init__(
        self,
        plant: LinearPlant,
        measured: Sequence[str] | None = None,
        process_noise: ArrayLike | None = None,
        measurement_noise: ArrayLike | None = None,
    ) -> None:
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
        # An integrator the measurements cannot see would drift: refuse such a choice here rather than diverge in an episode.
        rank = np.linalg.matrix_rank(np.vstack([self.c @ np.linalg.matrix_power(self.a, k) for k in range(nx + nm)]))
        if rank < nx + nm:
            raise ValueError(
                f"measuring {list(self.measured)} leaves the state + disturbance model unobservable (rank {rank} of {nx + nm}); "
                "measure other states, or fewer disturbances than measurements cannot be told apart"
            )
        # Trust the model, let the disturbance move: the estimate follows slow loads and mismatch within a few steps.
        default_process = np.concatenate([np.full(nx, 1e-4), np.ones(nm)])
        self.process_noise = weight_matrix(
            default_process if process_noise is None else process_noise, "process_noise", nx + nm, positive_definite=False
        )
        self.measurement_noise = weight_matrix(
            np.full(nm, 1e-2) if measurement_noise is None else measurement_noise, "measurement_noise", nm, positive_definite=True
        )
        # Prior (predicted) error covariance P and gain L = P C' (C P C' + R)^-1.
        # The filter Riccati equation is the control one on the transposed system.
        self.prior_covariance = solve_discrete_are(self.a.T, self.c.T, self.process_noise, self.measurement_noise)
        innovation = self.c @ self.prior_covariance @ self.c.T + self.measurement_noise
        self.gain = np.linalg.solve(innovation, self.c @ self.prior_covariance).T
        self.posterior_covariance = (np.eye(nx + nm) - self.gain @ self.c) @ self.prior_covariance
        self._measure = c
        self._x_op, self._u_op = plant.x_op, plant.u_op
        self._y_op = c @ plant.x_op
        self.n_states, self.n_measured = nx, nm

    def initial(self, x: ArrayLike) -> NDArray[np.float64]:
        """The augmented estimate at an episode's start: the measured quantities explained by the state, no disturbance.

        Parameters
        ----------
        x : array_like, shape (nx,)
            Absolute state.

        Returns
        -------
        ndarray, shape (nx + nm,)
            ``[x - x_op, 0]``.
        """
        return np.concatenate([np.asarray(x, dtype=np.float64) - self._x_op, np.zeros(self.n_measured)])

    def measurement(self, x: ArrayLike) -> NDArray[np.float64]:
        """What the estimator measures of an observed state.

        Parameters
        ----------
        x : array_like, shape (nx,)
            Absolute state.

        Returns
        -------
        ndarray, shape (nm,)
        """
        return self._measure @ np.asarray(x, dtype=np.float64)

    def update(self, estimate: NDArray[np.float64], u_prev: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        """One filter step: predict with the applied input, correct with the measurement.

        Parameters
        ----------
        estimate : ndarray, shape (nx + nm,)
            The last augmented estimate.
        u_prev : array_like, shape (nu,)
            The input applied since (absolute).
        y : array_like, shape (nm,)
            The new measurement (absolute).

        Returns
        -------
        ndarray, shape (nx + nm,)
        """
        prior = self.a @ estimate + self.b @ (np.asarray(u_prev, dtype=np.float64) - self._u_op)
        innovation = (np.asarray(y, dtype=np.float64) - self._y_op) - self.c @ prior
        return prior + self.gain @ innovation

    def state(self, estimate: NDArray[np.float64]) -> NDArray[np.float64]:
        """The absolute state of an augmented estimate.

        Parameters
        ----------
        estimate : ndarray, shape (nx + nm,)

        Returns
        -------
        ndarray, shape (nx,)
        """
        return self._x_op + estimate[: self.n_states]

    def disturbance(self, estimate: NDArray[np.float64]) -> NDArray[np.float64]:
        """The disturbance part of an augmented estimate.

        Parameters
        ----------
        estimate : ndarray, shape (nx + nm,)

        Returns
        -------
        ndarray, shape (nm,)
            One output disturbance per measured quantity.
        """
        return estimate[self.n_states :]


class StateObserver:
    """What an offset-free linear controller sees: ``[x_hat, u_prev, r - d_hat]`` from an env's observation.

    Each call updates env ``index``'s estimate with the observed measurement
    and the applied previous input, and returns the observation the
    controller acts on: the estimated state, the previous input, and the
    previewed references minus the estimated output disturbance (which
    shifts the steady-state targets, removing steady-state error under
    constant loads and model mismatch).

    Parameters
    ----------
    estimator : DisturbanceEstimator
        The filter.
    plant : LinearPlant
        The controller's model.
    observation_layout : mapping of str to slice
        The env's layout: ``"state"`` (or ``"output"`` for an outputs-only
        observation), ``"u_prev"``, ``"reference"``.

    Attributes
    ----------
    layout : dict of str to slice
        The layout of the returned observation: ``"state"``, ``"u_prev"``, ``"reference"``.

    Raises
    ------
    ValueError
        If the observation holds only the outputs and the estimator measures
        something else, or if the plant's outputs are not among the measured quantities.
    """

    def __init__(self, estimator: DisturbanceEstimator, plant: LinearPlant, observation_layout: Mapping[str, slice]) -> None:
        self.estimator = estimator
        self.outputs_only = "state" not in observation_layout
        outputs = tuple(plant.output_names)
        if self.outputs_only and tuple(estimator.measured) != outputs:
            raise ValueError(
                f"the observation holds only the outputs {list(outputs)}; the estimator must measure exactly those, not {list(estimator.measured)}"
            )
        missing = [name for name in outputs if name not in estimator.measured]
        if missing and tuple(estimator.measured) != outputs:
            raise ValueError(
                f"offset-free tracking needs the outputs {missing} among the measured quantities {list(estimator.measured)}"
            )
        self._output_disturbance = [list(estimator.measured).index(name) for name in outputs]
        self._plant = plant
        self._measured = observation_layout["output" if self.outputs_only else "state"]
        self._u_prev, self._reference = observation_layout["u_prev"], observation_layout["reference"]
        nx, nu, width = plant.n_states, plant.n_inputs, self._reference.stop - self._reference.start
        self.layout = {"state": slice(0, nx), "u_prev": slice(nx, nx + nu), "reference": slice(nx + nu, nx + nu + width)}
        self._preview = width // plant.n_outputs
        self._estimates: dict[int, NDArray[np.float64]] = {}

    def reset(self, index: int) -> None:
        """Forget env ``index``'s estimate (a new episode).

        Parameters
        ----------
        index : int
            The env's position in the batch.
        """
        self._estimates.pop(index, None)

    def __call__(self, index: int, observation: NDArray[np.float64]) -> NDArray[np.float64]:
        """Update env ``index``'s estimate and return the observation the controller acts on.

        Parameters
        ----------
        index : int
            The env's position in the batch.
        observation : ndarray
            The env's raw observation (float64).

        Returns
        -------
        ndarray
            ``[x_hat, u_prev, r - d_hat]``, laid out as :attr:`layout`.
        """
        estimator = self.estimator
        u_prev = observation[self._u_prev]
        estimate = self._estimates.get(index)
        if self.outputs_only:
            y = observation[self._measured]
        else:
            y = estimator.measurement(observation[self._measured])
        if estimate is None:
            # An outputs-only episode starts at the equilibrium that shows y.
            estimate = estimator.initial(self._plant.steady_state(y)[0] if self.outputs_only else observation[self._measured])
        else:
            estimate = estimator.update(estimate, u_prev, y)
        self._estimates[index] = estimate
        # Shifting the references by the output disturbance moves every steady-state target by it: no offset at steady state.
        shift = np.tile(estimator.disturbance(estimate)[self._output_disturbance], self._preview)
        return np.concatenate([estimator.state(estimate), u_prev, observation[self._reference] - shift])


def make_observer(
    plant: LinearPlant, observation_layout: Mapping[str, slice], offset_free: bool | DisturbanceEstimator | None
) -> StateObserver | None:
    """The observer a linear policy composes, if any.

    Parameters
    ----------
    plant : LinearPlant
        The controller's model.
    observation_layout : mapping of str to slice
        The env's observation layout.
    offset_free : bool, DisturbanceEstimator or None
        False or None: no observer (unless the observation holds only the
        outputs, which needs one); True: a default :class:`DisturbanceEstimator`
        on the outputs; an estimator: that one.

    Returns
    -------
    StateObserver or None

    Raises
    ------
    TypeError
        For an ``offset_free`` of another type.
    ValueError
        As :class:`StateObserver`.
    """
    outputs_only = "state" not in observation_layout
    if (offset_free is False or offset_free is None) and not outputs_only:
        return None
    if offset_free is None or isinstance(offset_free, bool):
        estimator = DisturbanceEstimator(plant)
    elif isinstance(offset_free, DisturbanceEstimator):
        estimator = offset_free
    else:
        raise TypeError(f"`offset_free` must be a bool or a DisturbanceEstimator, got {type(offset_free).__name__}")
    return StateObserver(estimator, plant, observation_layout)
