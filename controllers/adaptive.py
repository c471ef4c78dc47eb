"""Adaptive MPC: the linear MPC re-linearized at the measured state every step."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import sparse

from controllers._base import env_core
from controllers.mpc import QP, MPCPolicy, _Design, hold_pattern, move_differences

__all__ = ["AdaptiveMPCPolicy"]


def _dc_gain(plant: Any) -> NDArray[np.float64]:
    """Steady-state gain from the inputs to the outputs, ``C (I - Ad)^-1 Bd + D`` (inf where singular)."""
    try:
        return plant.c @ np.linalg.solve(np.eye(plant.n_states) - plant.ad, plant.bd) + plant.d
    except np.linalg.LinAlgError:
        return np.full((plant.n_outputs, plant.n_inputs), np.inf)


class _Recondenser:
    """The condensed, hard-constrained MPC QP of a new ``(Ad, Bd)`` on the raw observation, built fast.

    Everything that does not depend on the model (holds, weights, rate rows,
    bounds' selection) is computed once; a new model costs about thirty
    small products instead of :func:`~controllers.mpc.build_qp`'s few hundred
    operations, and gives the same QP (checked against it in the tests).
    """

    def __init__(self, policy: MPCPolicy) -> None:
        plant, lim = policy.plant, policy.limits
        p, m, preview = policy.horizon, policy.control_horizon, policy.reference_preview
        nx, nu, ny = plant.n_states, plant.n_inputs, plant.n_outputs
        self.sizes = (p, m, preview, nx, nu, ny)
        self.u_scale = 0.5 * (lim.input_upper - lim.input_lower)
        self.u_lower, self.u_upper = lim.input_lower, lim.input_upper
        ds = np.diag(np.tile(self.u_scale, m))
        self.hold_u = np.kron(hold_pattern(p, m), np.eye(nu))
        self.hold_r = hold_pattern(p, preview)
        self.q_bar = np.kron(np.eye(p), policy.q)
        r_bar = np.kron(np.eye(m), policy.r)
        difference, first = move_differences(m, nu)
        rd = np.kron(np.eye(m), policy.r_delta)
        self.ds, self.ds_r_bar = ds, ds @ r_bar
        self.hessian_inputs = ds @ (r_bar + difference.T @ rd @ difference) @ ds
        self.f_u = -ds @ difference.T @ rd @ first
        rows = np.arange(p)[:, None] - np.arange(p)[None, :]
        self.toeplitz = np.where(rows >= 0, rows, p)  # block (i, j) = Ad^(i-j) Bd, zero above the diagonal
        self.bounded = np.flatnonzero(np.isfinite(lim.state_lower) | np.isfinite(lim.state_upper)) if policy.state_constraints == "hard" else np.array([], dtype=int)
        self.select = np.concatenate([i * nx + self.bounded for i in range(p)]) if self.bounded.size else np.array([], dtype=int)
        self.state_lower, self.state_upper = np.tile(lim.state_lower[self.bounded], p), np.tile(lim.state_upper[self.bounded], p)
        rated = np.flatnonzero(np.isfinite(lim.input_rate))
        rate_rows = np.concatenate([np.arange(j, m * nu, nu) for j in rated]) if rated.size else np.array([], dtype=int)
        self.rate_matrix = (difference @ ds)[rate_rows]
        self.rate_step = np.tile(lim.input_rate * plant.dt, m)[rate_rows]
        self.rate_first = first[rate_rows]  # the rows' dependence on u_prev
        self.selection = policy._selection
        self.state_part, self.input_part = self.selection[:nx], self.selection[nx : nx + nu]
        self.identity = np.eye(m * nu)
        self.n_observation = self.selection.shape[1]
        # Fixed sparsity: the structural nonzeros of the constraint matrix (from a model with no zero entries).
        rng = np.random.default_rng(0)
        dense = self._matrices(rng.uniform(0.1, 1.0, (nx, nx)), rng.uniform(0.1, 1.0, (nx, nu)))
        self._hessian_pattern = self._pattern(np.ones_like(dense[0]))
        self._constraint_pattern = self._pattern(dense[1] != 0)

    def _matrices(self, ad: NDArray[np.float64], bd: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """Dense Hessian and constraint matrix, and the predictions ``phi`` and weighted ``moves' Q`` behind them."""
        p, _, _, nx, nu, _ = self.sizes
        impulses = np.zeros((p + 1, nx, nu))
        powers = np.empty((p, nx, nx))
        impulse, power = bd, ad
        for k in range(p):
            impulses[k], powers[k] = impulse, power
            impulse, power = ad @ impulse, ad @ power
        gamma = impulses[self.toeplitz].transpose(0, 2, 1, 3).reshape(p * nx, p * nu)
        phi = powers.reshape(p * nx, nx)
        moves = gamma @ self.hold_u @ self.ds  # predicted states per normalized move
        weighted = moves.T @ self.q_bar
        hessian = weighted @ moves + self.hessian_inputs
        hessian = 0.5 * (hessian + hessian.T)
        matrix = np.vstack([self.identity, self.rate_matrix, moves[self.select]])
        return hessian, matrix, phi, weighted

    @staticmethod
    def _pattern(mask: NDArray[Any]) -> tuple[Any, ...]:
        """``(rows, columns, indices, indptr, shape)`` of a CSC sparsity."""
        pattern = sparse.csc_matrix(mask)
        columns = np.repeat(np.arange(pattern.shape[1]), np.diff(pattern.indptr))
        return pattern.indices, columns, pattern.indices, pattern.indptr, pattern.shape

    @staticmethod
    def _sparse(dense: NDArray[np.float64], pattern: tuple[Any, ...]) -> sparse.csc_matrix:
        """``dense`` on a fixed sparsity (its entries outside it are structurally zero)."""
        rows, columns, indices, indptr, shape = pattern
        return sparse.csc_matrix((dense[rows, columns], indices, indptr), shape=shape)

    def qp(self, plant: Any, theta_op: NDArray[np.float64]) -> QP:
        """The QP of ``plant`` on the raw observation; ``theta_op = [x_op, u_op, y_op ...]`` is its operating point."""
        p, m, preview, nx, nu, ny = self.sizes
        state_gain, input_gain = plant.steady_state_gains()
        hessian, matrix, phi, weighted = self._matrices(plant.ad, plant.bd)
        f_x = weighted @ phi
        # The targets of the held reference samples: kron(hold_r, gain), written as one broadcast product.
        target_x = (self.hold_r[:, None, :, None] * state_gain[None, :, None, :]).reshape(p * nx, preview * ny)
        target_u = (self.hold_r[:m, None, :, None] * input_gain[None, :, None, :]).reshape(m * nu, preview * ny)
        linear = np.hstack([f_x, self.f_u, -(weighted @ target_x + self.ds_r_bar @ target_u)])
        zeros = np.zeros((m * nu, self.n_observation))
        rate_map = self.rate_first @ self.input_part
        rate_shift = self.rate_first @ plant.u_op
        bound_map = -phi[self.select] @ self.state_part
        bound_shift = phi[self.select] @ plant.x_op - np.tile(plant.x_op[self.bounded], p)
        lower = [np.tile((self.u_lower - plant.u_op) / self.u_scale, m), -self.rate_step - rate_shift, self.state_lower + bound_shift]
        upper = [np.tile((self.u_upper - plant.u_op) / self.u_scale, m), self.rate_step - rate_shift, self.state_upper + bound_shift]
        maps = np.vstack([zeros, rate_map, bound_map])
        return QP(
            hessian=self._sparse(hessian, self._hessian_pattern),
            constraint_matrix=self._sparse(matrix, self._constraint_pattern),
            linear0=-linear @ theta_op,
            linear_map=linear @ self.selection,
            lower0=np.concatenate(lower),
            lower_map=maps,
            upper0=np.concatenate(upper),
            upper_map=maps,
            equality=np.zeros(matrix.shape[0], dtype=bool),
            input_index=0,
            n_moves=m,
        )


class AdaptiveMPCPolicy(MPCPolicy):
    """:class:`~controllers.mpc.MPCPolicy` on the local linearization at the current state and previous input.

    Every step the plant is linearized at ``(x_k, u_{k-1})`` (the drift of an
    off-equilibrium point goes into the local model's operating point, see
    :meth:`pam_envs.PAMNonlinearParams.linearize`), the QP is rebuilt for it
    with the same horizons, weights and bounds, so its size and sparsity stay
    those of the nominal QP, and OSQP's matrix values are updated in place
    (warm start kept; a workspace is set up again only if a structural zero
    appears, counted in ``resetups``). Its steady-state targets are then those
    of the local model, which agree with the plant's at every equilibrium:
    no steady-state error from the nonlinearity. On a linear plant every
    linearization is the same model and this is :class:`MPCPolicy`.

    A local model with no use for control is skipped and the last good one
    kept: a linearization that raises, or whose DC gain is below
    ``min_gain_ratio`` times the nominal's or of the other sign (a slack
    muscle has no force gain). The fallbacks (soft retry, shifted plan,
    saturated LQR on the nominal model) are :class:`MPCPolicy`'s.

    Parameters
    ----------
    plant, limits, observation_layout
        The nominal model, as :class:`MPCPolicy`.
    linearize : callable
        ``linearize(x, u) -> LinearPlant`` with the nominal plant's sizes, names and ``dt``
        (``env.unwrapped.linearize`` of ``PAMNonlinear-v0``).
    state_range : (array_like, array_like), optional
        Box the measured state is clipped into before linearizing (the
        model's range; measurement noise can leave it). None: no clipping.
    min_gain_ratio : float
        Smallest accepted local DC gain as a fraction of the nominal one.
    **options
        The rest of :class:`MPCPolicy`'s options, except ``offset_free``.
    """

    def __init__(
        self,
        plant: Any,
        limits: Any,
        observation_layout: Mapping[str, slice],
        *,
        linearize: Callable[[NDArray[np.float64], NDArray[np.float64]], Any],
        state_range: tuple[Any, Any] | None = None,
        min_gain_ratio: float = 0.2,
        **options: Any,
    ) -> None:
        if options.get("offset_free"):
            raise ValueError("AdaptiveMPCPolicy does not take `offset_free`: its local models already track without offset at equilibria")
        if "state" not in observation_layout:
            raise ValueError("AdaptiveMPCPolicy linearizes at the measured state: make the env with observe='state'")
        if not callable(linearize):
            raise TypeError(f"`linearize` must be a callable (x, u) -> LinearPlant, got {type(linearize).__name__}")
        if not (np.isfinite(min_gain_ratio) and 0 <= min_gain_ratio < 1):
            raise ValueError(f"`min_gain_ratio` must be in [0, 1), got {min_gain_ratio}")
        self._recondenser: _Recondenser | None = None  # MPCPolicy's init builds the nominal design the generic way
        super().__init__(plant, limits, observation_layout, **options)
        self._linearize = linearize
        self.state_range = None if state_range is None else tuple(np.asarray(v, dtype=np.float64) for v in state_range)
        self.min_gain_ratio = float(min_gain_ratio)
        self._nominal_gain = _dc_gain(plant)
        self._designs: list[_Design] = []
        fast = self.formulation == "condensed" and self.terminal_cost == "none" and self.state_constraints in ("hard", "none")
        self._recondenser = _Recondenser(self) if fast else None
        self.skipped = 0
        """Steps whose linearization was refused (the last good model was kept)."""

    @classmethod
    def from_env(cls, env: Any, **options: Any) -> AdaptiveMPCPolicy:
        """Build from an env that exposes ``linearize`` (``PAMNonlinear-v0``); options as :meth:`MPCPolicy.from_env`.

        The state is clipped into the end stops and the regulator's pressure range before linearizing.

        Raises
        ------
        TypeError
            If the env has no ``linearize`` and none is given.
        """
        core = env_core(env)
        if "linearize" not in options:
            if not hasattr(core, "linearize"):
                raise TypeError(f"adaptive MPC needs an env with a nonlinear model to linearize (PAMNonlinear-v0); {type(core).__name__} has no `linearize`")
            options["linearize"] = core.linearize
        if hasattr(core.params, "state_range"):
            options.setdefault("state_range", core.params.state_range)
        return super().from_env(env, **options)  # type: ignore[return-value]

    def _grow(self, n: int) -> None:
        while len(self._designs) < n:
            self._designs.append(self._nominal)
        super()._grow(n)

    def _reset(self, index: int) -> None:
        self._designs[index] = self._nominal
        super()._reset(index)

    def _design_for(self, index: int, observation: NDArray[np.float64]) -> _Design:
        x, u_prev, _ = self.split(observation)
        if self.state_range is not None:
            x = np.minimum(np.maximum(x, self.state_range[0]), self.state_range[1])
        try:
            plant = self._linearize(x, u_prev)
        except ValueError:
            plant = None
        if plant is not None:
            gain = _dc_gain(plant)
            ratio = gain / self._nominal_gain
            if not (np.all(np.isfinite(gain)) and np.all(ratio >= self.min_gain_ratio)):
                plant = None
        if plant is not None:
            try:
                design = self._design(plant)
            except (ValueError, np.linalg.LinAlgError):  # no steady state for the outputs: no use for tracking
                plant = None
        if plant is None:
            self.skipped += 1
            return self._designs[index]
        self._designs[index] = design
        return design

    def _design(self, plant: Any) -> _Design:
        if self._recondenser is None:  # the nominal design, or a variant the fast path does not cover
            return super()._design(plant)
        theta_op = np.concatenate([plant.x_op, plant.u_op, np.tile(plant.y_op, self.reference_preview)])
        qp = self._recondenser.qp(plant, theta_op)  # already on the raw observation
        return _Design(plant, self.q, qp, qp, -theta_op, self.to_action(plant.u_op))
