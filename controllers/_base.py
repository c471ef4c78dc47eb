"""What every controller here shares: reading an env, weight checks, SB3's ``predict``."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["LinearPolicy", "bryson_weights", "env_core", "env_model", "preset_weights", "weight_matrix"]


def env_core(env: Any) -> Any:
    """The unwrapped env behind a Gymnasium wrapper or an SB3 DummyVecEnv (its first env)."""
    if hasattr(env, "envs"):  # an SB3 DummyVecEnv
        env = env.envs[0]
    return getattr(env, "unwrapped", env)


def env_model(env: Any) -> tuple[Any, Any, Mapping[str, slice], Any]:
    """Return ``(plant, limits, observation_layout, params)`` of a pam_envs env, wrapped or vectorized.

    Raises
    ------
    TypeError
        If ``env`` does not expose them (it is not a pam_envs ``TrackingEnv``).
    """
    core = env_core(env)
    missing = [name for name in ("plant", "limits", "observation_layout") if not hasattr(core, name)]
    if missing:
        raise TypeError(
            f"from_env needs a pam_envs env exposing .plant, .limits and .observation_layout; "
            f"{type(core).__name__} lacks {missing}"
        )
    return core.plant, core.limits, core.observation_layout, getattr(core, "params", None)


def preset_weights(params: Any, field: str, options: dict[str, Any]) -> dict[str, Any]:
    """``options`` with ``q`` and ``r`` defaulted to the preset's ``Weights`` in ``params.<field>``, when it has them."""
    weights = getattr(params, field, None)
    if weights is not None:
        options.setdefault("q", weights.state)
        options.setdefault("r", weights.input)
    return options


def weight_matrix(value: ArrayLike, name: str, size: int, *, positive_definite: bool) -> NDArray[np.float64]:
    """Return a symmetric weight matrix from a scalar, a diagonal ``(size,)`` or a matrix ``(size, size)``.

    Raises
    ------
    ValueError
        On a wrong shape, a non-finite or asymmetric matrix, or one that is not
        positive semidefinite (or definite, when asked); the message names ``name``.
    """
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 0:
        array = np.full(size, float(array))
    if array.ndim == 1:
        if array.shape != (size,):
            raise ValueError(f"`{name}` must be a scalar, a diagonal of length {size} or a ({size}, {size}) matrix, got shape {array.shape}")
        array = np.diag(array)
    if array.shape != (size, size):
        raise ValueError(f"`{name}` must be a scalar, a diagonal of length {size} or a ({size}, {size}) matrix, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"`{name}` must be finite, got {array.tolist()}")
    if not np.allclose(array, array.T, rtol=1e-10, atol=0.0):
        raise ValueError(f"`{name}` must be symmetric, got {array.tolist()}")
    smallest = float(np.linalg.eigvalsh(array).min())
    tolerance = 1e-12 * max(1.0, float(np.abs(array).max()))
    if positive_definite and smallest <= tolerance:
        raise ValueError(f"`{name}` must be positive definite, its smallest eigenvalue is {smallest:.3g}")
    if smallest < -tolerance:
        raise ValueError(f"`{name}` must be positive semidefinite, its smallest eigenvalue is {smallest:.3g}")
    return array


def bryson_weights(plant: Any, limits: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Bryson's rule: ``Q_ii = 1 / dx_max^2`` per bounded state, ``R_jj = 1 / du_max^2``.

    ``dx_max`` is the largest distance from the operating point to the
    state's bounds (a state without bounds gets no weight) and ``du_max`` that
    of the input to the actuator limits.
    """
    distance = np.maximum(np.abs(limits.state_lower - plant.x_op), np.abs(limits.state_upper - plant.x_op))
    q = np.where(np.isfinite(distance) & (distance > 0), 1.0 / np.square(np.where(np.isfinite(distance), distance, 1.0)), 0.0)
    u_distance = np.maximum(np.abs(limits.input_lower - plant.u_op), np.abs(limits.input_upper - plant.u_op))
    return np.diag(q), np.diag(1.0 / np.square(u_distance))


class LinearPolicy(ABC):
    """SB3-style ``predict`` over a pam_envs observation, for controllers of a linear plant.

    Subclasses implement :meth:`_action` (one env's observation to a
    normalized action) and :meth:`_reset` (forget one env's memory).

    Parameters
    ----------
    plant : LinearPlant
        The nominal model (``env.unwrapped.plant``).
    limits : Limits
        The env's limits (``env.unwrapped.limits``); actions are normalized onto its input range.
    observation_layout : mapping
        ``env.unwrapped.observation_layout``: slices of state, previous input and reference preview.

    Attributes
    ----------
    diagnostics : list of dict
        After each :meth:`predict`, one dict per env of the batch: ``solve_time``
        [s], ``status``, ``iterations``, ``fallback`` (None when the primary
        method answered).
    """

    def __init__(self, plant: Any, limits: Any, observation_layout: Mapping[str, slice]) -> None:
        self.plant, self.limits, self.observation_layout = plant, limits, observation_layout
        nx, nu, ny = plant.n_states, plant.n_inputs, plant.n_outputs
        # An env with observe="output" shows only y: the controller then works on an internal
        # observation [x_hat, u_prev, r] that its state estimator builds.
        self._outputs_only = "state" not in observation_layout
        measured_key = "output" if self._outputs_only else "state"
        if measured_key not in observation_layout:
            raise ValueError(f"observation_layout {dict(observation_layout)} has neither 'state' nor 'output'")
        measured, u_prev, reference = (observation_layout[k] for k in (measured_key, "u_prev", "reference"))
        expected = ny if self._outputs_only else nx
        if measured.stop - measured.start != expected or u_prev.stop - u_prev.start != nu:
            raise ValueError(
                f"observation_layout {dict(observation_layout)} does not match the plant ({nx} states, {ny} outputs, {nu} inputs)"
            )
        width = reference.stop - reference.start
        if width < ny or width % ny:
            raise ValueError(f"observation_layout['reference'] must span a multiple of {ny} outputs, got {width} entries")
        self.reference_preview = width // ny
        self.observation_size = max(measured.stop, u_prev.stop, reference.stop)
        self._external = (measured, u_prev, reference)
        if self._outputs_only:
            self._state, self._u_prev, self._reference = slice(0, nx), slice(nx, nx + nu), slice(nx + nu, nx + nu + width)
            self._internal_size = nx + nu + width
        else:
            self._state, self._u_prev, self._reference = measured, u_prev, reference
            self._internal_size = self.observation_size
        self._u_low, self._u_high = limits.input_lower, limits.input_upper
        self._u_half = 0.5 * (limits.input_upper - limits.input_lower)
        self.diagnostics: list[dict[str, Any]] = []
        self._n_envs = 0
        self.estimator: Any = None
        self._estimates: list[NDArray[np.float64] | None] = []

    def _use_estimator(self, offset_free: Any) -> None:
        """``offset_free``: False, True (a default :class:`DisturbanceEstimator` on the outputs) or an estimator.

        The controller then acts on the estimated state and on the reference
        minus the estimated output disturbance, which removes steady-state
        error under model mismatch and constant loads.
        """
        if (offset_free is False or offset_free is None) and not self._outputs_only:
            return
        from controllers.estimation import DisturbanceEstimator

        offset_free = offset_free or True  # an outputs-only observation needs the estimate

        estimator = DisturbanceEstimator(self.plant) if offset_free is True else offset_free
        if not isinstance(estimator, DisturbanceEstimator):
            raise TypeError(f"`offset_free` must be a bool or a DisturbanceEstimator, got {type(offset_free).__name__}")
        if self._outputs_only and tuple(estimator.measured) != tuple(self.plant.output_names):
            raise ValueError(f"the observation holds only the outputs {list(self.plant.output_names)}; the estimator must measure exactly those, not {list(estimator.measured)}")
        missing = [name for name in self.plant.output_names if name not in estimator.measured]
        if missing and tuple(estimator.measured) != tuple(self.plant.output_names):
            raise ValueError(f"offset-free tracking needs the outputs {missing} among the measured quantities {list(estimator.measured)}")
        self.estimator = estimator
        self._output_disturbance = [list(estimator.measured).index(name) for name in self.plant.output_names]

    def _offset_free(self, index: int, observation: NDArray[np.float64]) -> NDArray[np.float64]:
        """The observation with the estimated state and the disturbance-shifted reference."""
        estimator = self.estimator
        measured, u_prev_slice, reference_slice = self._external
        u_prev = observation[u_prev_slice]
        if self._outputs_only:
            y = observation[measured]
            start = None if self._estimates[index] is not None else self.plant.steady_state(y)[0]  # the equilibrium showing y
        else:
            y = estimator.measurement(observation[measured])
            start = observation[measured]
        estimate = self._estimates[index]
        estimate = estimator.initial(start) if estimate is None else estimator.update(estimate, u_prev, y)
        self._estimates[index] = estimate
        shift = np.tile(estimator.disturbance(estimate)[self._output_disturbance], self.reference_preview)
        return np.concatenate([estimator.state(estimate), u_prev, observation[reference_slice] - shift])

    @abstractmethod
    def _action(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Return env ``index``'s normalized action (before clipping to [-1, 1]) and its diagnostics."""

    def _reset(self, index: int) -> None:  # noqa: B027  (an optional hook: stateless controllers keep the no-op)
        """Forget env ``index``'s memory (warm starts, integrators, plans)."""

    def reset(self) -> None:
        """Forget every env's memory."""
        for index in range(self._n_envs):
            self._reset(index)

    def split(self, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """``(x, u_prev, reference)`` of one observation; the reference has shape ``(P, ny)``."""
        return observation[self._state], observation[self._u_prev], observation[self._reference].reshape(self.reference_preview, -1)

    def to_action(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Normalize an absolute input onto the action space (not clipped)."""
        return (u - self._u_low) / self._u_half - 1.0

    def selection(self) -> NDArray[np.float64]:
        """Matrix ``S`` with ``S obs = [x, u_prev, r_{k+1..k+P}]``, for controllers affine in the observation."""
        picks = np.concatenate([np.arange(self._internal_size)[part] for part in (self._state, self._u_prev, self._reference)])
        return np.eye(self._internal_size)[picks]

    def predict(
        self,
        observation: ArrayLike,
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """Return ``(action, state)`` for one observation ``(obs_dim,)`` or a batch ``(n_envs, obs_dim)``.

        Actions are in the env's normalized space ``[-1, 1]``, shaped like the
        observation's batch. ``state`` is passed through (the memory lives in
        the controller); ``episode_start`` (one bool per env) resets it;
        ``deterministic`` is accepted for SB3 compatibility.

        Raises
        ------
        ValueError
            For an observation of the wrong size or with NaN or inf, or an
            ``episode_start`` whose length differs from the batch.
        """
        obs = np.asarray(observation, dtype=np.float64)
        batch = obs if obs.ndim == 2 else obs.reshape(1, -1)
        if obs.ndim not in (1, 2) or batch.shape[1] != self.observation_size:
            raise ValueError(
                f"observation must have shape ({self.observation_size},) or (n_envs, {self.observation_size}), got {obs.shape}; "
                "pass the env's raw observation (not VecNormalize's)"
            )
        if not math.isfinite(np.add.reduce(batch, axis=None)):  # one reduction: NaN and inf both survive a sum
            raise ValueError(f"observation must be finite, got {obs.tolist()}")
        n = batch.shape[0]
        if n > self._n_envs:
            self._grow(n)
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.size not in (1, n):
                raise ValueError(f"episode_start must have one entry per env ({n}), got {starts.size}")
            for index in np.flatnonzero(np.broadcast_to(starts, (n,))):
                self._reset(int(index))
                self._estimates[int(index)] = None
        if obs.ndim == 1:
            action, info = self._action(0, obs if self.estimator is None else self._offset_free(0, obs))
            self.diagnostics = [info]
            return np.minimum(np.maximum(action, -1.0), 1.0).astype(np.float32), state  # np.clip costs twice this
        actions = np.empty((n, self.plant.n_inputs), dtype=np.float32)
        diagnostics = []
        for index, row in enumerate(batch):
            action, info = self._action(index, row if self.estimator is None else self._offset_free(index, row))
            actions[index] = np.clip(action, -1.0, 1.0)
            diagnostics.append(info)
        self.diagnostics = diagnostics
        return actions, state

    def _grow(self, n: int) -> None:
        """Make room for ``n`` envs' memory; subclasses extend their per-env lists here."""
        self._estimates.extend([None] * (n - len(self._estimates)))
        self._n_envs = n
