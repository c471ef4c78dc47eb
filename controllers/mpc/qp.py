"""The parametric QP of condensed and sparse linear MPC: its data, its row builder, the prediction matrices, :func:`build_qp`.

Every condensed builder here (:func:`build_qp`, adaptive MPC's re-condensing,
Koopman MPC's lifted QP) takes its predictions from :func:`prediction_matrices`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy import sparse

from controllers.estimation import disturbance_targets
from controllers.lqr import dlqr
from controllers.mpc.settings import MPCSettings

if TYPE_CHECKING:
    from pam_envs.plant import Limits, LinearPlant

__all__ = [
    "QP",
    "RowBuilder",
    "ThetaLayout",
    "build_qp",
    "disturbance_predictions",
    "hold_pattern",
    "move_differences",
    "prediction_matrices",
    "rate_bounds",
]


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


class ThetaLayout:
    """The blocks of a parametric QP's ``theta``, in order, and maps of rows onto them.

    Parameters
    ----------
    **sizes : int
        Each block's name and length, in ``theta``'s order (``ThetaLayout(dx0=nx, du=nu, dr=P * ny, dd=nd)``).
    """

    def __init__(self, **sizes: int) -> None:
        self.slices: dict[str, slice] = {}
        offset = 0
        for name, size in sizes.items():
            self.slices[name] = slice(offset, offset + size)
            offset += size
        self.size = offset
        """The length of ``theta``."""

    def map(self, count: int, **blocks: NDArray[np.float64] | None) -> NDArray[np.float64]:
        """``count`` rows on ``theta``, zero but for the given blocks.

        Parameters
        ----------
        count : int
            Rows.
        **blocks : ndarray, shape (count, block size), or None
            The columns of each named block (an empty block, or None, is left zero).

        Returns
        -------
        ndarray, shape (count, size)
        """
        out = np.zeros((count, self.size))
        for name, block in blocks.items():
            where = self.slices[name]
            if block is not None and where.stop > where.start:
                out[:, where] = block
        return out


def rate_bounds(limits: Limits, dt: float, moves: int) -> tuple[NDArray[np.int_], NDArray[np.float64]]:
    """The rate-bounded rows of the stacked move differences (:func:`move_differences`) and each one's bound per step.

    Parameters
    ----------
    limits : Limits
        ``input_rate`` per input, inf where unbounded.
    dt : float
        Sample time [s].
    moves : int
        Stacked moves.

    Returns
    -------
    rows : ndarray of int
        Indices into the ``moves * nu`` differences (input by input).
    step : ndarray
        ``input_rate * dt`` of each.
    """
    nu = limits.input_rate.size
    rated = np.flatnonzero(np.isfinite(limits.input_rate))
    if not rated.size:
        return np.array([], dtype=int), np.array([])
    picks = np.concatenate([np.arange(j, moves * nu, nu) for j in rated])
    return picks, np.tile(limits.input_rate * dt, moves)[picks]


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
    state_gain, input_gain = plant.steady_state_gains()
    q, r, r_delta = settings.weights(plant, limits)
    terminal = dlqr(plant.ad, plant.bd, q, r)[1] if settings.terminal_cost == "lqr" else q

    # Normalized variables: each input by half its range, each state by its bound span, so OSQP's tolerances mean the same on both plants.
    u_scale = 0.5 * (limits.input_upper - limits.input_lower)
    bounded, x_scale = _state_scale(plant, limits, settings.state_constraints)
    # Targets are linear in the previewed references: one map, computed once.
    hold_r = np.kron(hold_pattern(p, preview), np.eye(ny))
    q_bar = _block_diag(q, p)
    q_bar[-nx:, -nx:] = terminal
    difference, first = move_differences(m, nu)
    g, h = disturbance if disturbance is not None else (np.zeros((nx, 0)), np.zeros((ny, 0)))
    nd = g.shape[1]
    # A disturbance shifts the targets (Xd, Ud per unit d) and, through G, the predictions (Psi).
    state_d, input_d = disturbance_targets(plant, g, h) if nd else (np.zeros((nx, 0)), np.zeros((nu, 0)))
    nb = bounded.size
    shared = _Shared(
        plant=plant,
        p=p,
        m=m,
        ds=np.diag(np.tile(u_scale, m)),
        q_bar=q_bar,
        r_bar=_block_diag(r, m),
        rate_cost=difference.T @ _block_diag(r_delta, m) @ difference,
        difference=difference,
        first=first,
        rate_block=_block_diag(r_delta, m),
        target_x=_block_diag(state_gain, p) @ hold_r,  # Xs = target_x dR
        target_u=_block_diag(input_gain, m) @ hold_r[: m * ny],  # Us = target_u dR
        target_xd=np.tile(state_d, (p, 1)),
        target_ud=np.tile(input_d, (m, 1)),
        g=g,
        bounded=bounded,
        select=np.concatenate([np.arange(i * nx, (i + 1) * nx)[bounded] for i in range(p)]) if nb else np.array([], dtype=int),
        x_scale=x_scale,
        lower_x=(limits.state_lower - plant.x_op)[bounded],
        upper_x=(limits.state_upper - plant.x_op)[bounded],
        u_lower=np.tile((limits.input_lower - plant.u_op) / u_scale, m),
        u_upper=np.tile((limits.input_upper - plant.u_op) / u_scale, m),
        # One slack per bounded state, shared over the horizon (docs/design.md): few variables, exact penalty.
        soft=settings.state_constraints == "soft" and nb > 0,
        theta=ThetaLayout(dx0=nx, du=nu, dr=preview * ny, dd=nd),
    )
    terms = _condensed(shared) if settings.formulation == "condensed" else _sparse(shared)
    n_eps = nb if shared.soft else 0
    n_theta = shared.theta.size

    # The QP's objective 0.5 z'Hz + q'z is half the cost: H and q carry the cost's quadratic form and half its linear part.
    n = terms.n_decision + n_eps
    hessian = np.zeros((n, n))
    offset = 0
    for block in terms.hessian_blocks:
        size = block.shape[0]
        hessian[offset : offset + size, offset : offset + size] = block
        offset += size
    linear_map = np.vstack([*terms.linear_maps, np.zeros((n_eps, n_theta))])
    linear0 = np.zeros(n)
    if shared.soft:
        rho1, rho2 = settings.penalty(q, r, limits)
        hessian[terms.n_decision :, terms.n_decision :] = rho2 * np.eye(n_eps)
        linear0[terms.n_decision :] = 0.5 * rho1
    hessian = 0.5 * (hessian + hessian.T)  # exact symmetry for the solvers' triangle reads

    rows = RowBuilder(n)
    zero_map = np.zeros((n, n_theta))
    rows.add(
        np.eye(n),
        np.concatenate([terms.var_lower, np.zeros(n_eps)]),
        zero_map,
        np.concatenate([terms.var_upper, np.full(n_eps, np.inf)]),
        zero_map,
    )
    for matrix, low_map, high_map in terms.equality_rows:
        rows.add(matrix, np.zeros(matrix.shape[0]), low_map, np.zeros(matrix.shape[0]), high_map, is_equal=True)
    # Rate bounds become per-step bounds on the move differences, the first against u_prev.
    picks, rate_step = rate_bounds(limits, plant.dt, m)
    if picks.size:
        rate_matrix = np.zeros((picks.size, n))
        rate_matrix[:, terms.input_index : terms.input_index + m * nu] = (difference @ shared.ds)[picks]
        rate_map = shared.theta.map(picks.size, du=first[picks])
        rows.add(rate_matrix, -rate_step, rate_map, rate_step, rate_map)
    if nb and (shared.soft or settings.formulation == "condensed"):  # sparse hard bounds are variable bounds
        _add_state_rows(rows, shared, terms)
    return rows.qp(hessian, linear0, linear_map, terms.input_index, m)


class _Shared(NamedTuple):
    """What both formulations of :func:`build_qp` are built from (normalized: ``ds`` scales the moves)."""

    plant: LinearPlant
    p: int
    m: int
    ds: NDArray[np.float64]
    q_bar: NDArray[np.float64]
    r_bar: NDArray[np.float64]
    rate_cost: NDArray[np.float64]  # D' R_delta D
    difference: NDArray[np.float64]  # D and E of move_differences: the first move against u_prev
    first: NDArray[np.float64]
    rate_block: NDArray[np.float64]  # R_delta on every move
    target_x: NDArray[np.float64]
    target_u: NDArray[np.float64]
    target_xd: NDArray[np.float64]
    target_ud: NDArray[np.float64]
    g: NDArray[np.float64]
    bounded: NDArray[np.int_]
    select: NDArray[np.int_]  # the bounded states' rows of the stacked predictions
    x_scale: NDArray[np.float64]
    lower_x: NDArray[np.float64]
    upper_x: NDArray[np.float64]
    u_lower: NDArray[np.float64]
    u_upper: NDArray[np.float64]
    soft: bool
    theta: ThetaLayout


class _Terms(NamedTuple):
    """One formulation's decision variables, cost and rows (before the slacks and the shared rows)."""

    n_decision: int
    input_index: int
    hessian_blocks: list[NDArray[np.float64]]
    linear_maps: list[NDArray[np.float64]]
    equality_rows: list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]]
    var_lower: NDArray[np.float64]
    var_upper: NDArray[np.float64]
    bound_rows: NDArray[np.float64]  # the constrained predictions' rows on the decision variables
    bound_offset: NDArray[np.float64]  # their dependence on dx0
    bound_disturbance: NDArray[np.float64]  # and on d


def _state_scale(plant: LinearPlant, limits: Limits, state_constraints: str) -> tuple[NDArray[np.int_], NDArray[np.float64]]:
    """The bounded states (none with ``state_constraints="none"``) and each state's scale: its bound span, 1 if unbounded."""
    bounded = (
        np.flatnonzero(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper))
        if state_constraints != "none"
        else np.array([], dtype=int)
    )
    x_scale = np.ones(plant.n_states)
    for i in bounded:
        low, high = limits.state_lower[i] - plant.x_op[i], limits.state_upper[i] - plant.x_op[i]
        x_scale[i] = (
            (high - low)
            if np.isfinite(low) and np.isfinite(high)
            else max(abs(low) if np.isfinite(low) else 0.0, abs(high) if np.isfinite(high) else 0.0, 1e-12)
        )
    return bounded, x_scale


def _condensed(shared: _Shared) -> _Terms:
    """The moves alone are the variables; the predictions ``X = Phi dx0 + S U + Psi d`` are substituted."""
    plant, p, m, ds, q_bar = shared.plant, shared.p, shared.m, shared.ds, shared.q_bar
    nx, nd = plant.n_states, shared.g.shape[1]
    phi, s = prediction_matrices(plant.ad, plant.bd, p, m)
    psi = disturbance_predictions(phi, shared.g, p) if nd else np.zeros((p * nx, 0))
    hessian_u = ds @ (s.T @ q_bar @ s + shared.r_bar + shared.rate_cost) @ ds
    f_map = shared.theta.map(
        m * plant.n_inputs,
        dx0=ds @ s.T @ q_bar @ phi,
        du=-ds @ shared.difference.T @ shared.rate_block @ shared.first,
        dr=-ds @ (s.T @ q_bar @ shared.target_x + shared.r_bar @ shared.target_u),
        dd=ds @ (s.T @ q_bar @ (psi - shared.target_xd) - shared.r_bar @ shared.target_ud),
    )
    select = shared.select
    state_rows = s @ ds  # predicted X = phi dx0 + state_rows z_u
    return _Terms(
        n_decision=m * plant.n_inputs,
        input_index=0,
        hessian_blocks=[hessian_u],
        linear_maps=[f_map],
        equality_rows=[],
        var_lower=shared.u_lower,
        var_upper=shared.u_upper,
        bound_rows=state_rows[select],
        bound_offset=phi[select],
        bound_disturbance=psi[select],
    )


def _sparse(shared: _Shared) -> _Terms:
    """States and moves are the variables, tied by the dynamics as equality rows; hard state bounds are variable bounds."""
    plant, p, m, ds, q_bar = shared.plant, shared.p, shared.m, shared.ds, shared.q_bar
    nx, nu, nd = plant.n_states, plant.n_inputs, shared.g.shape[1]
    theta, bounded = shared.theta, shared.bounded
    dxs = np.diag(np.tile(shared.x_scale, p))
    hessian_x = dxs @ q_bar @ dxs
    hessian_u = ds @ (shared.r_bar + shared.rate_cost) @ ds
    f_x = theta.map(p * nx, dr=-dxs @ q_bar @ shared.target_x, dd=-dxs @ q_bar @ shared.target_xd)
    f_u = theta.map(
        m * nu,
        du=-ds @ shared.difference.T @ shared.rate_block @ shared.first,
        dr=-ds @ shared.r_bar @ shared.target_u,
        dd=-ds @ shared.r_bar @ shared.target_ud,
    )
    # x_i - Ad x_{i-1} - Bd u_{i-1} = G d (i >= 2);  x_1 - Bd u_0 = Ad dx0 + G d.
    dynamics_x = (np.eye(p * nx) - np.kron(np.eye(p, k=-1), plant.ad)) @ dxs
    dynamics_u = -_block_diag(plant.bd, p) @ np.kron(hold_pattern(p, m), np.eye(nu)) @ ds
    rhs = np.zeros((p * nx, theta.size))
    rhs[:nx, :nx] = plant.ad
    if nd:
        rhs[:, theta.size - nd :] = np.tile(shared.g, (p, 1))
    x_lower, x_upper = np.full(p * nx, -np.inf), np.full(p * nx, np.inf)
    if bounded.size and not shared.soft:
        span = shared.x_scale[bounded]
        for i in range(p):
            x_lower[i * nx + bounded] = shared.lower_x / span
            x_upper[i * nx + bounded] = shared.upper_x / span
    select = shared.select
    return _Terms(
        n_decision=p * nx + m * nu,
        input_index=p * nx,
        hessian_blocks=[hessian_x, hessian_u],
        linear_maps=[f_x, f_u],
        equality_rows=[(np.hstack([dynamics_x, dynamics_u]), rhs, rhs)],
        var_lower=np.concatenate([x_lower, shared.u_lower]),
        var_upper=np.concatenate([x_upper, shared.u_upper]),
        bound_rows=np.hstack([dxs[select], np.zeros((select.size, m * nu))]),
        bound_offset=np.zeros((select.size, nx)),
        bound_disturbance=np.zeros((select.size, nd)),
    )


def _add_state_rows(rows: RowBuilder, shared: _Shared, terms: _Terms) -> None:
    """The state bounds as general rows on the predictions; soft, each relaxed by its state's slack (in its scale)."""
    count, n_decision = shared.select.size, terms.n_decision
    block = np.zeros((count, rows.n_variables))
    block[:, : terms.bound_rows.shape[1]] = terms.bound_rows
    low, high = np.tile(shared.lower_x, shared.p), np.tile(shared.upper_x, shared.p)
    offset_map = shared.theta.map(count, dx0=-terms.bound_offset, dd=-terms.bound_disturbance)
    if shared.soft:
        slack = np.kron(np.ones((shared.p, 1)), np.diag(shared.x_scale[shared.bounded]))
        upper_block, lower_block = block.copy(), block.copy()
        upper_block[:, n_decision:] = -slack
        lower_block[:, n_decision:] = slack
        rows.add(upper_block, np.full(count, -np.inf), np.zeros_like(offset_map), high, offset_map)
        rows.add(lower_block, low, offset_map, np.full(count, np.inf), np.zeros_like(offset_map))
    else:
        rows.add(block, low, offset_map, high, offset_map)
