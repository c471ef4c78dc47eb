"""Koopman MPC: a condensed linear MPC on a lifted Koopman model (:mod:`controllers.identification` fits it)."""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers._base import LinearPolicy, SolveInfo, env_model
from controllers.identification import KoopmanModel
from controllers.mpc.linear import MPCSolveError
from controllers.mpc.qp import (
    QP,
    RowBuilder,
    disturbance_predictions,
    hold_pattern,
    move_differences,
    prediction_matrices,
    rate_bounds,
)
from controllers.mpc.settings import MPCSettings, settings_for
from controllers.mpc.solvers import DAQPSolver, OSQPSolver, make_solver
from controllers.weights import weight_matrix

if TYPE_CHECKING:
    from controllers._base import EnvLike
    from pam_envs.plant import Limits, LinearPlant

__all__ = ["DISTURBANCE_GAIN", "MOVE_WEIGHT", "OUTPUT_WEIGHT", "KoopmanMPCPolicy"]

DISTURBANCE_GAIN = 0.5
"""Default gain of offset-free Koopman MPC's lifted-disturbance filter: half of each step's residual innovation."""

OUTPUT_WEIGHT = 1e6
"""Default output-error weight: 1e6 per m^2 (1 per mm), as the PAM presets' contraction weight."""
MOVE_WEIGHT = 0.04
"""Default move weight R_delta [per V^2]: a 5 V move costs as much as a 1 mm error.

Lower tracks closer and moves the valve more. It is the largest weight that
keeps the EMG tracking within 20 % of the NRMSE at 0.001, on PAMNonlinear-v0's
seeds 100-104 (which no evaluation uses), the rule the muscle presets'
``input_rate`` follows (``experiments/tune_input_rate.py``): 0.001 / 0.01 / 0.04 /
0.1 gave 2.8 / 3.1 / 3.4 / 3.7 % NRMSE at a mean |du/dt| of 123 / 93 / 80 / 68 V/s.
"""


class KoopmanMPCPolicy(LinearPolicy):
    """Condensed linear MPC on a lifted Koopman model, with SB3's ``predict``.

    Each step lifts the observed window, ``z_0 = psi(x_k, ...)``, and solves,
    with ``y = C x = C z[:n_x]`` and moves ``u_0 .. u_{m-1}`` held after m::

        min  sum_{i=1..p} |y_i - r_{k+i}|_Q^2 + sum_{j<m} |u_j - u_{j-1}|_{R_delta}^2
        s.t. z_{i+1} = A z_i + B u_i,  u_min <= u_j <= u_max,  |u_j - u_{j-1}| <= rate dt,
             x_min <= z_i[:n_x] <= x_max   (hard, or none; dropped on a failed solve)

    The predictions are linear in ``z_0`` and the moves, so ``z_0`` enters
    only the linear cost and the bounds: the QP has the m moves as variables,
    is set up once, and each step updates its vectors (as :class:`MPCPolicy`).
    There is no input-level weight: the move weight and the lifted model's
    own steady state decide the input, so tracking is offset-free as far as
    the model is right.

    Offset-free (``offset_free=True``) estimates a constant lifted
    disturbance ``w`` in ``z_{i+1} = A z_i + B u_i + w``: every lifted
    coordinate is a known function of the measured window, so the one-step
    residual ``psi(window_k) - A psi(window_{k-1}) - B u_{k-1}`` is measured,
    and ``w`` follows it through a first-order filter (``disturbance_gain``).
    At a steady state ``w`` makes the measured point a fixed point of the
    lifted model, so the MPC's predictions agree with the plant there and
    the output settles on its reference whatever the model's error (a force,
    a stiffer spring). A disturbance entering the original state alone
    would not propagate through the lifted coordinates consistently; this
    is the Koopman counterpart of the linear MPCs' disturbance estimator.

    A failed solve never crashes an episode: the QP
    without state bounds, then the previous input held (``strict=True`` raises
    :class:`~controllers.mpc.MPCSolveError` instead).

    Parameters
    ----------
    plant : LinearPlant
        The env's nominal model: it gives the sizes and ``C``.
    limits : Limits
        The env's limits.
    observation_layout : mapping of str to slice
        The env's observation layout (the state must be observed).
    model : KoopmanModel
        The lifted model.
    settings : MPCSettings, optional
        Horizons, ``r_delta`` (the move weight; :data:`MOVE_WEIGHT` by
        default), ``state_constraints`` ("hard" or "none"), solver, solver
        settings, ``strict``. Its ``q`` and ``r`` must be None (this MPC weighs
        the output and the moves), its formulation condensed and its terminal cost "none".
    output_weight : array_like
        Output-error weight Q per output (:data:`OUTPUT_WEIGHT`).
    offset_free : bool
        Estimate and predict with the lifted disturbance ``w`` (see above).
    disturbance_gain : float
        The filter's gain in (0, 1]: the fraction of each step's residual innovation taken into ``w``.

    Raises
    ------
    ValueError
        For an outputs-only observation, a model of other sizes or sample
        time than the env's, settings this MPC cannot honour, or a ``disturbance_gain`` outside (0, 1].
    """

    def __init__(
        self, plant: LinearPlant, limits: Limits, observation_layout: Mapping[str, slice], model: KoopmanModel,
        settings: MPCSettings | None = None, *, output_weight: ArrayLike = OUTPUT_WEIGHT, offset_free: bool = False,
        disturbance_gain: float = DISTURBANCE_GAIN,
    ) -> None:  # fmt: skip
        if "state" not in observation_layout:
            raise ValueError("KoopmanMPCPolicy lifts the measured state: make the env with observe='state'")
        if not (np.isfinite(disturbance_gain) and 0 < disturbance_gain <= 1):
            raise ValueError(f"`disturbance_gain` must be in (0, 1], got {disturbance_gain}")
        super().__init__(plant, limits, observation_layout)
        self.offset_free, self.disturbance_gain = bool(offset_free), float(disturbance_gain)
        if model.n_states != plant.n_states or model.b.shape[1] != plant.n_inputs:
            raise ValueError(
                f"the Koopman model has {model.n_states} states and {model.b.shape[1]} inputs, the env's plant {plant.n_states} and {plant.n_inputs}"
            )
        if not np.isclose(model.dt, plant.dt):
            raise ValueError(f"the Koopman model was fitted at dt = {model.dt} s, the env steps at {plant.dt} s")
        settings = MPCSettings(r_delta=MOVE_WEIGHT) if settings is None else settings
        unsupported = {
            "q": settings.q is not None, "r": settings.r is not None, "terminal_cost": settings.terminal_cost != "none",
            "formulation": settings.formulation != "condensed", "state_constraints": settings.state_constraints == "soft",
            "backoff": settings.backoff != 0, "disturbance_bound": bool(np.any(settings.disturbance_bound)),
        }  # fmt: skip
        refused = [name for name, bad in unsupported.items() if bad]
        if refused:
            raise ValueError(
                f"KoopmanMPCPolicy cannot honour the settings {refused}: it weighs the output error (`output_weight`) and the moves "
                "(`r_delta`), is condensed, has no terminal cost, takes hard or no state bounds, and no back-off or tightening (its lifted filter has no error covariance, its lifted model no disturbance input)"
            )
        self.model, self.settings = model, settings
        self.q = weight_matrix(output_weight, "output_weight", plant.n_outputs, positive_definite=False)
        self.r_delta = weight_matrix(settings.r_delta, "r_delta", plant.n_inputs, positive_definite=True)
        self.qp = self._build(state_bounds=settings.state_constraints == "hard")
        self.relaxed_qp = self._build(state_bounds=False)
        self._setup_parameters = np.zeros(self.qp.n_parameters)
        self._setup_parameters[: model.a.shape[0]] = model.lift(model.lifting.shift)
        self._solvers: dict[int, OSQPSolver | DAQPSolver] = {}
        self._relaxed_solvers: dict[int, OSQPSolver | DAQPSolver] = {}
        self._windows: dict[int, list[NDArray[np.float64]]] = {}
        self._previous_lifted: dict[int, NDArray[np.float64]] = {}
        self._disturbances: dict[int, NDArray[np.float64]] = {}
        self.fallback_counts: dict[str, int] = {"relaxed": 0, "hold": 0}

    @property
    def horizon(self) -> int:
        """Prediction horizon p."""
        return self.settings.horizon

    @property
    def control_horizon(self) -> int:
        """Control horizon m."""
        return self.settings.control_horizon

    @classmethod
    def from_env(
        cls,
        env: EnvLike,
        model: KoopmanModel | str | Path,
        settings: MPCSettings | None = None,
        *,
        output_weight: ArrayLike = OUTPUT_WEIGHT,
        offset_free: bool = False,
        **overrides: Any,
    ) -> KoopmanMPCPolicy:
        """Build from an env and a model.

        Parameters
        ----------
        env : gymnasium.Env
            A pam_envs env (its model fitted by ``fit_koopman.py``).
        model : KoopmanModel, str or Path
            The model, or the path of its ``.npz``.
        settings : MPCSettings, optional
            By default the preset's horizons with :data:`MOVE_WEIGHT` as ``r_delta``.
        output_weight : array_like
            Output-error weight.
        offset_free : bool
            Estimate and predict with a lifted disturbance (see the class docstring).
        **overrides
            :class:`MPCSettings` fields to replace.

        Returns
        -------
        KoopmanMPCPolicy

        Raises
        ------
        FileNotFoundError
            If the model file does not exist (the message gives the fitting command).
        TypeError
            For an ``offset_free`` that is not a bool.
        """
        plant, limits, layout, params = env_model(env)
        if not isinstance(model, KoopmanModel):
            model = KoopmanModel.load(model)
        if settings is None:
            settings = settings_for(params, None, {"r_delta": MOVE_WEIGHT}, weights=False)
        if not isinstance(offset_free, bool):
            raise TypeError(
                f"Koopman MPC's `offset_free` is a bool (it estimates a lifted disturbance, with no model to name), got {offset_free!r}"
            )
        settings = settings_for(params, settings, overrides)
        return cls(plant, limits, layout, model, settings, output_weight=output_weight, offset_free=offset_free)

    def _build(self, state_bounds: bool) -> QP:
        """The QP in the moves normalized to [-1, 1], affine in ``theta = [z_0, u_prev, r_{k+1..k+P}, d]``."""
        model, plant, limits = self.model, self.plant, self.limits
        # The lifted disturbance w (nz entries) enters every lifted coordinate: G = I.
        nd = model.a.shape[0] if self.offset_free else 0
        lifted_g = np.eye(nd)
        a, b = model.a, model.b
        nz, nu, ny, nx = a.shape[0], b.shape[1], plant.n_outputs, plant.n_states
        p, m, preview = self.horizon, self.control_horizon, self.reference_preview
        half = 0.5 * (limits.input_upper - limits.input_lower)
        centre = 0.5 * (limits.input_upper + limits.input_lower)
        # Predicted states X_i = Phi_i z0 + sum_j Gamma_ij u_j (moves held after m): the x rows of the lifted predictions.
        lifted_phi, lifted_gamma = prediction_matrices(a, b, p, m)
        # Only the original state's rows of the lifted predictions enter the cost and the bounds.
        rows_x = (np.arange(p)[:, None] * nz + np.arange(nx)[None, :]).ravel()
        phi, gamma = lifted_phi[rows_x], lifted_gamma[rows_x]
        # An estimated disturbance moves the lifted predictions (through the lifted G) and the outputs (H).
        psi = disturbance_predictions(lifted_phi, lifted_g, p)[rows_x] if nd else np.zeros((p * nx, 0))
        hb = np.kron(np.eye(m), np.diag(half))
        c1 = np.tile(centre, m)
        out = np.kron(np.eye(p), plant.c)  # Y = out X (D u ignored: the plants here have D = 0)
        q_bar = np.kron(np.eye(p), self.q)
        hold_r = np.kron(hold_pattern(p, preview), np.eye(ny))
        difference, first = move_differences(m, nu)
        rd_bar = np.kron(np.eye(m), self.r_delta)
        g = out @ gamma  # Y = out phi z0 + g U
        hessian = hb @ (g.T @ q_bar @ g + difference.T @ rd_bar @ difference) @ hb
        hessian = 0.5 * (hessian + hessian.T)
        n_theta = nz + nu + preview * ny + nd
        output_d = out @ psi  # Y += output_d w
        linear_map = np.hstack(
            [
                hb @ g.T @ q_bar @ out @ phi,
                -hb @ difference.T @ rd_bar @ first,
                -hb @ g.T @ q_bar @ hold_r,
                hb @ g.T @ q_bar @ output_d,
            ]
        )
        # Moves are normalized about the range's centre: the constant part of the cost lands here.
        linear0 = hb @ (g.T @ q_bar @ g @ c1 + difference.T @ rd_bar @ first @ centre)
        rows = RowBuilder(m * nu)
        rows.add(
            np.eye(m * nu), np.full(m * nu, -1.0), np.zeros((m * nu, n_theta)), np.full(m * nu, 1.0), np.zeros((m * nu, n_theta))
        )
        picks, step = rate_bounds(limits, plant.dt, m)
        if picks.size:
            rate_map = np.zeros((picks.size, n_theta))
            rate_map[:, nz : nz + nu] = first[picks]
            offset = (first @ centre)[picks]
            rows.add((difference @ hb)[picks], -step - offset, rate_map, step - offset, rate_map)
        bounded = (
            np.flatnonzero(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper))
            if state_bounds
            else np.array([], dtype=int)
        )
        if bounded.size:
            picks = np.concatenate([i * nx + bounded for i in range(p)])
            state_map = np.zeros((picks.size, n_theta))
            state_map[:, :nz] = -phi[picks]
            state_map[:, n_theta - nd :] = -psi[picks]
            base = (gamma @ c1)[picks]
            rows.add(
                (gamma @ hb)[picks],
                np.tile(limits.state_lower[bounded], p) - base,
                state_map,
                np.tile(limits.state_upper[bounded], p) - base,
                state_map,
            )
        return rows.qp(hessian, linear0, linear_map, input_index=0, n_moves=m)

    def _lifted_disturbance(self, index: int, lifted: NDArray[np.float64], u_prev: NDArray[np.float64]) -> NDArray[np.float64]:
        """Update env ``index``'s lifted disturbance with this step's residual and return it."""
        previous = self._previous_lifted.get(index)
        w = self._disturbances.get(index, np.zeros(lifted.size))
        if previous is not None:
            innovation = lifted - (self.model.a @ previous + self.model.b @ u_prev + w)
            w = w + self.disturbance_gain * innovation
        self._previous_lifted[index], self._disturbances[index] = lifted, w
        return w

    def reset_memory(self, index: int) -> None:
        """Forget env ``index``'s delay window and lifted disturbance.

        Parameters
        ----------
        index : int
            The env's position in the batch.
        """
        self._windows.pop(index, None)
        self._previous_lifted.pop(index, None)
        self._disturbances.pop(index, None)

    def window(self, index: int, x: NDArray[np.float64], u_prev: NDArray[np.float64]) -> NDArray[np.float64]:
        """The delay window of env ``index`` after observing a state.

        Parameters
        ----------
        index : int
            The env's position in the batch.
        x : ndarray, shape (nx,)
            The observed state.
        u_prev : ndarray, shape (nu,)
            The input that led to it.

        Returns
        -------
        ndarray
            ``[x_k, ..., x_{k-d}, u_{k-1}, ..., u_{k-d}]`` (at an episode's start, the first state and input repeated).
        """
        delays = self.model.delays
        if delays == 0:
            return x
        history = self._windows.get(index)
        if history is None:  # at rest before the episode: the first state and input repeated
            history = [x] * (delays + 1) + [u_prev] * delays
        else:
            states, inputs = history[: delays + 1], history[delays + 1 :]
            history = [x, *states[:-1], u_prev, *inputs[:-1]]
        self._windows[index] = history
        return np.concatenate(history)

    def act(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], SolveInfo]:
        """Lift the window and solve the QP, with its fallbacks (see the class docstring).

        Parameters
        ----------
        index : int
            The env's position in the batch.
        observation : ndarray

        Returns
        -------
        action : ndarray, shape (nu,)
        info : SolveInfo

        Raises
        ------
        MPCSolveError
            On a failed solve with ``strict=True``.
        """
        start = time.perf_counter()
        x, u_prev, reference = self.split(observation)
        lifted = self.model.lift(self.window(index, x, u_prev))
        if self.offset_free:
            theta = np.concatenate([lifted, u_prev, reference.ravel(), self._lifted_disturbance(index, lifted, u_prev)])
        else:
            theta = np.concatenate([lifted, u_prev, reference.ravel()])
        settings = self.settings
        solver = self._solvers.get(index)
        if solver is None:
            solver = self._solvers[index] = make_solver(
                settings.solver, self.qp, settings.solver_settings, self._setup_parameters
            )
        solution, status, iterations = solver.solve(theta)
        fallback = None
        if solution is None and settings.strict:
            raise MPCSolveError(f"Koopman MPC solve failed ({status}) at x = {x.tolist()}, u_prev = {u_prev.tolist()}")
        if solution is None:
            relaxed = self._relaxed_solvers.get(index)
            if relaxed is None:
                relaxed = self._relaxed_solvers[index] = make_solver(
                    settings.solver, self.relaxed_qp, settings.solver_settings, self._setup_parameters
                )
            solution, status, more = relaxed.solve(theta)
            iterations += more
            fallback = "relaxed"
        if solution is None:
            fallback = "hold"
            action = self.to_action(u_prev)
        else:
            action = solution[: self.plant.n_inputs]
        if fallback is not None:
            self.fallback_counts[fallback] += 1
        return action, {
            "solve_time": time.perf_counter() - start,
            "status": status,
            "iterations": iterations,
            "fallback": fallback,
        }
