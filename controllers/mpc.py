"""Linear MPC on OSQP (or DAQP): condensed or sparse QP, set up once, vectors updated each step."""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import osqp
from numpy.typing import ArrayLike, NDArray
from scipy import sparse

from controllers._base import LinearPolicy, bryson_weights, env_model, preset_weights, weight_matrix
from controllers.lqr import LQRPolicy, dlqr

__all__ = ["MPCPolicy", "MPCSolveError"]

FORMULATIONS = ("condensed", "sparse")
SOLVERS = ("osqp", "daqp")
STATE_CONSTRAINTS = ("hard", "soft", "none")
TERMINAL_COSTS = ("none", "lqr")


class MPCSolveError(RuntimeError):
    """The MPC's QP failed (infeasible, or the solver gave up) and ``strict=True`` forbids a fallback."""


@dataclass(frozen=True, eq=False)
class QP:
    """A parametric QP ``min 0.5 z'Hz + q'z  s.t.  lower <= A z <= upper``.

    The vectors are affine in ``theta = [dx0 (nx), du_prev (nu), dR (P ny)]``
    (deviations of state, previous input and reference preview from the
    operating point): ``q = linear0 + linear_map theta``, and likewise for the
    bounds. The first ``n_variables`` rows of ``A`` are the identity (bounds
    on each variable, +-inf where none); the rest are general rows.
    """

    hessian: sparse.csc_matrix
    constraint_matrix: sparse.csc_matrix
    linear0: NDArray[np.float64]
    linear_map: NDArray[np.float64]
    lower0: NDArray[np.float64]
    lower_map: NDArray[np.float64]
    upper0: NDArray[np.float64]
    upper_map: NDArray[np.float64]
    equality: NDArray[np.bool_]
    input_index: int
    n_moves: int

    def __post_init__(self) -> None:
        # One product per step instead of three: [q; lower; upper] = base + stacked theta.
        object.__setattr__(self, "_base", np.concatenate([self.linear0, self.lower0, self.upper0]))
        object.__setattr__(self, "_stacked", np.vstack([self.linear_map, self.lower_map, self.upper_map]))
        object.__setattr__(self, "_split", (self.linear0.size, self.linear0.size + self.lower0.size))

    @property
    def n_variables(self) -> int:
        return self.hessian.shape[0]

    @property
    def n_parameters(self) -> int:
        return self.linear_map.shape[1]

    def reparametrized(self, matrix: NDArray[np.float64], offset: NDArray[np.float64]) -> QP:
        """The same QP with ``theta = matrix @ w + offset`` in a new parameter ``w``."""
        return QP(
            hessian=self.hessian,
            constraint_matrix=self.constraint_matrix,
            linear0=self.linear0 + self.linear_map @ offset,
            linear_map=self.linear_map @ matrix,
            lower0=self.lower0 + self.lower_map @ offset,
            lower_map=self.lower_map @ matrix,
            upper0=self.upper0 + self.upper_map @ offset,
            upper_map=self.upper_map @ matrix,
            equality=self.equality,
            input_index=self.input_index,
            n_moves=self.n_moves,
        )

    def vectors(self, theta: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """``(q, lower, upper)`` at ``theta``."""
        values = self._base + self._stacked @ theta
        first, second = self._split
        return values[:first], values[first:second], values[second:]


@dataclass(eq=False)
class _Design:
    """One linear model's MPC: its QP, that QP on the raw observation, and the action at its operating input."""

    plant: Any
    terminal: NDArray[np.float64]
    qp: QP
    observation_qp: QP
    theta_offset: NDArray[np.float64]
    action_op: NDArray[np.float64]
    soft_qp: QP | None = None
    observation_soft_qp: QP | None = None


def _block_diag(block: NDArray[np.float64], count: int) -> NDArray[np.float64]:
    return np.kron(np.eye(count), block)


# No polishing: osqp 1.x prints "Polishing not needed" on every solve whatever `verbose`
# says (osqp/osqp#785); these tolerances give 1e-4 of the input range without it.
OSQP_SETTINGS: dict[str, Any] = {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": False, "max_iter": 10000}
"""OSQP settings of every MPC here (a policy's ``solver_settings`` override them)."""


def check_horizons(horizon: int, control_horizon: int) -> None:
    """Raise ``ValueError`` unless ``1 <= control_horizon <= horizon`` are integers."""
    for name, value in [("horizon", horizon), ("control_horizon", control_horizon)]:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"`{name}` must be an integer >= 1, got {value!r}")
    if control_horizon > horizon:
        raise ValueError(f"`control_horizon` must be <= `horizon` ({horizon}), got {control_horizon}")


def preset_horizons(params: Any, options: dict[str, Any]) -> dict[str, Any]:
    """``options`` with ``horizon`` and ``control_horizon`` defaulted to the preset's ``mpc_horizon`` and ``mpc_control_horizon``."""
    for option, field in [("horizon", "mpc_horizon"), ("control_horizon", "mpc_control_horizon")]:
        if hasattr(params, field):
            options.setdefault(option, getattr(params, field))
    return options


def hold_pattern(rows: int, columns: int) -> NDArray[np.float64]:
    """0/1 matrix whose row ``i`` picks column ``min(i, columns - 1)``: the last move (or previewed sample) held."""
    pattern = np.zeros((rows, columns))
    pattern[np.arange(rows), np.minimum(np.arange(rows), columns - 1)] = 1.0
    return pattern


def move_differences(moves: int, n_inputs: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(D, E)`` with ``D U - E u_prev = [u_0 - u_prev, u_1 - u_0, ...]`` for stacked moves ``U``."""
    difference = np.eye(moves * n_inputs) - np.eye(moves * n_inputs, k=-n_inputs)
    first = np.zeros((moves * n_inputs, n_inputs))
    first[:n_inputs] = np.eye(n_inputs)
    return difference, first


class _Rows:
    """The constraint rows of a QP being built: blocks of ``A`` with bounds affine in the parameter."""

    def __init__(self, n_variables: int) -> None:
        self.n_variables = n_variables
        self._blocks: list[tuple[NDArray, NDArray, NDArray, NDArray, NDArray, NDArray]] = []

    def add(self, matrix: NDArray, low0: NDArray, low_map: NDArray, high0: NDArray, high_map: NDArray, is_equal: bool = False) -> None:
        """Rows ``low0 + low_map theta <= matrix z <= high0 + high_map theta`` (``matrix`` zero-padded on the right)."""
        if matrix.shape[1] < self.n_variables:
            matrix = np.hstack([matrix, np.zeros((matrix.shape[0], self.n_variables - matrix.shape[1]))])
        self._blocks.append((matrix, low0, low_map, high0, high_map, np.full(matrix.shape[0], is_equal)))

    def qp(self, hessian: NDArray, linear0: NDArray, linear_map: NDArray, input_index: int, n_moves: int) -> QP:
        matrix, low0, low_map, high0, high_map, equal = (list(part) for part in zip(*self._blocks))
        return QP(
            hessian=sparse.csc_matrix(hessian),
            constraint_matrix=sparse.csc_matrix(np.vstack(matrix)),
            linear0=linear0,
            linear_map=linear_map,
            lower0=np.concatenate(low0),
            lower_map=np.vstack(low_map),
            upper0=np.concatenate(high0),
            upper_map=np.vstack(high_map),
            equality=np.concatenate(equal),
            input_index=input_index,
            n_moves=n_moves,
        )


def build_qp(
    plant: Any,
    limits: Any,
    *,
    horizon: int,
    control_horizon: int,
    q: NDArray[np.float64],
    r: NDArray[np.float64],
    r_delta: NDArray[np.float64],
    terminal: NDArray[np.float64],
    preview: int,
    state_constraints: str,
    formulation: str,
    soft_penalty: tuple[float, float] | None = None,
) -> QP:
    """Build DESIGN.md's MPC QP in normalized variables (inputs by half their range, states by their scale).

    Cost, in deviations from the operating point::

        sum_{i=1..p} (x_i - xs_i)' Q_i (x_i - xs_i) + sum_{j<m} (u_j - us_j)' R (u_j - us_j)
                                                    + (u_j - u_{j-1})' R_delta (u_j - u_{j-1})

    with ``Q_p = terminal``, ``u_j = u_{m-1}`` for ``j >= m``, ``u_{-1}`` the
    previous input and ``(xs_i, us_{i-1})`` the equilibrium of ``r_{k+i}``
    (the last previewed sample held). Soft state bounds add one slack per
    bounded state, in units of the state's scale and shared over the horizon,
    costing ``rho2 |eps|^2 + rho1 sum(eps)``.
    """
    nx, nu, ny = plant.n_states, plant.n_inputs, plant.n_outputs
    p, m = horizon, control_horizon
    ad, bd = plant.ad, plant.bd
    state_gain, input_gain = plant.steady_state_gains()

    u_scale = 0.5 * (limits.input_upper - limits.input_lower)
    ds = np.diag(np.tile(u_scale, m))
    bounded = np.flatnonzero(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper)) if state_constraints != "none" else np.array([], dtype=int)
    nb = bounded.size
    lower_x = (limits.state_lower - plant.x_op)[bounded]
    upper_x = (limits.state_upper - plant.x_op)[bounded]
    x_scale = np.ones(nx)
    for i in bounded:
        low, high = limits.state_lower[i] - plant.x_op[i], limits.state_upper[i] - plant.x_op[i]
        x_scale[i] = (high - low) if np.isfinite(low) and np.isfinite(high) else max(abs(low) if np.isfinite(low) else 0.0, abs(high) if np.isfinite(high) else 0.0, 1e-12)
    span = x_scale[bounded]

    # Input sequence over p steps from the m moves, reference hold, targets.
    hold_u = np.kron(hold_pattern(p, m), np.eye(nu))
    hold_r = np.kron(hold_pattern(p, preview), np.eye(ny))
    target_x = _block_diag(state_gain, p) @ hold_r  # Xs = target_x dR
    target_u = _block_diag(input_gain, m) @ hold_r[: m * ny]  # Us = target_u dR
    q_bar = _block_diag(q, p)
    q_bar[-nx:, -nx:] = terminal
    r_bar = _block_diag(r, m)
    difference, first = move_differences(m, nu)
    rd_bar = difference.T @ _block_diag(r_delta, m) @ difference
    n_theta = nx + nu + preview * ny

    # Rate bounds per step, only for rate-bounded inputs.
    rated = np.flatnonzero(np.isfinite(limits.input_rate))
    rate_rows = np.concatenate([np.arange(j, m * nu, nu) for j in rated]) if rated.size else np.array([], dtype=int)
    rate_step = np.tile(limits.input_rate * plant.dt, m)[rate_rows]

    def theta_map(dx0: NDArray | None = None, du: NDArray | None = None, dr: NDArray | None = None, rows: int = 0) -> NDArray:
        out = np.zeros((rows, n_theta))
        if dx0 is not None:
            out[:, :nx] = dx0
        if du is not None:
            out[:, nx : nx + nu] = du
        if dr is not None:
            out[:, nx + nu :] = dr
        return out

    u_lower = np.tile((limits.input_lower - plant.u_op) / u_scale, m)
    u_upper = np.tile((limits.input_upper - plant.u_op) / u_scale, m)
    soft = state_constraints == "soft" and nb > 0
    n_eps = nb if soft else 0

    if formulation == "condensed":
        phi = np.vstack([np.linalg.matrix_power(ad, i) for i in range(1, p + 1)])
        gamma = np.zeros((p * nx, p * nu))
        power = bd
        for d in range(p):  # block (i, j) = Ad^(i-j) Bd for i >= j
            for j in range(p - d):
                i = j + d
                gamma[i * nx : (i + 1) * nx, j * nu : (j + 1) * nu] = power
            power = ad @ power
        s = gamma @ hold_u
        hessian_u = ds @ (s.T @ q_bar @ s + r_bar + rd_bar) @ ds
        f_map = theta_map(
            dx0=ds @ s.T @ q_bar @ phi,
            du=-ds @ difference.T @ _block_diag(r_delta, m) @ first,
            dr=-ds @ (s.T @ q_bar @ target_x + r_bar @ target_u),
            rows=m * nu,
        )
        n_decision = m * nu
        input_index = 0
        var_lower, var_upper = u_lower, u_upper
        state_rows = s @ ds  # predicted X = phi dx0 + state_rows z_u
        state_offset_map = phi
        hessian_blocks = [hessian_u]
        linear_maps = [f_map]
        equality_rows: list[tuple[NDArray, NDArray, NDArray]] = []
        select = np.concatenate([np.arange(i * nx, (i + 1) * nx)[bounded] for i in range(p)]) if nb else np.array([], dtype=int)
        bound_rows = state_rows[select]  # rows of the constrained predictions, on z_u
        bound_offset = state_offset_map[select]  # their dependence on dx0
    else:
        dxs = np.diag(np.tile(x_scale, p))
        hessian_x = dxs @ q_bar @ dxs
        hessian_u = ds @ (r_bar + rd_bar) @ ds
        f_x = theta_map(dr=-dxs @ q_bar @ target_x, rows=p * nx)
        f_u = theta_map(du=-ds @ difference.T @ _block_diag(r_delta, m) @ first, dr=-ds @ r_bar @ target_u, rows=m * nu)
        n_decision = p * nx + m * nu
        input_index = p * nx
        # x_i - Ad x_{i-1} - Bd u_{i-1} = 0 (i >= 2);  x_1 - Bd u_0 = Ad dx0.
        dynamics_x = (np.eye(p * nx) - np.kron(np.eye(p, k=-1), ad)) @ dxs
        dynamics_u = -_block_diag(bd, p) @ hold_u @ ds
        rhs = np.zeros((p * nx, n_theta))
        rhs[:nx, :nx] = ad
        equality_rows = [(np.hstack([dynamics_x, dynamics_u]), rhs, rhs)]
        x_lower, x_upper = np.full(p * nx, -np.inf), np.full(p * nx, np.inf)
        if nb and not soft:
            for i in range(p):
                x_lower[i * nx + bounded] = lower_x / span
                x_upper[i * nx + bounded] = upper_x / span
        var_lower, var_upper = np.concatenate([x_lower, u_lower]), np.concatenate([x_upper, u_upper])
        hessian_blocks = [hessian_x, hessian_u]
        linear_maps = [f_x, f_u]
        select = np.concatenate([np.arange(i * nx, (i + 1) * nx)[bounded] for i in range(p)]) if nb else np.array([], dtype=int)
        bound_rows = np.hstack([dxs[select], np.zeros((select.size, m * nu))])
        bound_offset = np.zeros((select.size, nx))

    # The QP's objective 0.5 z'Hz + q'z is half the cost: H and q carry the cost's quadratic form and half its linear part.
    n = n_decision + n_eps
    hessian = np.zeros((n, n))
    offset = 0
    for block in hessian_blocks:
        size = block.shape[0]
        hessian[offset : offset + size, offset : offset + size] = block
        offset += size
    linear_map = np.vstack([*linear_maps, np.zeros((n_eps, n_theta))])
    linear0 = np.zeros(n)
    if soft:
        if soft_penalty is None:
            raise ValueError("soft state constraints need `soft_penalty` (rho1, rho2)")
        rho1, rho2 = soft_penalty
        hessian[n_decision:, n_decision:] = rho2 * np.eye(n_eps)
        linear0[n_decision:] = 0.5 * rho1
    hessian = 0.5 * (hessian + hessian.T)  # exact symmetry for the solvers' triangle reads

    rows = _Rows(n)
    zero_map = np.zeros((n, n_theta))
    rows.add(np.eye(n), np.concatenate([var_lower, np.zeros(n_eps)]), zero_map, np.concatenate([var_upper, np.full(n_eps, np.inf)]), zero_map)
    for matrix, low_map, high_map in equality_rows:
        rows.add(matrix, np.zeros(matrix.shape[0]), low_map, np.zeros(matrix.shape[0]), high_map, is_equal=True)
    if rate_rows.size:
        rate_matrix = np.zeros((rate_rows.size, n))
        rate_matrix[:, input_index : input_index + m * nu] = (difference @ ds)[rate_rows]
        rate_map = theta_map(du=first[rate_rows], rows=rate_rows.size)
        rows.add(rate_matrix, -rate_step, rate_map, rate_step, rate_map)
    if nb and (soft or formulation == "condensed"):  # sparse hard bounds are variable bounds
        block = np.zeros((select.size, n))
        block[:, : bound_rows.shape[1]] = bound_rows
        low = np.tile(lower_x, p)
        high = np.tile(upper_x, p)
        offset_map = theta_map(dx0=-bound_offset, rows=select.size)
        if soft:
            slack = np.kron(np.ones((p, 1)), np.diag(span))
            upper_block, lower_block = block.copy(), block.copy()
            upper_block[:, n_decision:] = -slack
            lower_block[:, n_decision:] = slack
            rows.add(upper_block, np.full(select.size, -np.inf), np.zeros_like(offset_map), high, offset_map)
            rows.add(lower_block, low, offset_map, np.full(select.size, np.inf), np.zeros_like(offset_map))
        else:
            rows.add(block, low, offset_map, high, offset_map)
    return rows.qp(hessian, linear0, linear_map, input_index, m)


class _OSQPSolver:
    """One OSQP workspace for a QP; ``solve(w)`` updates the vectors and warm-starts from the last solution.

    Per step it calls the extension object that ``osqp.OSQP`` wraps (its
    ``update_data_vec`` and ``solve``, as ``OSQP.update`` / ``OSQP.solve``
    do): the wrapper re-imports its algebra module and rebuilds a namespace of
    every info field on each call, which costs more than the solve itself on
    QPs this small. Infinite bounds become OSQP_INFTY once, here, as the
    wrapper would do every step (their rows do not depend on the parameter).
    """

    def __init__(self, qp: QP, settings: Mapping[str, Any], parameters: NDArray[np.float64]) -> None:
        self._settings, self._parameters = settings, parameters
        self.resetups = 0
        self._setup(qp)

    def _setup(self, qp: QP) -> None:
        self._osqp = osqp.OSQP()
        q, low, high = qp.vectors(self._parameters)
        hessian, matrix = qp.hessian.tocsc(), qp.constraint_matrix.tocsc()
        # Where the upper triangle's entries sit in the full Hessian's data (numbered from 1: triu drops zeros).
        numbered = sparse.csc_matrix((np.arange(1, hessian.nnz + 1, dtype=np.float64), hessian.indices, hessian.indptr), shape=hessian.shape)
        self._upper = sparse.triu(numbered, format="csc").data.astype(np.int64) - 1
        self._osqp.setup(sparse.triu(hessian, format="csc"), q, matrix, low, high, **self._settings)
        self._patterns = (hessian.indptr, hessian.indices, matrix.indptr, matrix.indices)
        self._clamp(qp)
        self._ext = getattr(self._osqp, "_solver", None)
        if not (hasattr(self._ext, "update_data_vec") and hasattr(self._ext, "solution")):
            self._ext = None  # another osqp release: use the public API

    def _clamp(self, qp: QP) -> None:
        self.source = qp
        infinity = float(self._osqp.constant("OSQP_INFTY"))
        self.qp = replace(qp, lower0=np.maximum(qp.lower0, -infinity), upper0=np.minimum(qp.upper0, infinity))

    def load(self, qp: QP) -> None:
        """Switch to another QP of the same size: its matrix values are updated in place (warm start kept)
        when the sparsity is the same, else the workspace is set up again (counted in ``resetups``)."""
        hessian, matrix = qp.hessian, qp.constraint_matrix
        same = all(new is old or np.array_equal(new, old) for new, old in zip((hessian.indptr, hessian.indices, matrix.indptr, matrix.indices), self._patterns))
        if same:
            self._osqp.update(Px=hessian.data[self._upper], Ax=matrix.data)
            self._clamp(qp)
        else:
            self.resetups += 1
            self._setup(qp)

    def solve(self, parameters: NDArray[np.float64]) -> tuple[NDArray[np.float64] | None, str, int]:
        q, low, high = self.qp.vectors(parameters)
        if self._ext is None:
            self._osqp.update(q=q, l=low, u=high)
            result = self._osqp.solve(raise_error=False)
            info, x = result.info, result.x
        else:
            self._ext.update_data_vec(q=q, l=low, u=high)
            self._ext.solve()
            info, x = self._ext.info, np.array(self._ext.solution.x)
        return (x if info.status_val in _OSQP_SUCCESS else None), info.status, info.iter


_OSQP_SUCCESS = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)


class _DAQPSolver:
    """One DAQP workspace (dual active set, warm-started from the last active set)."""

    def __init__(self, qp: QP, settings: Mapping[str, Any], parameters: NDArray[np.float64]) -> None:
        self._settings, self._parameters = settings, parameters
        self.load(qp)

    def load(self, qp: QP) -> None:
        """Set up for a QP (DAQP works on dense matrices: switching QPs is a new setup, cheap at these sizes)."""
        import daqp  # optional dependency, imported only when asked for

        self.qp = self.source = qp
        n = qp.n_variables
        sense = np.where(qp.equality, 5, 0).astype(np.int32)
        self._model = daqp.Model()
        q, low, high = qp.vectors(self._parameters)
        exitflag, _ = self._model.setup(qp.hessian.toarray(), q, qp.constraint_matrix[n:].toarray(), high, low, sense)
        if exitflag < 0:
            raise ValueError(f"DAQP could not set up this QP (exit flag {exitflag}); its Hessian must be positive definite")
        for key, value in self._settings.items():
            self._model.settings[key] = value

    def solve(self, parameters: NDArray[np.float64]) -> tuple[NDArray[np.float64] | None, str, int]:
        q, low, high = self.qp.vectors(parameters)
        self._model.update(f=q, bupper=high, blower=low)
        x, _, exitflag, info = self._model.solve()
        return (x if exitflag > 0 else None), _DAQP_STATUS.get(exitflag, f"daqp exit {exitflag}"), info["iterations"]


# DAQP's exit flags (https://darnstrom.github.io/daqp/parameters).
_DAQP_STATUS = {1: "solved", 2: "solved (soft constraints violated)", -1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit", -5: "non-convex", -6: "initial point infeasible"}


class MPCPolicy(LinearPolicy):
    """Linear MPC on the nominal model with SB3's ``predict`` (DESIGN.md's formulation).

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

    Parameters
    ----------
    plant, limits, observation_layout
        As :class:`~controllers._base.LinearPolicy`.
    horizon : int
        Prediction horizon p >= 1.
    control_horizon : int
        Control horizon 1 <= m <= p.
    q, r : array_like, optional
        State and input weights (matrix or diagonal); Bryson's rule if omitted.
    r_delta : array_like
        Input-rate weight (0 by default).
    terminal_cost : {"none", "lqr"}
        ``"lqr"`` puts the Riccati solution of (Ad, Bd, Q, R) on the last state.
    state_constraints : {"hard", "soft", "none"}
        How the limits' state bounds enter the QP.
    soft_penalty : (float, float), optional
        ``(rho1, rho2)`` of the slack cost (slacks in units of each state's
        bound span). By default ``rho1 = 10 c`` and ``rho2 = c / 1000`` with
        ``c`` the cost of every bounded state off by its span and every input
        by half its range over the horizon: large enough that soft equals hard
        whenever hard is feasible (checked against the hard solution in the
        tests). OSQP needs thousands of iterations on these slack QPs (the
        slack's multiplier is huge when no bound needs relaxing); DAQP solves
        them in a few, so the soft retry of hard constraints uses DAQP and
        ``state_constraints="soft"`` with OSQP warns.
    formulation : {"condensed", "sparse"}
        Inputs only, or states and inputs with the dynamics as equalities (for long horizons).
    solver : {"osqp", "daqp"}
        QP solver.
    solver_settings : mapping, optional
        Passed to the solver (OSQP: ``eps_abs``, ``max_iter``, ...).
    strict : bool
        Raise :class:`MPCSolveError` on a failed solve instead of falling back.
    offset_free : bool or DisturbanceEstimator
        Solve from a Kalman estimate of the state with the targets shifted by
        the estimated output disturbance (offset-free MPC).
    """

    def __init__(
        self,
        plant: Any,
        limits: Any,
        observation_layout: Mapping[str, slice],
        *,
        horizon: int = 10,
        control_horizon: int = 3,
        q: ArrayLike | None = None,
        r: ArrayLike | None = None,
        r_delta: ArrayLike = 0.0,
        terminal_cost: str = "none",
        state_constraints: str = "hard",
        soft_penalty: tuple[float, float] | None = None,
        formulation: str = "condensed",
        solver: str = "osqp",
        solver_settings: Mapping[str, Any] | None = None,
        strict: bool = False,
        offset_free: Any = False,
    ) -> None:
        super().__init__(plant, limits, observation_layout)
        self._use_estimator(offset_free)
        check_horizons(horizon, control_horizon)
        for name, value, options in [
            ("terminal_cost", terminal_cost, TERMINAL_COSTS),
            ("state_constraints", state_constraints, STATE_CONSTRAINTS),
            ("formulation", formulation, FORMULATIONS),
            ("solver", solver, SOLVERS),
        ]:
            if value not in options:
                raise ValueError(f"`{name}` must be one of {list(options)}, got {value!r}")
        if soft_penalty is not None and not (len(soft_penalty) == 2 and all(np.isfinite(v) and v > 0 for v in soft_penalty)):
            raise ValueError(f"`soft_penalty` must be two positive numbers (rho1, rho2), got {soft_penalty!r}")
        if state_constraints == "soft" and solver == "osqp":
            warnings.warn(
                "OSQP converges slowly on soft-constrained MPC QPs (thousands of iterations, often its "
                "iteration limit); use solver='daqp', or the default state_constraints='hard', whose soft retry runs on DAQP",
                stacklevel=3,
            )
        nx, nu = plant.n_states, plant.n_inputs
        default_q, default_r = bryson_weights(plant, limits)
        self.q = weight_matrix(default_q if q is None else q, "q", nx, positive_definite=False)
        self.r = weight_matrix(default_r if r is None else r, "r", nu, positive_definite=True)
        self.r_delta = weight_matrix(r_delta, "r_delta", nu, positive_definite=False)
        self.horizon, self.control_horizon = int(horizon), int(control_horizon)
        self.terminal_cost, self.state_constraints = terminal_cost, state_constraints
        self.formulation, self.solver, self.strict = formulation, solver, bool(strict)
        self.lqr = LQRPolicy(plant, limits, observation_layout, q=self.q, r=self.r)
        if soft_penalty is None:
            # The cost of every bounded state off by its whole span, and every input by half its
            # range, over the horizon: the scale against which a slack must be expensive.
            bounded = np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper)
            span = np.where(np.isfinite(limits.state_upper - limits.state_lower), limits.state_upper - limits.state_lower, 1.0)
            scale = horizon * float(np.sum(np.diag(self.q)[bounded] * span[bounded] ** 2))
            scale += control_horizon * float(np.sum(np.diag(self.r) * (0.5 * (limits.input_upper - limits.input_lower)) ** 2))
            # Measured multipliers of the hard QP's state rows (DAQP, random states) stay
            # 100-1000 times below rho1 = 10 scale on both presets: exact, with margin.
            soft_penalty = (10.0 * scale, 1e-3 * scale)
        self.soft_penalty = (float(soft_penalty[0]), float(soft_penalty[1]))
        self._qp_options = dict(
            horizon=self.horizon,
            control_horizon=self.control_horizon,
            q=self.q,
            r=self.r,
            r_delta=self.r_delta,
            preview=self.reference_preview,
            formulation=formulation,
            soft_penalty=self.soft_penalty,
        )
        self._has_state_bounds = bool(np.any(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper)))
        self._selection = self.selection()
        self._nominal = self._design(plant)
        self.qp, self.soft_qp = self._nominal.qp, self._soft(self._nominal)
        self._observation_qp, self._observation_soft_qp = self._nominal.observation_qp, self._nominal.observation_soft_qp
        self._action_op = self._nominal.action_op
        # Solvers are set up at the nominal operating point (any parameter would do).
        self._nominal_observation = np.zeros(self._internal_size)
        self._nominal_observation[self._selection.argmax(axis=1)] = -self._nominal.theta_offset
        if solver == "osqp":
            defaults = OSQP_SETTINGS
            self._solver_class = _OSQPSolver
        else:
            defaults = {}
            self._solver_class = _DAQPSolver
        self.solver_settings = {**defaults, **(solver_settings or {})}
        self._solvers: list[_OSQPSolver | _DAQPSolver] = []
        self._soft_solvers: list[_DAQPSolver | None] = []
        self._plans: list[NDArray[np.float64] | None] = []
        self._plan_ages: list[int] = []
        self.fallback_counts: dict[str, int] = {"soft": 0, "shifted": 0, "lqr": 0}

    def _design(self, plant: Any) -> _Design:
        """The QP of one linear model, on the raw observation (its soft retry is built when first needed)."""
        terminal = dlqr(plant.ad, plant.bd, self.q, self.r)[1] if self.terminal_cost == "lqr" else self.q
        qp = build_qp(plant, self.limits, state_constraints=self.state_constraints, terminal=terminal, **self._qp_options)
        # The solvers take the raw observation: theta = S obs - [x_op, u_op, y_op ...].
        theta_op = np.concatenate([plant.x_op, plant.u_op, np.tile(plant.y_op, self.reference_preview)])
        # action = (u - u_low) / half - 1 = z_u0 + (u_op - u_low) / half - 1, since z_u = (u - u_op) / half.
        return _Design(plant, terminal, qp, qp.reparametrized(self._selection, -theta_op), -theta_op, self.to_action(plant.u_op))

    def _soft(self, design: _Design) -> QP | None:
        """The soft-constrained retry of a hard-constrained design (None when there is none), built once."""
        if self.state_constraints != "hard" or not self._has_state_bounds:
            return None
        if design.soft_qp is None:
            design.soft_qp = build_qp(design.plant, self.limits, state_constraints="soft", terminal=design.terminal, **self._qp_options)
            design.observation_soft_qp = design.soft_qp.reparametrized(self._selection, design.theta_offset)
        return design.soft_qp

    def _design_for(self, index: int, observation: NDArray[np.float64]) -> _Design:
        """The model env ``index`` is controlled with at this observation: the nominal one here."""
        return self._nominal

    def _make_solver(self, qp: QP) -> _OSQPSolver | _DAQPSolver:
        return self._solver_class(qp, self.solver_settings, self._nominal_observation)

    def _make_soft_solver(self, qp: QP) -> _DAQPSolver:
        # The soft retry always runs on DAQP: on these slack QPs OSQP's ADMM stalls for
        # thousands of iterations (the slack bound's multiplier is about rho1), DAQP takes a few.
        settings = self.solver_settings if self.solver == "daqp" else {}
        return _DAQPSolver(qp, settings, self._nominal_observation)

    @classmethod
    def from_env(cls, env: Any, **options: Any) -> MPCPolicy:
        """Build from an env's nominal model.

        ``q``, ``r``, ``horizon`` and ``control_horizon`` default to the
        preset's ``mpc_weights``, ``mpc_horizon`` and ``mpc_control_horizon``
        when its params have them; any keyword of the constructor overrides.
        """
        plant, limits, layout, params = env_model(env)
        preset_horizons(params, preset_weights(params, "mpc_weights", options))
        return cls(plant, limits, layout, **options)

    def _grow(self, n: int) -> None:
        while len(self._solvers) < n:
            self._solvers.append(self._make_solver(self._observation_qp))
            self._soft_solvers.append(None)
            self._plans.append(None)
            self._plan_ages.append(0)
        super()._grow(n)

    def _reset(self, index: int) -> None:
        self._plans[index] = None

    def _action(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], dict[str, Any]]:
        start = time.perf_counter()
        nu, m, fallback = self.plant.n_inputs, self.control_horizon, None
        design = self._design_for(index, observation)
        solver = self._solvers[index]
        if solver.source is not design.observation_qp:
            solver.load(design.observation_qp)
        solution, status, iterations = solver.solve(observation)
        qp = design.qp
        if solution is None and self.strict:
            x, u_prev, _ = self.split(observation)
            raise MPCSolveError(f"MPC solve failed ({status}) at x = {x.tolist()}, u_prev = {u_prev.tolist()}")
        if solution is None and self._soft(design) is not None:
            soft_solver = self._soft_solvers[index]
            if soft_solver is None or soft_solver.source is not design.observation_soft_qp:
                soft_solver = self._soft_solvers[index] = self._make_soft_solver(design.observation_soft_qp)
            solution, status, more = soft_solver.solve(observation)
            iterations += more
            qp, fallback = design.soft_qp, "soft"
        if solution is not None:
            plan = solution[qp.input_index : qp.input_index + m * nu]
            self._plans[index], self._plan_ages[index] = plan, 0
        elif self._plans[index] is not None and self._plan_ages[index] + 1 < m:
            # The last plan still has moves of its own left: take the next one.
            previous = self._plans[index]
            plan = np.concatenate([previous[nu:], previous[-nu:]])
            self._plans[index] = plan
            self._plan_ages[index] += 1
            fallback = "shifted"
        else:
            self._plans[index] = None
            fallback = "lqr"
        if fallback is None:
            action = design.action_op + plan[:nu]
        else:
            self.fallback_counts[fallback] += 1
            action = self.lqr.action(observation) if fallback == "lqr" else design.action_op + plan[:nu]
        return action, {"solve_time": time.perf_counter() - start, "status": status, "iterations": iterations, "fallback": fallback}
