"""Linear MPC with SB3's ``predict``: :class:`MPCPolicy`, its per-model :class:`MPCDesign`, and :class:`MPCSolveError`."""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from controllers._base import LinearPolicy, SolveInfo, env_model
from controllers.estimation import (
    DisturbanceEstimator,
    StateObserver,
    disturbance_entry,
    make_observer,
    preset_disturbance_model,
    preset_measured,
)
from controllers.lqr import LQRPolicy
from controllers.mpc.qp import QP, build_qp
from controllers.mpc.settings import MPCSettings, settings_for
from controllers.mpc.solvers import DAQPSolver, OSQPSolver, make_solver

if TYPE_CHECKING:
    from controllers._base import EnvLike
    from pam_envs.plant import Limits, LinearPlant

__all__ = ["MPCDesign", "MPCPolicy", "MPCSolveError", "backed_off", "tightened"]


def backed_off(limits: Limits, observer: StateObserver | None, backoff: float) -> Limits:
    """The limits with every finite state bound moved inwards by ``backoff`` standard deviations of the estimate's error.

    The standard deviations are the square roots of the diagonal of the
    estimator's steady-state posterior error covariance (the Kalman filter's,
    for its own disturbance model and noise covariances).

    Parameters
    ----------
    limits : Limits
    observer : StateObserver or None
    backoff : float
        Standard deviations (``MPCSettings.backoff``).

    Returns
    -------
    Limits
        ``limits`` itself when ``backoff`` is 0.

    Raises
    ------
    ValueError
        For a back-off without an observer, or one that leaves a state no room between its bounds.
    """
    if backoff == 0:
        return limits
    if observer is None:
        raise ValueError(
            f"`backoff` ({backoff}) tightens the state bounds by the estimate's error: it needs an offset-free observer (offset_free=True)"
        )
    nx = len(limits.state_names)
    sigma = np.sqrt(np.clip(np.diag(observer.estimator.posterior_covariance)[:nx], 0.0, None))
    return limits.moved_in(backoff * sigma, f"`backoff` ({backoff} standard deviations of {sigma.tolist()})")


def tightened(limits: Limits, plant: LinearPlant, bound: float | tuple[float, ...]) -> Limits:
    """The limits with every finite state bound moved inwards by the one-step effect of a bounded disturbance.

    A disturbance ``w`` on the model's unmeasured inputs (``plant.ed``, held over
    a step) with ``|w_j| <= bound_j`` moves the next state by at most
    ``|E_d| bound`` in each state; the tightened bounds leave that room, so a
    plan whose first state keeps them lands inside the true ones
    (``MPCSettings.disturbance_bound``).

    Parameters
    ----------
    limits : Limits
    plant : LinearPlant
        The model whose ``ed`` carries the disturbance.
    bound : float or tuple of float
        One bound for every disturbance input, or one each.

    Returns
    -------
    Limits
        ``limits`` itself when every bound is 0.

    Raises
    ------
    ValueError
        For a bound on a model without disturbance inputs, a count of bounds that is not theirs, or a
        tightening that leaves a state no room between its bounds.
    """
    w = np.atleast_1d(np.asarray(bound, dtype=np.float64))
    if not np.any(w):
        return limits
    ed = plant.ed
    if ed.shape[1] == 0:
        raise ValueError(
            f"`disturbance_bound` ({bound}) tightens the state bounds for the model's disturbance inputs, and this model has none"
        )
    if w.size == 1:
        w = np.full(ed.shape[1], w[0])
    if w.size != ed.shape[1]:
        raise ValueError(
            f"`disturbance_bound` has {w.size} values; the model has {ed.shape[1]} disturbance inputs "
            f"{list(plant.disturbance_names)}: give one each, or one for all"
        )
    margin = np.abs(ed) @ w
    return limits.moved_in(margin, f"`disturbance_bound` ({bound})")


class MPCSolveError(RuntimeError):
    """The MPC's QP failed (infeasible, or the solver gave up) and ``strict=True`` forbids a fallback."""


@dataclass(eq=False)
class MPCDesign:
    """One linear model's MPC: its QP, that QP on the observation the policy acts on, and the action at its operating input.

    Parameters
    ----------
    plant : LinearPlant
        The model.
    qp : QP
        The QP in ``theta = [dx0, du_prev, dR]`` (deviations from the model's operating point).
    observation_qp : QP
        The same QP in the observation itself: ``theta = S obs + theta_offset``.
    theta_offset : ndarray
        ``-[x_op, u_op, y_op, ...]``.
    action_op : ndarray, shape (nu,)
        The normalized action of the operating input (a move is relative to it).
    soft_qp, observation_soft_qp : QP, optional
        The soft-constrained retry of a hard-constrained design, built when first needed.
    """

    plant: LinearPlant
    qp: QP
    observation_qp: QP
    theta_offset: NDArray[np.float64]
    action_op: NDArray[np.float64]
    soft_qp: QP | None = None
    observation_soft_qp: QP | None = None


class MPCPolicy(LinearPolicy):
    """Linear MPC on the nominal model with SB3's ``predict`` (docs/design.md's formulation).

    Each step solves, in deviations from the operating point and with
    ``x_0`` the observed state::

        min  sum_{i=1..p} |x_i - xs_i|_Q^2  (Q -> P_f at i = p if terminal_cost="lqr")
           + sum_{j=0..m-1} |u_j - us_j|_R^2 + |u_j - u_{j-1}|_{R_delta}^2
        s.t. x_{i+1} = Ad x_i + Bd u_i,  u_j = u_{m-1} for j >= m,
             u_min <= u_j <= u_max,  |u_j - u_{j-1}| <= rate dt  (u_{-1} = u_prev observed),
             x_min <= x_i <= x_max  (hard, soft with slacks, or none)

    where ``(xs_i, us_{i-1})`` is the equilibrium whose output is ``r_{k+i}``
    (the last previewed sample is held beyond the preview). The QP's matrices
    do not depend on the state: the solver is set up once per env of a batch,
    and each step only updates its vectors and warm-starts.

    A failed solve never crashes an episode: a soft-constrained retry (when
    the state bounds were hard; always solved by DAQP, which handles the
    slack QP in a few iterations where OSQP stalls), then the next move of
    the last plan (while it has moves of its own left: m - 1 times), then
    saturated LQR; ``diagnostics[i]["fallback"]`` says which answered and
    ``fallback_counts`` counts them. ``strict=True`` raises :class:`MPCSolveError`
    instead.

    Variants change the model: :meth:`design` is the hook that builds the QP
    of one linear model (adaptive MPC re-condenses it fast), :meth:`solve`
    solves a design for one env with every fallback, and :meth:`act` (the
    :class:`~controllers._base.LinearPolicy` hook) picks the design, here
    always the nominal one.

    Parameters
    ----------
    plant : LinearPlant
        The nominal model.
    limits : Limits
        The env's limits.
    observation_layout : mapping of str to slice
        The env's observation layout.
    settings : MPCSettings
        Horizons, weights, constraint handling, formulation, solver (Bryson's rule for weights left None).
    observer : StateObserver, optional
        Solve from an offset-free estimate (:func:`~controllers.estimation.make_observer`).

    Attributes
    ----------
    q, r, r_delta : ndarray
        The weight matrices in use.
    soft_penalty : (float, float)
        ``(rho1, rho2)`` of the soft constraints and of the soft retry.
    nominal : MPCDesign
        The design of ``plant``.
    qp, soft_qp : QP
        The nominal design's QP and its soft retry (None when there is none).
    constraint_limits : Limits
        The limits the QP imposes: ``limits`` with the state bounds backed off
        by ``settings.backoff`` standard deviations of the estimate's error, and
        tightened by the one-step effect of ``settings.disturbance_bound`` (:func:`tightened`).
    lqr : LQRPolicy
        The last fallback, on the same model and weights.
    fallback_counts : dict of str to int
        How often each fallback answered.

    Raises
    ------
    ValueError
        For weights that fail their checks (the message names them).
    """

    def __init__(
        self,
        plant: LinearPlant,
        limits: Limits,
        observation_layout: Mapping[str, slice],
        settings: MPCSettings | None = None,
        *,
        observer: StateObserver | None = None,
    ) -> None:
        super().__init__(plant, limits, observation_layout, observer)
        settings = MPCSettings() if settings is None else settings
        if settings.state_constraints == "soft" and settings.solver == "osqp":
            warnings.warn(
                "OSQP converges slowly on soft-constrained MPC QPs (thousands of iterations, often its "
                "iteration limit); use solver='daqp', or the default state_constraints='hard', whose soft retry runs on DAQP",
                stacklevel=3,
            )
        self.settings = settings
        self.constraint_limits = tightened(backed_off(limits, observer, settings.backoff), plant, settings.disturbance_bound)
        self.q, self.r, self.r_delta = settings.weights(plant, limits)
        self.soft_penalty = settings.penalty(self.q, self.r, limits)
        # Every design takes the resolved weights and penalty, so a variant's models share them.
        # A variant's designs (other models) then share these exact matrices and penalty with the nominal one.
        self._qp_settings = replace(settings, q=self.q, r=self.r, r_delta=self.r_delta, soft_penalty=self.soft_penalty)
        # The last fallback acts on what act() sees: with an observer, offset-free on the same estimator (its
        # targets move with the estimated disturbance), through an observer of its own that it never runs here.
        lqr_observer = None if observer is None else StateObserver(observer.estimator, plant, observation_layout)
        # An MPC that weighs only moves (R = 0: the reward-matched one) gives its LQR the move weight as input weight.
        lqr_r = self.r if np.all(np.linalg.eigvalsh(0.5 * (self.r + self.r.T)) > 0.0) else self.r + self.r_delta
        self.lqr = LQRPolicy(plant, limits, observation_layout, q=self.q, r=lqr_r, observer=lqr_observer)
        self._has_state_bounds = bool(np.any(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper)))
        self._selection = self.selection()
        self.nominal = self.design(plant)
        self.qp, self.soft_qp = self.nominal.qp, self.soft(self.nominal)
        # Solvers are set up at the nominal operating point (any parameter would do).
        # Any observation would do for the setup; the operating point keeps the first vectors well scaled.
        self._setup_observation = np.zeros(self._internal_size)
        self._setup_observation[self._selection.argmax(axis=1)] = -self.nominal.theta_offset
        self._solvers: dict[int, OSQPSolver | DAQPSolver] = {}
        self._soft_solvers: dict[int, DAQPSolver | OSQPSolver] = {}
        self._plans: dict[int, NDArray[np.float64]] = {}
        self._plan_ages: dict[int, int] = {}
        self.fallback_counts: dict[str, int] = {"soft": 0, "shifted": 0, "lqr": 0}

    # Settings as attributes, for reading (and for the tests' and users' habits).
    @property
    def horizon(self) -> int:
        """Prediction horizon p."""
        return self.settings.horizon

    @property
    def control_horizon(self) -> int:
        """Control horizon m."""
        return self.settings.control_horizon

    @property
    def terminal_cost(self) -> str:
        """``"none"`` or ``"lqr"``."""
        return self.settings.terminal_cost

    @property
    def state_constraints(self) -> str:
        """``"hard"``, ``"soft"`` or ``"none"``."""
        return self.settings.state_constraints

    @classmethod
    def from_env(
        cls,
        env: EnvLike,
        settings: MPCSettings | None = None,
        *,
        offset_free: bool | str | DisturbanceEstimator = False,
        **overrides: Any,
    ) -> MPCPolicy:
        """Build from an env's nominal model.

        Parameters
        ----------
        env : gymnasium.Env
            A pam_envs env (wrapped or vectorized).
        settings : MPCSettings, optional
            The settings to start from; by default the preset's
            (:meth:`MPCSettings.from_tuning` of ``params.tuning``).
        offset_free : bool, str or DisturbanceEstimator
            Compose an offset-free observer: True on the preset's disturbance model
            (``tuning.disturbance_model``), or a model name, or an estimator.
        **overrides
            :class:`MPCSettings` fields to replace (``horizon=30``, ``solver="daqp"``, ...).

        Returns
        -------
        MPCPolicy

        Raises
        ------
        ValueError
            For an invalid setting (the message names it).
        TypeError
            For a keyword that is not an :class:`MPCSettings` field.
        """
        plant, limits, layout, params = env_model(env)
        observer = make_observer(plant, layout, offset_free, preset_disturbance_model(params), preset_measured(params))
        return cls(plant, limits, layout, settings_for(params, settings, overrides), observer=observer)

    def design(self, plant: LinearPlant) -> MPCDesign:
        """The hook that builds the MPC of one linear model (its soft retry is built when first needed).

        Parameters
        ----------
        plant : LinearPlant
            A model with the nominal one's sizes, names and ``dt``.

        Returns
        -------
        MPCDesign
        """
        qp = build_qp(plant, self.constraint_limits, self._qp_settings, self.reference_preview, self.disturbance_of(plant))
        # The solvers take the observation: theta = S obs - [x_op, u_op, y_op ..., 0 (d is a deviation already)].
        theta_op = self.theta_op(plant)
        # action = (u - u_low) / half - 1 = z_u0 + (u_op - u_low) / half - 1, since z_u = (u - u_op) / half.
        return MPCDesign(plant, qp, qp.reparametrized(self._selection, -theta_op), -theta_op, self.to_action(plant.u_op))

    def disturbance_of(self, plant: LinearPlant) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """``(G, H)`` of the observer's disturbance for one model, or None without an observer.

        Parameters
        ----------
        plant : LinearPlant
            The model (a local linearization enters the disturbance through its own ``Bd`` or ``Ed``).

        Returns
        -------
        (ndarray, ndarray) or None
        """
        if self.observer is None:
            return None
        h = self.observer.h
        return disturbance_entry(self.observer.estimator.model, plant, h.shape[1]), h

    def theta_op(self, plant: LinearPlant) -> NDArray[np.float64]:
        """The QP parameter at a model's operating point, ``[x_op, u_op, y_op (P times), 0 (nd)]``.

        Parameters
        ----------
        plant : LinearPlant

        Returns
        -------
        ndarray
        """
        nd = 0 if self.observer is None else self.observer.h.shape[1]
        return np.concatenate([plant.x_op, plant.u_op, np.tile(plant.y_op, self.reference_preview), np.zeros(nd)])

    def soft(self, design: MPCDesign) -> QP | None:
        """The soft-constrained retry of a hard-constrained design, built once.

        Parameters
        ----------
        design : MPCDesign

        Returns
        -------
        QP or None
            None when the state constraints are not hard or there are no state bounds.
        """
        if self.settings.state_constraints != "hard" or not self._has_state_bounds:
            return None
        if design.soft_qp is None:
            soft = replace(self._qp_settings, state_constraints="soft")
            design.soft_qp = build_qp(
                design.plant, self.constraint_limits, soft, self.reference_preview, self.disturbance_of(design.plant)
            )
            design.observation_soft_qp = design.soft_qp.reparametrized(self._selection, design.theta_offset)
        return design.soft_qp

    @property
    def setup_observation(self) -> NDArray[np.float64]:
        """The observation the solvers' workspaces are set up at (any would do; the operating point's is well scaled)."""
        return self._setup_observation.copy()

    def reset_memory(self, index: int) -> None:
        """Forget env ``index``'s last plan (its solver's warm start stays: it only speeds the next solve).

        Parameters
        ----------
        index : int
            The env's position in the batch.
        """
        self._plans.pop(index, None)

    def act(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], SolveInfo]:
        """Solve the nominal design for env ``index`` (see :meth:`solve`).

        Parameters
        ----------
        index : int
            The env's position in the batch.
        observation : ndarray

        Returns
        -------
        action : ndarray, shape (nu,)
        info : SolveInfo
        """
        return self.solve(index, observation, self.nominal)

    def solve(self, index: int, observation: NDArray[np.float64], design: MPCDesign) -> tuple[NDArray[np.float64], SolveInfo]:
        """Solve one design's QP for env ``index``, with every fallback.

        Parameters
        ----------
        index : int
            The env's position in the batch (its solver workspace and plan).
        observation : ndarray
            The observation :meth:`act` sees.
        design : MPCDesign
            The model to control with this step.

        Returns
        -------
        action : ndarray, shape (nu,)
            Normalized, not yet clipped.
        info : SolveInfo

        Raises
        ------
        MPCSolveError
            On a failed solve with ``strict=True``.
        """
        start = time.perf_counter()
        solver = self._solvers.get(index)
        if solver is None:
            solver = self._solvers[index] = make_solver(
                self.settings.solver, design.observation_qp, self.settings.solver_settings, self._setup_observation
            )
        # Another design (adaptive MPC's new model): same structure, so the workspace is updated, not rebuilt.
        elif solver.source is not design.observation_qp:
            solver.load(design.observation_qp)
        solution, status, iterations = solver.solve(observation)
        if solution is not None:  # the common case, kept short: it is most of a step's Python
            qp, nu = design.qp, self.plant.n_inputs
            plan = solution[qp.input_index : qp.input_index + self.settings.control_horizon * nu]
            self._plans[index], self._plan_ages[index] = plan, 0
            action = design.action_op + plan[:nu]
            return action, {
                "solve_time": time.perf_counter() - start,
                "status": status,
                "iterations": iterations,
                "fallback": None,
            }
        return self._fall_back(index, observation, design, start, status, iterations)

    def _fall_back(
        self, index: int, observation: NDArray[np.float64], design: MPCDesign, start: float, status: str, iterations: int
    ) -> tuple[NDArray[np.float64], SolveInfo]:
        """After a failed solve: the soft retry, the shifted plan, saturated LQR (see :meth:`solve`)."""
        nu, m = self.plant.n_inputs, self.settings.control_horizon
        qp, solution = design.qp, None
        if self.settings.strict:
            x, u_prev, _ = self.split(observation)
            raise MPCSolveError(f"MPC solve failed ({status}) at x = {x.tolist()}, u_prev = {u_prev.tolist()}")
        if self.soft(design) is not None:
            soft_qp = design.observation_soft_qp
            assert soft_qp is not None  # built by soft() with design.soft_qp
            soft_solver = self._soft_solvers.get(index)
            if soft_solver is None or soft_solver.source is not soft_qp:
                # The soft retry always runs on DAQP: on these slack QPs OSQP's ADMM stalls for
                # thousands of iterations (the slack bound's multiplier is about rho1), DAQP takes a few.
                settings = self.settings.solver_settings if self.settings.solver == "daqp" else {}
                soft_solver = self._soft_solvers[index] = make_solver("daqp", soft_qp, settings, self._setup_observation)
            solution, status, more = soft_solver.solve(observation)
            iterations += more
            qp = design.soft_qp  # type: ignore[assignment]
        plan = self._plans.get(index)
        if solution is not None:
            plan = solution[qp.input_index : qp.input_index + m * nu]
            self._plans[index], self._plan_ages[index] = plan, 0
            fallback = "soft"
        elif plan is not None and self._plan_ages[index] + 1 < m:
            # The last plan still has moves of its own left: take the next one.
            plan = np.concatenate([plan[nu:], plan[-nu:]])
            self._plans[index] = plan
            self._plan_ages[index] += 1
            fallback = "shifted"
        else:
            self._plans.pop(index, None)
            fallback = "lqr"
        self.fallback_counts[fallback] += 1
        action = self.lqr.action(observation) if fallback == "lqr" else design.action_op + plan[:nu]  # type: ignore[index]
        return action, {
            "solve_time": time.perf_counter() - start,
            "status": status,
            "iterations": iterations,
            "fallback": fallback,
        }
