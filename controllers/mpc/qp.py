"""The parametric QP of condensed and sparse linear MPC: its data, its row builder, the prediction matrices, :func:`build_qp`.

Every condensed builder here (:func:`build_qp`, adaptive MPC's re-condensing,
Koopman MPC's lifted QP) takes its predictions from :func:`prediction_matrices`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy import sparse

from controllers.estimation import disturbance_targets
from controllers.lqr import dlqr
from controllers.mpc.settings import MPCSettings

if TYPE_CHECKING:
    from pam_envs.plant import Limits, LinearPlant

__all__ = ["QP", "RowBuilder", "build_qp", "disturbance_predictions", "hold_pattern", "move_differences", "prediction_matrices"]


@dataclass(frozen=True, eq=False)
class QP:
    """A parametric QP ``min 0.5 z'Hz + q'z  s.t.  lower <= A z <= upper``.

    The vectors are affine in ``theta = [dx0 (nx), du_prev (nu), dR (P ny)]``
    (deviations of state, previous input and reference preview from the
    operating point): ``q = linear0 + linear_map theta``, and likewise for the
    bounds. The first ``n_variables`` rows of ``A`` are the identity (bounds
    on each variable, +-inf where none); the rest are general rows.

    Parameters
    ----------
    hessian : scipy.sparse.csc_matrix, shape (n, n)
        H (symmetric, positive definite on the variables).
    constraint_matrix : scipy.sparse.csc_matrix, shape (n_rows, n)
        A.
    linear0, linear_map : ndarray, shapes (n,) and (n, n_theta)
        ``q = linear0 + linear_map theta``.
    lower0, lower_map, upper0, upper_map : ndarray, shapes (n_rows,) and (n_rows, n_theta)
        The bounds, likewise affine in ``theta`` (``+-inf`` where a row has no bound on that side).
    equality : ndarray of bool, shape (n_rows,)
        Rows that are equalities (the sparse formulation's dynamics).
    input_index : int
        Where the moves start in ``z``.
    n_moves : int
        The control horizon m.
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
    _base: NDArray[np.float64] = field(init=False, repr=False)
    _stacked: NDArray[np.float64] = field(init=False, repr=False)
    _split: tuple[int, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # One product per step instead of three: [q; lower; upper] = base + stacked theta.
        object.__setattr__(self, "_base", np.concatenate([self.linear0, self.lower0, self.upper0]))
        object.__setattr__(self, "_stacked", np.vstack([self.linear_map, self.lower_map, self.upper_map]))
        object.__setattr__(self, "_split", (self.linear0.size, self.linear0.size + self.lower0.size))

    @property
    def n_variables(self) -> int:
        """Number of decision variables n."""
        return int(self.hessian.shape[0])

    @property
    def n_parameters(self) -> int:
        """Size of the parameter ``theta``."""
        return int(self.linear_map.shape[1])

    def reparametrized(self, matrix: NDArray[np.float64], offset: NDArray[np.float64]) -> QP:
        """The same QP in a new parameter ``w`` with ``theta = matrix @ w + offset``.

        Parameters
        ----------
        matrix : ndarray, shape (n_theta, n_w)
        offset : ndarray, shape (n_theta,)

        Returns
        -------
        QP
            Used to put a QP on the raw observation: ``theta = S obs - [x_op, u_op, y_op ...]``.
        """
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
        """The QP's vectors at a parameter value.

        Parameters
        ----------
        theta : ndarray, shape (n_theta,)

        Returns
        -------
        q, lower, upper : ndarray
        """
        values = self._base + self._stacked @ theta
        first, second = self._split
        return values[:first], values[first:second], values[second:]


def _block_diag(block: NDArray[np.float64], count: int) -> NDArray[Any]:
    return np.kron(np.eye(count), block)


def hold_pattern(rows: int, columns: int) -> NDArray[np.float64]:
    """The 0/1 matrix whose row ``i`` picks column ``min(i, columns - 1)``: the last move (or previewed sample) held.

    Parameters
    ----------
    rows, columns : int

    Returns
    -------
    ndarray, shape (rows, columns)
    """
    pattern = np.zeros((rows, columns))
    pattern[np.arange(rows), np.minimum(np.arange(rows), columns - 1)] = 1.0
    return pattern


def move_differences(moves: int, n_inputs: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The move differences ``D U - E u_prev = [u_0 - u_prev, u_1 - u_0, ...]`` of stacked moves ``U``.

    Parameters
    ----------
    moves : int
        Control horizon m.
    n_inputs : int
        nu.

    Returns
    -------
    d : ndarray, shape (m nu, m nu)
    e : ndarray, shape (m nu, nu)
    """
    difference = np.eye(moves * n_inputs) - np.eye(moves * n_inputs, k=-n_inputs)
    first = np.zeros((moves * n_inputs, n_inputs))
    first[:n_inputs] = np.eye(n_inputs)
    return difference, first


@lru_cache(maxsize=32)
def _structure(horizon: int, control_horizon: int, n_inputs: int) -> tuple[NDArray[np.int_], NDArray[Any]]:
    """The block-Toeplitz index of ``Ad^(i-j) Bd`` (``horizon`` above the diagonal: a zero block) and the move hold."""
    rows = np.arange(horizon)[:, None] - np.arange(horizon)[None, :]
    toeplitz: NDArray[np.int_] = np.where(rows >= 0, rows, horizon)
    hold: NDArray[Any] = np.kron(hold_pattern(horizon, control_horizon), np.eye(n_inputs))
    toeplitz.setflags(write=False)
    hold.setflags(write=False)
    return toeplitz, hold


def prediction_matrices(
    ad: NDArray[np.float64], bd: NDArray[np.float64], horizon: int, control_horizon: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The condensed predictions ``X = Phi x_0 + Gamma U`` over ``p`` steps with ``m`` moves held after the last.

    ``X = [x_1; ...; x_p]``, ``U = [u_0; ...; u_{m-1}]`` and ``u_j = u_{m-1}`` for ``j >= m``::

        Phi = [Ad; Ad^2; ...; Ad^p],   Gamma = T H,   T_ij = Ad^(i-j) Bd (i >= j, else 0)

    with ``H`` the hold of the moves. The powers are built by repeated
    products, in one pass, and ``T`` by indexing them: this function runs
    every step of adaptive MPC.

    Parameters
    ----------
    ad : ndarray, shape (nx, nx)
    bd : ndarray, shape (nx, nu)
    horizon : int
        p.
    control_horizon : int
        m.

    Returns
    -------
    phi : ndarray, shape (p nx, nx)
    gamma : ndarray, shape (p nx, m nu)
    """
    nx, nu = bd.shape
    p = horizon
    # impulses[p] stays zero: the Toeplitz index points above-diagonal blocks at it.
    impulses = np.zeros((p + 1, nx, nu))
    powers = np.empty((p, nx, nx))
    impulse, power = bd, ad
    for k in range(p):
        impulses[k], powers[k] = impulse, power
        impulse, power = ad @ impulse, ad @ power
    toeplitz, hold = _structure(p, control_horizon, nu)
    gamma = impulses[toeplitz].transpose(0, 2, 1, 3).reshape(p * nx, p * nu)
    return powers.reshape(p * nx, nx), gamma @ hold


def disturbance_predictions(phi: NDArray[np.float64], g: NDArray[np.float64], horizon: int) -> NDArray[np.float64]:
    """How a constant disturbance moves the predicted states: ``X += Psi d``.

    ``Psi_i = sum_{j<i} Ad^j G``: block ``i`` is ``G + Ad Psi_{i-1}``, written
    with the powers ``Ad^j`` that :func:`prediction_matrices` already has.

    Parameters
    ----------
    phi : ndarray, shape (p nx, nx)
        ``[Ad; Ad^2; ...; Ad^p]``.
    g : ndarray, shape (nx, nd)
        Where the disturbance enters the state.
    horizon : int
        p.

    Returns
    -------
    ndarray, shape (p nx, nd)
    """
    nx, nd = g.shape
    effects = np.concatenate([g[None], phi.reshape(horizon, nx, nx)[:-1] @ g], axis=0)  # Ad^j G for j = 0 .. p-1
    return np.cumsum(effects, axis=0).reshape(horizon * nx, nd)


class RowBuilder:
    """The constraint rows of a QP being built: blocks of ``A`` with bounds affine in the parameter.

    Parameters
    ----------
    n_variables : int
        Columns of every block (blocks are zero-padded on the right).
    """

    def __init__(self, n_variables: int) -> None:
        self.n_variables = n_variables
        self._blocks: list[tuple[NDArray[np.float64], ...]] = []

    def add(
        self,
        matrix: NDArray[np.float64],
        low0: NDArray[np.float64],
        low_map: NDArray[np.float64],
        high0: NDArray[np.float64],
        high_map: NDArray[np.float64],
        is_equal: bool = False,
    ) -> None:
        """Add rows ``low0 + low_map theta <= matrix z <= high0 + high_map theta``.

        Parameters
        ----------
        matrix : ndarray, shape (rows, <= n_variables)
        low0, high0 : ndarray, shape (rows,)
        low_map, high_map : ndarray, shape (rows, n_theta)
        is_equal : bool
            The rows are equalities (``low == high``).
        """
        if matrix.shape[1] < self.n_variables:
            matrix = np.hstack([matrix, np.zeros((matrix.shape[0], self.n_variables - matrix.shape[1]))])
        self._blocks.append((matrix, low0, low_map, high0, high_map, np.full(matrix.shape[0], is_equal)))

    def qp(
        self,
        hessian: NDArray[np.float64],
        linear0: NDArray[np.float64],
        linear_map: NDArray[np.float64],
        input_index: int,
        n_moves: int,
    ) -> QP:
        """The QP of these rows and a cost.

        Parameters
        ----------
        hessian : ndarray, shape (n, n)
        linear0 : ndarray, shape (n,)
        linear_map : ndarray, shape (n, n_theta)
        input_index : int
            Where the moves start among the variables.
        n_moves : int
            The control horizon m.

        Returns
        -------
        QP
        """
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
    plant: LinearPlant,
    limits: Limits,
    settings: MPCSettings,
    preview: int,
    disturbance: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> QP:
    """docs/design.md's MPC QP of one linear model, in normalized variables (inputs by half their range, states by their scale).

    Cost, in deviations from the operating point::

        sum_{i=1..p} (x_i - xs_i)' Q_i (x_i - xs_i) + sum_{j<m} (u_j - us_j)' R (u_j - us_j)
                                                    + (u_j - u_{j-1})' R_delta (u_j - u_{j-1})

    with ``Q_p`` the Riccati solution when ``terminal_cost="lqr"`` (else Q),
    ``u_j = u_{m-1}`` for ``j >= m``, ``u_{-1}`` the previous input and
    ``(xs_i, us_{i-1})`` the equilibrium of ``r_{k+i}`` (the last previewed
    sample held). Soft state bounds add one slack per bounded state, in
    units of the state's scale and shared over the horizon, costing
    ``rho2 |eps|^2 + rho1 sum(eps)``.

    Parameters
    ----------
    plant : LinearPlant
        The model.
    limits : Limits
        Input, rate and state bounds.
    settings : MPCSettings
        Horizons, weights, terminal cost, constraint handling, formulation.
    preview : int
        Previewed reference samples P in the parameter.
    disturbance : (ndarray, ndarray), optional
        ``(G, H)`` of an estimated constant disturbance ``d``
        (:class:`~controllers.estimation.StateObserver`): it enters the
        predictions (``x+ = Ad x + Bd u + G d``) and the targets (``C xs + D us + H d = r``).

    Returns
    -------
    QP
        Affine in ``theta = [dx0 (nx), du_prev (nu), dR (P ny)]``, followed by ``d (nd)`` with a disturbance.

    Raises
    ------
    ValueError
        For weights that fail their checks, or a plant with no equilibrium for its outputs.
    """
    nx, nu, ny = plant.n_states, plant.n_inputs, plant.n_outputs
    p, m = settings.horizon, settings.control_horizon
    ad, bd = plant.ad, plant.bd
    state_gain, input_gain = plant.steady_state_gains()
    q, r, r_delta = settings.weights(plant, limits)
    terminal = dlqr(ad, bd, q, r)[1] if settings.terminal_cost == "lqr" else q
    state_constraints, formulation = settings.state_constraints, settings.formulation

    # Normalized variables: each input by half its range, each state by its bound span, so OSQP's tolerances mean the same on both plants.
    u_scale = 0.5 * (limits.input_upper - limits.input_lower)
    ds = np.diag(np.tile(u_scale, m))
    bounded = (
        np.flatnonzero(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper))
        if state_constraints != "none"
        else np.array([], dtype=int)
    )
    nb = bounded.size
    lower_x = (limits.state_lower - plant.x_op)[bounded]
    upper_x = (limits.state_upper - plant.x_op)[bounded]
    x_scale = np.ones(nx)
    for i in bounded:
        low, high = limits.state_lower[i] - plant.x_op[i], limits.state_upper[i] - plant.x_op[i]
        x_scale[i] = (
            (high - low)
            if np.isfinite(low) and np.isfinite(high)
            else max(abs(low) if np.isfinite(low) else 0.0, abs(high) if np.isfinite(high) else 0.0, 1e-12)
        )
    span = x_scale[bounded]

    # Input sequence over p steps from the m moves, reference hold, targets.
    hold_u = np.kron(hold_pattern(p, m), np.eye(nu))
    hold_r = np.kron(hold_pattern(p, preview), np.eye(ny))
    # Targets are linear in the previewed references: one map, computed once.
    target_x = _block_diag(state_gain, p) @ hold_r  # Xs = target_x dR
    target_u = _block_diag(input_gain, m) @ hold_r[: m * ny]  # Us = target_u dR
    q_bar = _block_diag(q, p)
    q_bar[-nx:, -nx:] = terminal
    r_bar = _block_diag(r, m)
    difference, first = move_differences(m, nu)
    rd_bar = difference.T @ _block_diag(r_delta, m) @ difference
    g, h = disturbance if disturbance is not None else (np.zeros((nx, 0)), np.zeros((ny, 0)))
    nd = g.shape[1]
    n_theta = nx + nu + preview * ny + nd

    # Rate bounds per step, only for rate-bounded inputs.
    rated = np.flatnonzero(np.isfinite(limits.input_rate))
    rate_rows = np.concatenate([np.arange(j, m * nu, nu) for j in rated]) if rated.size else np.array([], dtype=int)
    # Rate bounds become per-step bounds on the move differences, the first against u_prev.
    rate_step = np.tile(limits.input_rate * plant.dt, m)[rate_rows]

    def theta_map(
        dx0: NDArray | None = None, du: NDArray | None = None, dr: NDArray | None = None, dd: NDArray | None = None, rows: int = 0
    ) -> NDArray:
        out = np.zeros((rows, n_theta))
        if dx0 is not None:
            out[:, :nx] = dx0
        if du is not None:
            out[:, nx : nx + nu] = du
        if dr is not None:
            out[:, nx + nu : n_theta - nd] = dr
        if dd is not None and nd:
            out[:, n_theta - nd :] = dd
        return out

    # A disturbance shifts the targets (Xd, Ud per unit d) and, through G, the predictions (Psi).
    state_d, input_d = disturbance_targets(plant, g, h) if nd else (np.zeros((nx, 0)), np.zeros((nu, 0)))
    target_xd = np.tile(state_d, (p, 1))
    target_ud = np.tile(input_d, (m, 1))

    u_lower = np.tile((limits.input_lower - plant.u_op) / u_scale, m)
    u_upper = np.tile((limits.input_upper - plant.u_op) / u_scale, m)
    soft = state_constraints == "soft" and nb > 0
    # One slack per bounded state, shared over the horizon (docs/design.md): few variables, exact penalty.
    n_eps = nb if soft else 0

    if formulation == "condensed":
        phi, s = prediction_matrices(ad, bd, p, m)
        psi = disturbance_predictions(phi, g, p) if nd else np.zeros((p * nx, 0))
        hessian_u = ds @ (s.T @ q_bar @ s + r_bar + rd_bar) @ ds
        f_map = theta_map(
            dx0=ds @ s.T @ q_bar @ phi,
            du=-ds @ difference.T @ _block_diag(r_delta, m) @ first,
            dr=-ds @ (s.T @ q_bar @ target_x + r_bar @ target_u),
            dd=ds @ (s.T @ q_bar @ (psi - target_xd) - r_bar @ target_ud),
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
        bound_disturbance = psi[select]  # and on d
    else:
        dxs = np.diag(np.tile(x_scale, p))
        hessian_x = dxs @ q_bar @ dxs
        hessian_u = ds @ (r_bar + rd_bar) @ ds
        f_x = theta_map(dr=-dxs @ q_bar @ target_x, dd=-dxs @ q_bar @ target_xd, rows=p * nx)
        f_u = theta_map(
            du=-ds @ difference.T @ _block_diag(r_delta, m) @ first,
            dr=-ds @ r_bar @ target_u,
            dd=-ds @ r_bar @ target_ud,
            rows=m * nu,
        )
        n_decision = p * nx + m * nu
        input_index = p * nx
        # x_i - Ad x_{i-1} - Bd u_{i-1} = G d (i >= 2);  x_1 - Bd u_0 = Ad dx0 + G d.
        dynamics_x = (np.eye(p * nx) - np.kron(np.eye(p, k=-1), ad)) @ dxs
        dynamics_u = -_block_diag(bd, p) @ hold_u @ ds
        rhs = np.zeros((p * nx, n_theta))
        rhs[:nx, :nx] = ad
        if nd:
            rhs[:, n_theta - nd :] = np.tile(g, (p, 1))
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
        bound_disturbance = np.zeros((select.size, nd))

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
        rho1, rho2 = settings.penalty(q, r, limits)
        hessian[n_decision:, n_decision:] = rho2 * np.eye(n_eps)
        linear0[n_decision:] = 0.5 * rho1
    hessian = 0.5 * (hessian + hessian.T)  # exact symmetry for the solvers' triangle reads

    rows = RowBuilder(n)
    zero_map = np.zeros((n, n_theta))
    rows.add(
        np.eye(n),
        np.concatenate([var_lower, np.zeros(n_eps)]),
        zero_map,
        np.concatenate([var_upper, np.full(n_eps, np.inf)]),
        zero_map,
    )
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
        offset_map = theta_map(dx0=-bound_offset, dd=-bound_disturbance, rows=select.size)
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
