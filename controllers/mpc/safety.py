"""A predictive safety filter for any policy: :class:`SafetyFilter`, its settings, and its terminal set.

Model predictive safety certification (Wabersich and Zeilinger, 2018/2021;
safe-control-gym's MPSC) on the linear model, in normalized actions. Each step::

    min  |u_0 - u_policy|_W^2 + delta sum_{j=1..N-1} |u_j - u_{j-1}|^2
    s.t. x_{i+1} = Ad x_i + Bd u_i + G d,   u_min <= u_j <= u_max,   |u_j - u_{j-1}| <= rate dt,
         x_min <= x_i <= x_max (i = 1..N),   (x_N - xs, xs) in O,   xs = (I - Ad)^-1 (Bd u_{N-1} + G d)

The terminal set ``O`` holds the states from which *holding the last input*
keeps every state bound forever, with that input's equilibrium ``xs`` at
least ``margin`` of each bound's span inside the bounds: the maximal
admissible set of the error ``e = x - xs`` under ``e+ = Ad e``, for every
``xs``, computed once per model by Gilbert and Tan's finite determination
(:func:`held_input_set`). Why this set and not the LQR invariant set of
MPSC: both plants here are stable and track references across their whole
range, and a set around one operating point would forbid most of it;
holding an input is always possible, and from ``O`` it stays safe. It makes
the filter recursively feasible on the nominal model: the last plan shifted
by one step, its last input held once more, is feasible at the next step.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Literal, get_args

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linprog

from controllers._base import LinearPolicy, SolveInfo, env_model
from controllers.estimation import (
    DisturbanceEstimator,
    Predictor,
    StateObserver,
    disturbance_entry,
    linear_predictor,
    make_observer,
    preset_disturbance_model,
)
from controllers.mpc.qp import QP, RowBuilder, disturbance_predictions, move_differences, prediction_matrices
from controllers.mpc.solvers import DAQPSolver, OSQPSolver, make_solver
from controllers.weights import weight_matrix

if TYPE_CHECKING:
    from stable_baselines3.common.type_aliases import PolicyPredictor

    from controllers._base import EnvLike
    from pam_envs.plant import Limits, LinearPlant

__all__ = [
    "AdaptiveSafetyFilter",
    "FilterSettings",
    "FilteredActions",
    "NonlinearSafetyFilter",
    "SafetyFilter",
    "build_filter_qp",
    "env_disturbance_step",
    "held_input_rows",
    "held_input_set",
    "simulator_step",
    "tightened",
]

Solver = Literal["daqp", "osqp"]


@dataclass(frozen=True)
class FilterSettings:
    """How a :class:`SafetyFilter` plans and solves.

    Parameters
    ----------
    horizon : int
        N: the inputs planned before the last one is held (default 10, as MPC's p).
    margin : float
        How far inside its bounds the held input's equilibrium must lie, as
        a fraction of each bound's span (0 < margin < 0.5; default 0.01). It
        makes the terminal set finitely determined.
    weight : array_like, optional
        W on the first move's change (matrix or diagonal, normalized
        actions); the identity if None.
    regularization : float
        delta: a small weight on the later moves, which makes the QP strictly
        convex (DAQP needs it); it moves a safe action by at most about
        ``2 delta`` of a normalized unit (default 1e-9).
    tolerance : float
        An action changed by less than this (normalized units) passes
        unchanged and does not count as an intervention (default 1e-6).
    solver : {"daqp", "osqp"}
        DAQP by default: an active-set solution is exact, so the next
        step's QP stays feasible; OSQP's ADMM tolerance can leave it
        infeasible by that tolerance.
    solver_settings : mapping
        Passed to the solver.
    disturbance_step : float
        The largest change of the plant's disturbance input (load torque,
        force) between two samples that the filter absorbs, as a fraction
        of the env's disturbance range (``params.disturbance_range``; 1 by
        default, 0 for none): every state bound is tightened by its one-step
        effect ``|Ed| step``, so a load step that arrives unannounced cannot
        push the next state past a bound the plan kept. ``from_env`` applies it.

    Raises
    ------
    ValueError
        For a value outside its range (the message names the field).
    """

    horizon: int = 10
    margin: float = 0.01
    weight: ArrayLike | None = None
    regularization: float = 1e-9
    tolerance: float = 1e-6
    solver: Solver = "daqp"
    solver_settings: Mapping[str, Any] = field(default_factory=dict)
    disturbance_step: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"`horizon` must be an integer >= 1, got {self.horizon!r}")
        if not (np.isfinite(self.margin) and 0 < self.margin < 0.5):
            raise ValueError(f"`margin` must be in (0, 0.5) (a fraction of each bound's span), got {self.margin!r}")
        for name in ("regularization", "tolerance"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"`{name}` must be a positive number, got {value!r}")
        if not (np.isfinite(self.disturbance_step) and self.disturbance_step >= 0):
            raise ValueError(
                f"`disturbance_step` must be a finite fraction >= 0 of the disturbance range, got {self.disturbance_step!r}"
            )
        if self.solver not in get_args(Solver):
            raise ValueError(f"`solver` must be one of {list(get_args(Solver))}, got {self.solver!r}")
        object.__setattr__(self, "solver_settings", dict(self.solver_settings))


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


def env_disturbance_step(plant: LinearPlant, params: object, settings: FilterSettings) -> NDArray[np.float64] | None:
    """The disturbance step ``from_env`` tightens for: ``settings.disturbance_step`` times the span of ``params.disturbance_range``.

    Parameters
    ----------
    plant : LinearPlant
    params : object
        The env's params.
    settings : FilterSettings

    Returns
    -------
    ndarray, shape (nw,), or None
        None for a plant without a disturbance input or params without a disturbance range.
    """
    span = getattr(params, "disturbance_range", None)
    if span is None or plant.n_disturbances == 0:
        return None
    return np.full(plant.n_disturbances, settings.disturbance_step * (span[1] - span[0]))


def tightened(plant: LinearPlant, limits: Limits, disturbance_step: ArrayLike | None) -> Limits:
    """The limits with every finite state bound moved inwards by the one-step effect ``|Ed| step`` of a disturbance change.

    Parameters
    ----------
    plant : LinearPlant
    limits : Limits
    disturbance_step : array_like, shape (nw,), optional
        The largest change of each disturbance input between two samples; None or zeros: ``limits`` itself.

    Returns
    -------
    Limits

    Raises
    ------
    ValueError
        For a step of the wrong size or negative, or one that closes a state's bounds.
    """
    if disturbance_step is None:
        return limits
    step = np.asarray(disturbance_step, dtype=np.float64).reshape(-1)
    if step.size != plant.n_disturbances or not np.all(np.isfinite(step) & (step >= 0)):
        raise ValueError(
            f"`disturbance_step` must be {plant.n_disturbances} finite values >= 0 (one per disturbance input), got {step.tolist()}"
        )
    if not np.any(step):
        return limits
    effect = np.abs(plant.ed) @ step
    lower = np.where(np.isfinite(limits.state_lower), limits.state_lower + effect, limits.state_lower)
    upper = np.where(np.isfinite(limits.state_upper), limits.state_upper - effect, limits.state_upper)
    closed = [name for name, low, high in zip(limits.state_names, lower, upper) if low >= high]
    if closed:
        raise ValueError(f"a disturbance step of {step.tolist()} per sample leaves no room between the bounds of {closed}")
    return replace(limits, state_lower=lower, state_upper=upper)


def build_filter_qp(
    plant: LinearPlant,
    limits: Limits,
    settings: FilterSettings,
    g: NDArray[np.float64] | None = None,
    soft: bool = False,
    terminal_steps: int | None = None,
    offsets: bool = False,
) -> QP:
    """The safety filter's QP in normalized moves, affine in ``theta = [dx0, du_prev, v_policy, d, c]``.

    ``v = (u - u_op) / half range`` per input: the policy's action in the
    same units is ``v_policy``. With ``soft``, one slack (in units of each
    row's bound span, shared by every state and terminal row) makes any
    state feasible at the cost ``rho (s + s^2)``, ``rho`` = 1e6.

    Parameters
    ----------
    plant : LinearPlant
        The model (stable).
    limits : Limits
        Input, rate and state bounds.
    settings : FilterSettings
    g : ndarray, shape (nx, nd), optional
        Where an estimated constant disturbance enters the state.
    soft : bool
        Build the soft retry.
    terminal_steps : int, optional
        Check the held input over this many steps after the horizon instead
        of the exact held-input set (no LPs: for a model that changes every
        step; not invariant, so not recursively feasible).
    offsets : bool
        Add a known offset per step, ``x_{i+1} = Ad x_i + Bd u_i + G d + c_i``
        (``c = [c_0; ...; c_{N-1}]`` at the end of ``theta``, ``c_{N-1}`` held
        after the horizon): what a nonlinear model adds to the linear one
        along a guessed trajectory (:class:`NonlinearSafetyFilter`).

    Returns
    -------
    QP
    """
    nx, nu, n = plant.n_states, plant.n_inputs, settings.horizon
    ad, bd = plant.ad, plant.bd
    g = np.zeros((nx, 0)) if g is None else g
    nd = g.shape[1]
    nc = n * nx if offsets else 0
    n_theta = nx + 2 * nu + nd + nc
    half = 0.5 * (limits.input_upper - limits.input_lower)
    ds = np.diag(np.tile(half, n))
    moves = n * nu
    n_slack = 1 if soft else 0
    n_var = moves + n_slack

    # Cost: |v_0 - v_policy|_W^2 + delta sum |v_j - v_{j-1}|^2 (j >= 1), as 0.5 z'Hz + q'z.
    weight = weight_matrix(np.eye(nu) if settings.weight is None else settings.weight, "weight", nu, positive_definite=True)
    first = np.zeros((nu, moves))
    first[:, :nu] = np.eye(nu)
    later = (np.eye(moves) - np.eye(moves, k=-nu))[nu:]
    hessian = np.zeros((n_var, n_var))
    hessian[:moves, :moves] = 2.0 * (first.T @ weight @ first + settings.regularization * later.T @ later)
    linear_map = np.zeros((n_var, n_theta))
    linear_map[:moves, nx + nu : nx + 2 * nu] = -2.0 * first.T @ weight
    linear0 = np.zeros(n_var)
    if soft:
        rho = 1e6
        hessian[moves, moves] = 2.0 * rho
        linear0[moves] = rho

    rows = RowBuilder(n_var)
    zero = np.zeros((n_var, n_theta))
    v_low = np.tile((limits.input_lower - plant.u_op) / half, n)
    v_high = np.tile((limits.input_upper - plant.u_op) / half, n)
    rows.add(
        np.eye(n_var),
        np.concatenate([v_low, np.zeros(n_slack)]),
        zero,
        np.concatenate([v_high, np.full(n_slack, np.inf)]),
        zero,
    )

    def theta(
        dx0: NDArray[np.float64] | None = None,
        du: NDArray[np.float64] | None = None,
        dd: NDArray[np.float64] | None = None,
        dc: NDArray[np.float64] | None = None,
        count: int = 0,
    ) -> NDArray[np.float64]:
        out = np.zeros((count, n_theta))
        if dx0 is not None:
            out[:, :nx] = dx0
        if du is not None:
            out[:, nx : nx + nu] = du
        if dd is not None and nd:
            out[:, nx + 2 * nu : nx + 2 * nu + nd] = dd
        if dc is not None and nc:
            out[:, nx + 2 * nu + nd :] = dc
        return out

    # Rate bounds on the moves, the first against the previous input.
    rated = np.flatnonzero(np.isfinite(limits.input_rate))
    if rated.size:
        difference, first_move = move_differences(n, nu)
        picks = np.concatenate([np.arange(j, moves, nu) for j in rated])
        step = np.tile(limits.input_rate * plant.dt, n)[picks]
        matrix = np.zeros((picks.size, n_var))
        matrix[:, :moves] = (difference @ ds)[picks]
        offset = theta(du=first_move[picks], count=picks.size)
        rows.add(matrix, -step, offset, step, offset)

    # Predicted states x_1..x_N (deviations): X = phi dx0 + gamma ds v + psi d.
    phi, gamma = prediction_matrices(ad, bd, n, n)
    psi = disturbance_predictions(phi, g, n) if nd else np.zeros((n * nx, 0))
    # The offsets move x_{i+1} as inputs through B = I would: the same Toeplitz blocks Ad^(i-j).
    omega = prediction_matrices(ad, np.eye(nx), n, n)[1] if offsets else np.zeros((n * nx, 0))
    bounded = np.flatnonzero(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper))
    lower = (limits.state_lower - plant.x_op)[bounded]
    upper = (limits.state_upper - plant.x_op)[bounded]
    span = np.where(
        np.isfinite(upper - lower), upper - lower, np.maximum(np.abs(np.where(np.isfinite(lower), lower, upper)), 1.0)
    )
    # Rows r z <= b + (map) theta, each with its scale for the soft slack.
    general: list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]] = []
    if bounded.size:
        select = np.concatenate([i * nx + bounded for i in range(n)])
        state_v, state_x0, state_d, state_c = (gamma @ ds)[select], phi[select], psi[select], omega[select]
        low, high = np.tile(lower, n), np.tile(upper, n)
        for sign, bound in ((1.0, high), (-1.0, -low)):
            finite = np.isfinite(bound)
            general.append(
                (
                    sign * state_v[finite],
                    bound[finite],
                    -sign * theta(dx0=state_x0[finite], dd=state_d[finite], dc=state_c[finite], count=int(finite.sum())),
                    np.tile(span, n)[finite],
                )
            )
        # Terminal: (x_N - xs, xs) in the held-input set, xs = (I - Ad)^-1 (Bd ds_last v_{N-1} + G d + c_{N-1}).
        if terminal_steps is None:
            f_matrix, f_vector = held_input_set(ad, bounded, lower, upper, settings.margin)
        else:
            f_matrix, f_vector = held_input_rows(ad, bounded, lower, upper, settings.margin, terminal_steps)
        inverse = np.linalg.inv(np.eye(nx) - ad)
        last = np.zeros((nu, moves))
        last[:, -nu:] = np.diag(half)
        xs_v, xs_d = inverse @ bd @ last, inverse @ g
        xs_c = inverse @ np.eye(nc, k=nc - nx)[:nx] if offsets else np.zeros((nx, 0))
        x_n_v, x_n_x0, x_n_d, x_n_c = (gamma @ ds)[-nx:], phi[-nx:], psi[-nx:], omega[-nx:]
        f_e, f_s = f_matrix[:, :nx], f_matrix[:, nx:]
        # F_e (x_N - xs) + F_s xs = F_e x_N + (F_s - F_e) xs <= f.
        row_v = f_e @ x_n_v + (f_s - f_e) @ xs_v
        row_x0 = f_e @ x_n_x0
        row_d = f_e @ x_n_d + (f_s - f_e) @ xs_d
        row_c = f_e @ x_n_c + (f_s - f_e) @ xs_c
        x_scale = np.ones(nx)
        x_scale[bounded] = span
        scale = np.abs(f_matrix) @ np.concatenate([x_scale, x_scale])
        general.append((row_v, f_vector, -theta(dx0=row_x0, dd=row_d, dc=row_c, count=f_vector.size), np.maximum(scale, 1e-12)))
    for matrix_v, bound, bound_map, scale in general:
        matrix = np.zeros((bound.size, n_var))
        matrix[:, :moves] = matrix_v
        if soft:
            matrix[:, moves] = -scale
        rows.add(matrix, np.full(bound.size, -np.inf), np.zeros_like(bound_map), bound, bound_map)
    return rows.qp(0.5 * (hessian + hessian.T), linear0, linear_map, 0, n)


def _from_env_parts(
    plant: LinearPlant,
    layout: Mapping[str, slice],
    params: object,
    settings: FilterSettings | None,
    offset_free: bool | str | DisturbanceEstimator,
    overrides: Mapping[str, Any],
) -> tuple[FilterSettings, StateObserver | None, NDArray[np.float64] | None]:
    """What every filter's ``from_env`` resolves: the settings with their overrides, the observer, the disturbance step."""
    settings = FilterSettings() if settings is None else settings
    settings = replace(settings, **overrides) if overrides else settings
    observer = make_observer(plant, layout, offset_free, preset_disturbance_model(params))
    return settings, observer, env_disturbance_step(plant, params, settings)


class SafetyFilter(LinearPolicy):
    """Any policy's actions, changed only where the constraints would otherwise be broken within the horizon.

    Each step the wrapped policy proposes an action; the filter solves
    :func:`build_filter_qp` (see the module docstring) from the observed
    state, or the offset-free estimate with its disturbance, and applies
    the first input of the safe plan closest to the proposal. A proposal
    that is already safe passes unchanged (within ``settings.tolerance``).

    What it guarantees: on the nominal model (the envs' linear plants
    without disturbance), every state bound holds at every step, and the QP
    stays feasible once it was (the held-input terminal set makes it
    recursively feasible). With an estimated disturbance, the plan is safe
    for the model with that disturbance held constant; a disturbance that
    changes, or model error it does not explain, can make the QP
    infeasible. Then a soft retry (one slack on every state and terminal
    row, on DAQP) gives the least violating plan, and if even that fails
    the last plan's next input, then the policy's own action: never a
    crash, and ``diagnostics[i]["fallback"]`` says which answered.

    Parameters
    ----------
    policy : PolicyPredictor
        Anything with SB3's ``predict`` on the env's observation (an SB3
        model, :class:`~controllers.sb3.SB3Policy`, any controller here).
    plant : LinearPlant
        The model the filter plans with (stable).
    limits : Limits
        The bounds it keeps.
    observation_layout : mapping of str to slice
        The env's layout.
    settings : FilterSettings, optional
    observer : StateObserver, optional
        Plan from an offset-free estimate.
    disturbance_step : array_like, shape (nw,), optional
        The largest change of each disturbance input between two samples
        [its unit]; the state bounds are tightened by its one-step effect.

    Attributes
    ----------
    constraint_limits : Limits
        The limits the QP keeps (tightened for ``disturbance_step``).
    qp, soft_qp : QP
        The filter's QP and its soft retry.
    interventions, steps : int
        How many actions were changed, out of how many.
    fallback_counts : dict of str to int
        How often each fallback answered.

    Raises
    ------
    ValueError
        For an unstable model or invalid settings.
    """

    per_step_offsets: bool = False
    """Whether the QP takes a known offset per step (``build_filter_qp(offsets=True)``; :class:`NonlinearSafetyFilter`)."""

    def __init__(
        self,
        policy: PolicyPredictor,
        plant: LinearPlant,
        limits: Limits,
        observation_layout: Mapping[str, slice],
        settings: FilterSettings | None = None,
        *,
        observer: StateObserver | None = None,
        disturbance_step: ArrayLike | None = None,
    ) -> None:
        super().__init__(plant, limits, observation_layout, observer)
        self.policy = policy
        self.settings = settings = FilterSettings() if settings is None else settings
        self.constraint_limits = tightened(plant, limits, disturbance_step)
        offsets = self.per_step_offsets
        # With per-step offsets the load enters through them (a subclass's model takes it), not through G d.
        g = None if observer is None or offsets else disturbance_entry(observer.estimator.model, plant, observer.h.shape[1])
        self.qp = build_filter_qp(plant, self.constraint_limits, settings, g, offsets=offsets)
        self.soft_qp = build_filter_qp(plant, self.constraint_limits, settings, g, soft=True, offsets=offsets)
        self._nd = 0 if g is None else g.shape[1]
        self._solvers: dict[int, OSQPSolver | DAQPSolver] = {}
        self._soft_solvers: dict[int, OSQPSolver | DAQPSolver] = {}
        self._plans: dict[int, tuple[NDArray[np.float64], int]] = {}
        self._proposed = np.zeros((1, plant.n_inputs))
        self.interventions, self.steps = 0, 0
        self.fallback_counts: dict[str, int] = {"soft": 0, "shifted": 0, "policy": 0}

    @classmethod
    def from_env(
        cls,
        env: EnvLike,
        policy: PolicyPredictor,
        settings: FilterSettings | None = None,
        *,
        offset_free: bool | str | DisturbanceEstimator = False,
        **overrides: Any,
    ) -> SafetyFilter:
        """Wrap a policy with a filter on an env's nominal model and limits.

        Parameters
        ----------
        env : gymnasium.Env
            A pam_envs env (wrapped or vectorized).
        policy : PolicyPredictor
            The policy to filter.
        settings : FilterSettings, optional
        offset_free : bool, str or DisturbanceEstimator
            Plan from an offset-free estimate (as ``MPCPolicy.from_env``): True on the preset's disturbance model.
        **overrides
            :class:`FilterSettings` fields (``horizon=20``, ...).

        Returns
        -------
        SafetyFilter
        """
        plant, limits, layout, params = env_model(env)
        settings, observer, step = _from_env_parts(plant, layout, params, settings, offset_free, overrides)
        return cls(policy, plant, limits, layout, settings, observer=observer, disturbance_step=step)

    def predict(
        self,
        observation: ArrayLike | dict[str, NDArray[Any]],
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict``: the policy's actions, filtered.

        Parameters
        ----------
        observation : array_like
            The env's raw observation(s), given to the policy as they are.
        state : object, optional
            The policy's recurrent state, passed to it and returned from it.
        episode_start : array_like of bool, optional
            Resets the policy's and the filter's memory of those envs.
        deterministic : bool
            Passed to the policy.

        Returns
        -------
        action : ndarray of float32
        state : object
            The policy's.
        """
        proposed, state = self.policy.predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)  # type: ignore[arg-type]
        self._proposed = np.asarray(proposed, dtype=np.float64).reshape(-1, self.plant.n_inputs)
        action, _ = super().predict(observation, None, episode_start, deterministic)
        return action, state

    @property
    def batch_exact(self) -> bool:
        """Whether a batched :meth:`predict` is exact row by row: the filter is, so its policy decides."""
        return bool(getattr(self.policy, "batch_exact", False))

    def reset_memory(self, index: int) -> None:
        """Forget env ``index``'s last safe plan.

        Parameters
        ----------
        index : int
        """
        self._plans.pop(index, None)

    def theta(self, index: int, observation: NDArray[np.float64], plant: LinearPlant | None = None) -> NDArray[np.float64]:
        """The QP parameter ``[dx0, du_prev, v_policy, d]`` of env ``index``, about a model's operating point.

        Parameters
        ----------
        index : int
        observation : ndarray
            The observation :meth:`act` sees.
        plant : LinearPlant, optional
            The model planned with (the nominal one if None).

        Returns
        -------
        ndarray
        """
        plant = self.plant if plant is None else plant
        x, u_prev, _ = self.split(observation)
        proposal = np.clip(self._proposed[index if self._proposed.shape[0] > 1 else 0], -1.0, 1.0)
        parts = [x - plant.x_op, u_prev - plant.u_op, proposal - self.to_action(plant.u_op)]
        if self._nd:
            parts.append(observation[self.inner_layout["disturbance"]])
        return np.concatenate(parts)

    def act(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], SolveInfo]:
        """The safe action closest to the policy's for env ``index`` (see :meth:`filter`).

        Parameters
        ----------
        index : int
        observation : ndarray

        Returns
        -------
        action : ndarray, shape (nu,)
        info : SolveInfo
            With ``intervened`` (the action was changed) and ``change`` (its largest change, normalized).
        """
        return self.filter(index, observation, self.plant, self.qp, lambda: self.soft_qp)

    def filter(
        self, index: int, observation: NDArray[np.float64], plant: LinearPlant, qp: QP, soft_qp: Callable[[], QP]
    ) -> tuple[NDArray[np.float64], SolveInfo]:
        """Solve a model's filter QP for env ``index``, with every fallback.

        Parameters
        ----------
        index : int
        observation : ndarray
        plant : LinearPlant
            The model ``qp`` was built for (its operating point centres the parameter).
        qp : QP
            Its filter QP.
        soft_qp : callable
            ``soft_qp()`` gives its soft retry, asked for only when ``qp`` fails.

        Returns
        -------
        action : ndarray, shape (nu,)
        info : SolveInfo
        """
        start = time.perf_counter()
        nu = self.plant.n_inputs
        theta = self.theta(index, observation, plant)
        action_op = self.to_action(plant.u_op)
        proposal = theta[self.plant.n_states + nu : self.plant.n_states + 2 * nu] + action_op
        fallback: str | None = None
        solution, status, iterations = self._solve(
            self._solvers, index, qp, theta, self.settings.solver, self.settings.solver_settings
        )
        if solution is None:
            solution, status, more = self._solve(self._soft_solvers, index, soft_qp(), theta, "daqp", {})
            iterations += more
            fallback = "soft"
        if solution is not None:
            plan = solution[: qp.n_moves * nu].reshape(-1, nu) + action_op
            self._plans[index] = (plan, 0)
            action = plan[0]
        else:
            kept = self._plans.get(index)
            if kept is not None and kept[1] + 1 < kept[0].shape[0]:
                plan, age = kept[0], kept[1] + 1
                self._plans[index] = (plan, age)
                action, fallback = plan[age], "shifted"
            else:
                action, fallback = proposal, "policy"
        change = float(np.abs(action - proposal).max())
        intervened = change > self.settings.tolerance
        if not intervened:
            action, change = proposal, 0.0
        if fallback is not None:
            self.fallback_counts[fallback] += 1
        self.steps += 1
        self.interventions += int(intervened)
        info: SolveInfo = {
            "solve_time": time.perf_counter() - start,
            "status": status,
            "iterations": iterations,
            "fallback": fallback,
            "intervened": intervened,
            "change": change,
        }
        return action, info

    def _solve(
        self,
        solvers: dict[int, OSQPSolver | DAQPSolver],
        index: int,
        qp: QP,
        theta: NDArray[np.float64],
        name: str,
        options: Mapping[str, Any],
    ) -> tuple[NDArray[np.float64] | None, str, int]:
        """Solve ``qp`` at ``theta`` in env ``index``'s workspace, set up again for a new QP (a new local model)."""
        solver = solvers.get(index)
        if solver is None or solver.source is not qp:
            try:
                # Set up at this step's parameter: DAQP's set-up refuses a QP infeasible where it is set up.
                solver = solvers[index] = make_solver(name, qp, options, theta)
            except ValueError:
                solvers.pop(index, None)
                return None, "infeasible at set-up", 0
        return solver.solve(theta)

    @property
    def intervention_rate(self) -> float:
        """The fraction of actions the filter changed so far."""
        return self.interventions / self.steps if self.steps else 0.0


class AdaptiveSafetyFilter(SafetyFilter):
    """The safety filter on the local linearization at the measured state, re-built every step (the nonlinear muscle).

    Each step the model is linearized at ``(x_k, u_{k-1})`` as adaptive MPC
    does (:class:`~controllers.mpc.AdaptiveMPCPolicy`: the local model's own
    equilibrium carries the drift) and the filter's QP is built for it,
    with the held input checked over ``terminal_steps`` steps after the
    horizon instead of the exact held-input set (which would cost a few
    hundred LPs per step). The estimate, when offset-free, predicts with the
    same local model. A local model that is unstable, or that the
    linearization refuses, is skipped for the last good one (the nominal at
    first).

    What it guarantees, and what not: each plan keeps the bounds on the
    local model with the estimated disturbance; the plant is not that
    model, the finite check is not invariant, so neither the bounds nor
    recursive feasibility are guaranteed. An infeasible QP falls back as the
    linear filter does (soft retry, then the last plan, then the policy),
    and every excess is counted by the env and the evaluator.

    Parameters
    ----------
    policy, plant, limits, observation_layout, settings, observer, disturbance_step
        As :class:`SafetyFilter` (``plant``: the nominal linearization).
    linearize : callable
        ``linearize(x, u) -> LinearPlant`` (``env.unwrapped.params.linearize``).
    terminal_steps : int, optional
        Steps of the held-input check; by default until the nominal model's
        slowest mode has decayed to 1e-3.

    Raises
    ------
    ValueError
        As :class:`SafetyFilter`, or for an outputs-only observation.
    TypeError
        If ``linearize`` is not callable.
    """

    def __init__(
        self,
        policy: PolicyPredictor,
        plant: LinearPlant,
        limits: Limits,
        observation_layout: Mapping[str, slice],
        settings: FilterSettings | None = None,
        *,
        linearize: Any,
        observer: StateObserver | None = None,
        disturbance_step: ArrayLike | None = None,
        terminal_steps: int | None = None,
    ) -> None:
        if "state" not in observation_layout:
            raise ValueError("AdaptiveSafetyFilter linearizes at the measured state: make the env with observe='state'")
        if not callable(linearize):
            raise TypeError(f"`linearize` must be a callable (x, u) -> LinearPlant, got {type(linearize).__name__}")
        super().__init__(
            policy, plant, limits, observation_layout, settings, observer=observer, disturbance_step=disturbance_step
        )
        radius = float(np.abs(np.linalg.eigvals(plant.ad)).max())
        self.terminal_steps = int(np.ceil(np.log(1e-3) / np.log(radius))) if terminal_steps is None else int(terminal_steps)
        self._linearize = linearize
        self._local: dict[int, LinearPlant] = {}
        self.skipped = 0

    @classmethod
    def from_env(
        cls,
        env: EnvLike,
        policy: PolicyPredictor,
        settings: FilterSettings | None = None,
        *,
        offset_free: bool | str | DisturbanceEstimator = False,
        terminal_steps: int | None = None,
        **overrides: Any,
    ) -> AdaptiveSafetyFilter:
        """Wrap a policy with an adaptive filter on an env whose params can ``linearize`` (``PAMNonlinear-v0``).

        Parameters
        ----------
        env : gymnasium.Env
        policy : PolicyPredictor
        settings : FilterSettings, optional
        offset_free : bool, str or DisturbanceEstimator
            As :meth:`SafetyFilter.from_env`.
        terminal_steps : int, optional
            As the constructor.
        **overrides
            :class:`FilterSettings` fields.

        Returns
        -------
        AdaptiveSafetyFilter

        Raises
        ------
        TypeError
            If the env's params have no ``linearize``.
        """
        plant, limits, layout, params = env_model(env)
        if not hasattr(params, "linearize"):
            raise TypeError(
                f"the adaptive safety filter needs an env with a nonlinear model (PAMNonlinear-v0); {type(params).__name__} has no `linearize`"
            )
        settings, observer, step = _from_env_parts(plant, layout, params, settings, offset_free, overrides)
        return cls(
            policy, plant, limits, layout, settings, linearize=params.linearize, observer=observer,
            disturbance_step=step, terminal_steps=terminal_steps,
        )  # fmt: skip

    def reset_memory(self, index: int) -> None:
        """Forget env ``index``'s plan and local model.

        Parameters
        ----------
        index : int
        """
        super().reset_memory(index)
        self._local.pop(index, None)

    def local_model(self, index: int, observation: NDArray[np.float64]) -> LinearPlant:
        """The model env ``index`` plans with this step: the linearization at its state, or the last good one.

        Parameters
        ----------
        index : int
        observation : ndarray

        Returns
        -------
        LinearPlant
        """
        x, u_prev, _ = self.split(observation)
        try:
            plant = self._linearize(x, u_prev)
            stable = float(np.abs(np.linalg.eigvals(plant.ad)).max()) < 1.0
        except (ValueError, np.linalg.LinAlgError):
            plant, stable = None, False
        if plant is None or not stable:
            self.skipped += 1
            return self._local.get(index, self.plant)
        self._local[index] = plant
        return plant

    def act(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], SolveInfo]:
        """Linearize, build the filter's QP for that model, and filter env ``index``'s action.

        Parameters
        ----------
        index : int
        observation : ndarray

        Returns
        -------
        action : ndarray, shape (nu,)
        info : SolveInfo
        """
        plant = self.local_model(index, observation)
        g = None if self.observer is None else disturbance_entry(self.observer.estimator.model, plant, self.observer.h.shape[1])
        if self.observer is not None:
            self.observer.use_model(index, linear_predictor(plant, np.zeros((plant.n_states, 0)) if g is None else g))
        qp = build_filter_qp(plant, self.constraint_limits, self.settings, g, terminal_steps=self.terminal_steps)
        # The soft retry of this step's model is built only if the hard QP fails (about 1 % of steps).
        return self.filter(
            index, observation, plant, qp,
            lambda: build_filter_qp(plant, self.constraint_limits, self.settings, g, soft=True, terminal_steps=self.terminal_steps),
        )  # fmt: skip


class NonlinearSafetyFilter(SafetyFilter):
    """The safety filter on a nonlinear model: the linear QP corrected, each step, by what the model adds along a guess.

    The QP keeps the nominal linearization's matrices (and its exact
    held-input terminal set), with a known offset per step
    (``build_filter_qp(offsets=True)``)::

        x_{i+1} = x_op + Ad (x_i - x_op) + Bd (u_i - u_op) + c_i,
        c_i = f(x_i^g, u_i^g, d) - [x_op + Ad (x_i^g - x_op) + Bd (u_i^g - u_op)]

    where ``f`` is the nonlinear one-step model (``step``), ``d`` the
    estimated load, and ``(x^g, u^g)`` the guess: the last safe plan shifted
    by one step (its last input held), simulated on ``f`` from the current
    state. The offsets carry the nonlinearity and the load, so the
    predictions are exact along the guess and first-order near it (a
    real-time iteration with the nominal Jacobians). ``iterations`` > 1
    simulates the new plan and solves again in the same step. The estimate,
    when offset-free, predicts with ``f`` too, so ``d`` is the load alone.

    What it guarantees, and what not: a plan keeps the bounds on the model
    linearized about its guess; the plant's predictions differ from it to
    second order in the distance between the plan and the guess, and the
    terminal set is the nominal model's with the last offset held. Neither
    the bounds nor recursive feasibility are guaranteed; an infeasible QP
    falls back as the linear filter does, and the evaluator counts every excess.

    Parameters
    ----------
    policy, plant, limits, observation_layout, settings, observer, disturbance_step
        As :class:`SafetyFilter` (``plant``: the nominal linearization).
    step : callable
        ``step(x, u, d) -> x+``: the nonlinear one-step model in absolute units (``d``: the plant's disturbance input).
    iterations : int
        QP solves per step, each about the last one's plan (default 1).

    Raises
    ------
    ValueError
        As :class:`SafetyFilter`, or for ``iterations`` < 1.
    TypeError
        If ``step`` is not callable.
    """

    per_step_offsets = True

    def __init__(
        self,
        policy: PolicyPredictor,
        plant: LinearPlant,
        limits: Limits,
        observation_layout: Mapping[str, slice],
        settings: FilterSettings | None = None,
        *,
        step: Predictor,
        observer: StateObserver | None = None,
        disturbance_step: ArrayLike | None = None,
        iterations: int = 1,
    ) -> None:
        if not callable(step):
            raise TypeError(f"`step` must be a callable (x, u, d) -> x+, got {type(step).__name__}")
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
            raise ValueError(f"`iterations` must be an integer >= 1, got {iterations!r}")
        if observer is not None and observer.estimator.model != "load":
            raise ValueError(
                f"the nonlinear filter's model takes the plant's load: its estimate must use the 'load' model, not {observer.estimator.model!r}"
            )
        super().__init__(
            policy, plant, limits, observation_layout, settings, observer=observer, disturbance_step=disturbance_step
        )
        self.step_model = step
        self.iterations = int(iterations)
        self._guess: dict[int, NDArray[np.float64]] = {}

    @classmethod
    def from_env(
        cls,
        env: EnvLike,
        policy: PolicyPredictor,
        settings: FilterSettings | None = None,
        *,
        offset_free: bool | str | DisturbanceEstimator = False,
        iterations: int = 1,
        **overrides: Any,
    ) -> NonlinearSafetyFilter:
        """Wrap a policy with the filter on an env's own simulator (meant for ``PAMNonlinear-v0``).

        The model is ``params.simulator()``, without the muscle's hysteresis
        (an unmodelled disturbance to the filter). On a linear env the
        simulator is the nominal model, and the filter is :class:`SafetyFilter`'s.

        Parameters
        ----------
        env : gymnasium.Env
        policy : PolicyPredictor
        settings : FilterSettings, optional
        offset_free : bool, str or DisturbanceEstimator
            As :meth:`SafetyFilter.from_env` (the estimate must use the ``"load"`` model).
        iterations : int
            As the constructor.
        **overrides
            :class:`FilterSettings` fields.

        Returns
        -------
        NonlinearSafetyFilter

        Raises
        ------
        TypeError
            If the env's params have no ``simulator``.
        """
        plant, limits, layout, params = env_model(env)
        if not callable(getattr(params, "simulator", None)):
            raise TypeError(f"the nonlinear safety filter simulates the env's model; {type(params).__name__} has no `simulator`")
        settings, observer, step = _from_env_parts(plant, layout, params, settings, offset_free, overrides)
        if hasattr(params, "hysteresis_force"):
            params = replace(params, hysteresis_force=0.0)
        return cls(
            policy, plant, limits, layout, settings, step=simulator_step(params.simulator()), observer=observer,
            disturbance_step=step, iterations=iterations,
        )  # fmt: skip

    def reset_memory(self, index: int) -> None:
        """Forget env ``index``'s plan and guess.

        Parameters
        ----------
        index : int
        """
        super().reset_memory(index)
        self._guess.pop(index, None)

    def offsets(self, x0: NDArray[np.float64], inputs: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
        """The offsets ``c_0..c_{N-1}`` of a guess: the nonlinear model minus the linear one along it.

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
            The state now (absolute).
        inputs : ndarray, shape (N, nu)
            The guessed inputs (absolute).
        d : ndarray, shape (nw,)
            The load, held.

        Returns
        -------
        ndarray, shape (N nx,)
        """
        plant = self.plant
        out = np.empty((inputs.shape[0], plant.n_states))
        x = x0
        for i, u in enumerate(inputs):
            following = self.step_model(x, u, d)
            out[i] = following - (plant.x_op + plant.ad @ (x - plant.x_op) + plant.bd @ (u - plant.u_op))
            x = following
        return out.reshape(-1)

    def theta(self, index: int, observation: NDArray[np.float64], plant: LinearPlant | None = None) -> NDArray[np.float64]:
        """The QP parameter ``[dx0, du_prev, v_policy, c]`` of env ``index``, about env ``index``'s guess.

        Parameters
        ----------
        index : int
        observation : ndarray
        plant : LinearPlant, optional
            Unused (the nominal model).

        Returns
        -------
        ndarray
        """
        base = super().theta(index, observation)
        x, u_prev, _ = self.split(observation)
        guess = self._guess.get(index)
        if guess is None:
            guess = np.repeat(u_prev[None], self.settings.horizon, axis=0)
        load = observation[self.inner_layout["disturbance"]] if self.observer is not None else np.zeros(self.plant.n_disturbances)
        return np.concatenate([base, self.offsets(x, guess, load)])

    def act(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], SolveInfo]:
        """Filter env ``index``'s action about its guess, ``iterations`` times, then shift the plan into the next guess.

        Parameters
        ----------
        index : int
        observation : ndarray

        Returns
        -------
        action : ndarray, shape (nu,)
        info : SolveInfo
        """
        if self.observer is not None:
            self.observer.use_model(index, self.step_model)
        kept = self._plans.get(index)
        if kept is not None:
            shifted = np.concatenate([kept[0][kept[1] + 1 :], np.repeat(kept[0][-1:], kept[1] + 1, axis=0)])
            self._guess[index] = self._inputs(shifted)
        spent = 0.0
        for iteration in range(self.iterations):
            action, info = self.filter(index, observation, self.plant, self.qp, lambda: self.soft_qp)
            spent += info["solve_time"]
            if iteration == self.iterations - 1 or info["fallback"] in ("shifted", "policy"):
                break
            # Solve again about the plan just found (hard or soft); only the last solve counts as the step.
            self._count_back(info)
            self._guess[index] = self._inputs(self._plans[index][0])
        info["solve_time"] = spent
        return action, info

    def _inputs(self, actions: NDArray[np.float64]) -> NDArray[np.float64]:
        """Absolute inputs of normalized actions."""
        return self._u_low + (actions + 1.0) * self.u_half

    def _count_back(self, info: SolveInfo) -> None:
        """Undo an inner solve's counts: only the step's last solve counts as the step."""
        self.steps -= 1
        self.interventions -= int(info["intervened"])
        if info["fallback"] is not None:
            self.fallback_counts[info["fallback"]] -= 1


def simulator_step(simulator: Any) -> Predictor:
    """A simulator's control step as a :data:`~controllers.estimation.Predictor`: ``step(x, u, d) -> x+``.

    Parameters
    ----------
    simulator : object
        With ``step(z)``, ``z = [x, u, d, 1]`` -> ``[x+, y+]`` (the envs' simulators).

    Returns
    -------
    Predictor
    """

    def step(x: NDArray[np.float64], u: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
        nx = x.shape[0]
        return simulator.step(np.concatenate([x, u, d, _ONE]))[:nx]

    return step


_ONE = np.ones(1)


class _Proposal:
    """The policy a :class:`FilteredActions` env filters: whatever action the agent just sent."""

    def __init__(self, n_inputs: int) -> None:
        self.action = np.zeros(n_inputs)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[NDArray[np.float64], Any]:
        return self.action, state


class FilteredActions(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """An env whose actions pass through a :class:`SafetyFilter` before they reach the plant.

    An agent trained on it learns on filtered actions: what it sees is the
    consequence of the safe action, not of its own (SB3's buffer still holds
    its own action). ``info["proposed_action"]`` is the agent's action and
    ``info["filter"]`` what the filter did (``intervened``, ``change``, ``fallback``). Wrap the
    pam_envs env directly (the filter reads the raw observation).

    Parameters
    ----------
    env : gymnasium.Env
        A pam_envs env.
    settings : FilterSettings, optional
    offset_free : bool or str
        As :meth:`SafetyFilter.from_env` (True by default: the load estimate).
    """

    def __init__(self, env: gym.Env, settings: FilterSettings | None = None, *, offset_free: bool | str = True) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, settings=settings, offset_free=offset_free)
        gym.Wrapper.__init__(self, env)
        self._proposal = _Proposal(int(np.prod(env.action_space.shape or (1,))))
        self.filter = SafetyFilter.from_env(env, self._proposal, settings, offset_free=offset_free)
        self._observation: NDArray[Any] | None = None
        self._start = True

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the env; the filter forgets the last episode at the next step.

        Parameters
        ----------
        **kwargs
            ``seed``, ``options``.

        Returns
        -------
        observation, info
        """
        observation, info = self.env.reset(**kwargs)
        self._observation, self._start = observation, True
        return observation, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Filter the action, then step the env with the safe one.

        Parameters
        ----------
        action : array_like
            The agent's normalized action.

        Returns
        -------
        observation, reward, terminated, truncated, info

        Raises
        ------
        RuntimeError
            Before the first ``reset``.
        """
        if self._observation is None:
            raise RuntimeError("call reset() before step()")
        self._proposal.action = np.asarray(action, dtype=np.float64).reshape(-1)
        safe, _ = self.filter.predict(self._observation, episode_start=np.array([self._start]))
        self._start = False
        observation, reward, terminated, truncated, info = self.env.step(safe)
        self._observation = observation
        # Only what the step decided (no wall times): the same seed and actions give the same info.
        decided = {key: self.filter.diagnostics[0].get(key) for key in ("intervened", "change", "fallback")}
        return observation, reward, terminated, truncated, {**info, "proposed_action": np.asarray(action), "filter": decided}
