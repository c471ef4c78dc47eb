"""The safety filter's QP in normalized moves (:func:`build_filter_qp`), and the bounds it keeps under a load step."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers.mpc.qp import (
    QP,
    RowBuilder,
    ThetaLayout,
    disturbance_predictions,
    move_differences,
    prediction_matrices,
    rate_bounds,
)
from controllers.safety.settings import FilterSettings
from controllers.safety.terminal import held_input_rows, held_input_set
from controllers.weights import weight_matrix

if TYPE_CHECKING:
    from pam_envs.plant import Limits, LinearPlant

__all__ = ["build_filter_qp", "env_disturbance_step", "tightened"]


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
    return limits.moved_in(np.abs(plant.ed) @ step, f"a disturbance step of {step.tolist()} per sample")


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
    g = np.zeros((nx, 0)) if g is None else g
    nd = g.shape[1]
    theta = ThetaLayout(dx0=nx, du=nu, v_policy=nu, dd=nd, dc=n * nx if offsets else 0)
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
    linear_map = np.zeros((n_var, theta.size))
    linear_map[:moves, theta.slices["v_policy"]] = -2.0 * first.T @ weight
    linear0 = np.zeros(n_var)
    if soft:
        rho = 1e6
        hessian[moves, moves] = 2.0 * rho
        linear0[moves] = rho

    rows = RowBuilder(n_var)
    zero = np.zeros((n_var, theta.size))
    v_low = np.tile((limits.input_lower - plant.u_op) / half, n)
    v_high = np.tile((limits.input_upper - plant.u_op) / half, n)
    rows.add(
        np.eye(n_var),
        np.concatenate([v_low, np.zeros(n_slack)]),
        zero,
        np.concatenate([v_high, np.full(n_slack, np.inf)]),
        zero,
    )
    # Rate bounds on the moves, the first against the previous input.
    picks, step = rate_bounds(limits, plant.dt, n)
    if picks.size:
        difference, first_move = move_differences(n, nu)
        matrix = np.zeros((picks.size, n_var))
        matrix[:, :moves] = (difference @ ds)[picks]
        offset = theta.map(picks.size, du=first_move[picks])
        rows.add(matrix, -step, offset, step, offset)
    for matrix_v, bound, bound_map, scale in _state_and_terminal_rows(plant, limits, settings, g, theta, ds, terminal_steps):
        matrix = np.zeros((bound.size, n_var))
        matrix[:, :moves] = matrix_v
        if soft:
            matrix[:, moves] = -scale
        rows.add(matrix, np.full(bound.size, -np.inf), np.zeros_like(bound_map), bound, bound_map)
    return rows.qp(0.5 * (hessian + hessian.T), linear0, linear_map, 0, n)


_Rows = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
"""``(matrix on the moves, bound, bound's map on theta, scale)``: rows ``matrix v <= bound + map theta``, the scale for the soft slack."""


def _state_and_terminal_rows(
    plant: LinearPlant,
    limits: Limits,
    settings: FilterSettings,
    g: NDArray[np.float64],
    theta: ThetaLayout,
    ds: NDArray[np.float64],
    terminal_steps: int | None,
) -> list[_Rows]:
    """The state bounds on the predictions ``x_1..x_N`` and the terminal set on ``x_N`` (none without a bounded state)."""
    nx, nu, n = plant.n_states, plant.n_inputs, settings.horizon
    ad, bd = plant.ad, plant.bd
    nd, nc, moves = g.shape[1], theta.slices["dc"].stop - theta.slices["dc"].start, n * nu
    # Predicted states x_1..x_N (deviations): X = phi dx0 + gamma ds v + psi d.
    phi, gamma = prediction_matrices(ad, bd, n, n)
    psi = disturbance_predictions(phi, g, n) if nd else np.zeros((n * nx, 0))
    # The offsets move x_{i+1} as inputs through B = I would: the same Toeplitz blocks Ad^(i-j).
    omega = prediction_matrices(ad, np.eye(nx), n, n)[1] if nc else np.zeros((n * nx, 0))
    bounded = np.flatnonzero(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper))
    if not bounded.size:
        return []
    lower = (limits.state_lower - plant.x_op)[bounded]
    upper = (limits.state_upper - plant.x_op)[bounded]
    span = np.where(
        np.isfinite(upper - lower), upper - lower, np.maximum(np.abs(np.where(np.isfinite(lower), lower, upper)), 1.0)
    )
    general: list[_Rows] = []
    select = np.concatenate([i * nx + bounded for i in range(n)])
    state_v, state_x0, state_d, state_c = (gamma @ ds)[select], phi[select], psi[select], omega[select]
    low, high = np.tile(lower, n), np.tile(upper, n)
    for sign, bound in ((1.0, high), (-1.0, -low)):
        finite = np.isfinite(bound)
        general.append(
            (
                sign * state_v[finite],
                bound[finite],
                -sign * theta.map(int(finite.sum()), dx0=state_x0[finite], dd=state_d[finite], dc=state_c[finite]),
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
    last[:, -nu:] = ds[-nu:, -nu:]
    xs_v, xs_d = inverse @ bd @ last, inverse @ g
    xs_c = inverse @ np.eye(nc, k=nc - nx)[:nx] if nc else np.zeros((nx, 0))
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
    general.append((row_v, f_vector, -theta.map(f_vector.size, dx0=row_x0, dd=row_d, dc=row_c), np.maximum(scale, 1e-12)))
    return general
