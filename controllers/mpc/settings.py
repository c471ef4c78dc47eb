"""The MPC's tuning knobs as one frozen, validated value: :class:`MPCSettings`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers.weights import bryson_weights, weight_matrix

if TYPE_CHECKING:
    from pam_envs.plant import Limits, LinearPlant, Tuning

__all__ = ["Formulation", "MPCSettings", "Solver", "StateConstraints", "TerminalCost", "reward_matched", "settings_for"]

Formulation = Literal["condensed", "sparse"]
Solver = Literal["osqp", "daqp"]
StateConstraints = Literal["hard", "soft", "none"]
TerminalCost = Literal["none", "lqr"]


def _check_horizons(horizon: object, control_horizon: object) -> None:
    for name, value in [("horizon", horizon), ("control_horizon", control_horizon)]:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"`{name}` must be an integer >= 1, got {value!r}")
    if control_horizon > horizon:  # type: ignore[operator]
        raise ValueError(f"`control_horizon` must be <= `horizon` ({horizon}), got {control_horizon}")


@dataclass(frozen=True)
class MPCSettings:
    """How an MPC is tuned and solved (docs/design.md's formulation); every MPC here takes one.

    Parameters
    ----------
    horizon : int
        Prediction horizon p >= 1 (docs/design.md's default, the report's: 10).
    control_horizon : int
        Control horizon 1 <= m <= p; moves are held after m (default 3).
    q : array_like, optional
        State weight Q (matrix or diagonal); Bryson's rule from the limits if None.
    r : array_like, optional
        Input weight R; Bryson's rule if None.
    r_delta : array_like
        Input-rate weight R_delta (0 by default).
    terminal_cost : {"none", "lqr"}
        ``"lqr"`` puts the Riccati solution of (Ad, Bd, Q, R) on the last predicted state.
    state_constraints : {"hard", "soft", "none"}
        How the limits' state bounds enter the QP.
    soft_penalty : (float, float), optional
        ``(rho1, rho2)`` of the slack cost ``rho2 |eps|^2 + rho1 sum(eps)`` (slacks
        in units of each state's bound span); by default large enough that soft
        equals hard whenever hard is feasible (:meth:`penalty`).
    formulation : {"condensed", "sparse"}
        Inputs only, or states and inputs with the dynamics as equalities (for long horizons).
    solver : {"osqp", "daqp"}
        QP solver.
    solver_settings : mapping
        Passed to the solver (OSQP: ``eps_abs``, ``max_iter``, ...), over this project's defaults.
    strict : bool
        Raise ``MPCSolveError`` on a failed solve instead of falling back.
    backoff : float
        Tighten every finite state bound by ``backoff`` standard deviations of
        the offset-free estimator's steady-state error in that state (0, the
        default: the bounds as given). Needs an offset-free observer.
    disturbance_bound : float or sequence of float
        A bound ``|w_j| <= w_max_j`` on each unmeasured disturbance input of the
        model (``LinearPlant.e``'s columns, in their units; one number for all):
        every finite state bound is tightened by the one-step effect
        ``|E_d| w_max`` of such a disturbance, the first set of constraint-tightening
        robust MPC (Chisci, Rossiter and Zappa, Automatica 37(7), 2001). Whenever
        the tightened plan is feasible, the next state keeps the bounds whatever
        the disturbance does within its bound (the model's own error aside). 0,
        the default: no tightening.

    Raises
    ------
    ValueError
        For horizons that are not integers with ``1 <= m <= p``, a mode that is
        not one of its choices, a soft penalty that is not two positive numbers,
        or a negative or non-finite backoff or disturbance bound; each message names the field and the value.

    Notes
    -----
    A preset's :class:`~pam_envs.plant.Tuning` (weights, horizons) fills the
    fields it states through :meth:`from_tuning`; ``MPCPolicy.from_env``
    starts from it, so the defaults above apply where the preset is silent.
    """

    horizon: int = 10
    control_horizon: int = 3
    q: ArrayLike | None = None
    r: ArrayLike | None = None
    r_delta: ArrayLike = 0.0
    terminal_cost: TerminalCost = "none"
    state_constraints: StateConstraints = "hard"
    soft_penalty: tuple[float, float] | None = None
    formulation: Formulation = "condensed"
    solver: Solver = "daqp"
    solver_settings: Mapping[str, Any] = field(default_factory=dict)
    strict: bool = False
    backoff: float = 0.0
    disturbance_bound: float | tuple[float, ...] = 0.0

    def __post_init__(self) -> None:
        _check_horizons(self.horizon, self.control_horizon)
        for name, kind in [
            ("terminal_cost", TerminalCost),
            ("state_constraints", StateConstraints),
            ("formulation", Formulation),
            ("solver", Solver),
        ]:
            options = list(get_args(kind))
            if getattr(self, name) not in options:
                raise ValueError(f"`{name}` must be one of {options}, got {getattr(self, name)!r}")
        penalty = self.soft_penalty
        if penalty is not None and not (len(penalty) == 2 and all(np.isfinite(v) and v > 0 for v in penalty)):
            raise ValueError(f"`soft_penalty` must be two positive numbers (rho1, rho2), got {penalty!r}")
        if not isinstance(self.solver_settings, Mapping):
            raise ValueError(
                f"`solver_settings` must be a mapping of solver option names to values, got {self.solver_settings!r}"
            )
        # A private copy: a caller's dict changed later does not change these settings.
        object.__setattr__(self, "solver_settings", dict(self.solver_settings))
        object.__setattr__(self, "strict", bool(self.strict))
        if (
            isinstance(self.backoff, bool)
            or not isinstance(self.backoff, (int, float, np.floating, np.integer))
            or not (np.isfinite(self.backoff) and self.backoff >= 0)
        ):
            raise ValueError(f"`backoff` must be a finite number of standard deviations >= 0, got {self.backoff!r}")
        object.__setattr__(self, "backoff", float(self.backoff))
        bound = self.disturbance_bound
        values = np.atleast_1d(np.asarray(bound, dtype=object))
        if (
            values.ndim != 1
            or values.size == 0
            or not all(
                isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) and np.isfinite(v) and v >= 0
                for v in values
            )
        ):
            raise ValueError(
                f"`disturbance_bound` must be a finite number >= 0 per disturbance input (or one for all), got {bound!r}"
            )
        object.__setattr__(
            self, "disturbance_bound", float(values[0]) if np.ndim(bound) == 0 else tuple(float(v) for v in values)
        )

    @classmethod
    def from_tuning(cls, tuning: Tuning | None, *, weights: bool = True) -> MPCSettings:
        """The settings a preset suggests: its MPC weights and horizons, the defaults elsewhere.

        Parameters
        ----------
        tuning : Tuning or None
            A params' ``tuning`` (None: all defaults).
        weights : bool
            Take the preset's Q and R too (an MPC on another model, such as Koopman MPC's, takes only the horizons).

        Returns
        -------
        MPCSettings
        """
        if tuning is None:
            return cls()
        values: dict[str, Any] = {"horizon": tuning.horizon, "control_horizon": tuning.control_horizon}
        if weights and tuning.mpc is not None:
            values.update(q=tuning.mpc.state, r=tuning.mpc.input)
            if tuning.mpc.input_rate is not None:
                values["r_delta"] = tuning.mpc.input_rate
        return cls(**{name: value for name, value in values.items() if value is not None})

    def weights(self, plant: LinearPlant, limits: Limits) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The checked weight matrices.

        Parameters
        ----------
        plant : LinearPlant
        limits : Limits
            For Bryson's rule where ``q`` or ``r`` is None.

        Returns
        -------
        q : ndarray, shape (nx, nx)
        r : ndarray, shape (nu, nu)
        r_delta : ndarray, shape (nu, nu)

        Raises
        ------
        ValueError
            As :func:`~controllers.weights.weight_matrix`, naming ``q``, ``r`` or ``r_delta``.
        """
        default_q, default_r = bryson_weights(plant, limits)
        q = weight_matrix(default_q if self.q is None else self.q, "q", plant.n_states, positive_definite=False)
        r_delta = weight_matrix(self.r_delta, "r_delta", plant.n_inputs, positive_definite=False)
        # R may be zero where every move is weighed (the reward-matched MPC): the QP's Hessian stays positive definite.
        moves_weighed = bool(np.all(np.linalg.eigvalsh(0.5 * (r_delta + r_delta.T)) > 0.0))
        r = weight_matrix(default_r if self.r is None else self.r, "r", plant.n_inputs, positive_definite=not moves_weighed)
        return q, r, r_delta

    def penalty(self, q: NDArray[np.float64], r: NDArray[np.float64], limits: Limits) -> tuple[float, float]:
        """The soft constraints' ``(rho1, rho2)``: the given ones, or the exact-penalty default.

        The default is ``rho1 = 10 c`` and ``rho2 = c / 1000``, with ``c`` the
        cost of every bounded state off by its whole span and every input by
        half its range over the horizon: the scale against which a slack must
        be expensive. Measured multipliers of the hard QP's state rows (DAQP,
        random states) stay 100-1000 times below that ``rho1`` on both presets.

        Parameters
        ----------
        q, r : ndarray
            The weight matrices.
        limits : Limits

        Returns
        -------
        (float, float)
        """
        if self.soft_penalty is not None:
            return float(self.soft_penalty[0]), float(self.soft_penalty[1])
        bounded = np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper)
        span = np.where(np.isfinite(limits.state_upper - limits.state_lower), limits.state_upper - limits.state_lower, 1.0)
        scale = self.horizon * float(np.sum(np.diag(q)[bounded] * span[bounded] ** 2))
        scale += self.control_horizon * float(np.sum(np.diag(r) * (0.5 * (limits.input_upper - limits.input_lower)) ** 2))
        return float(10.0 * scale), float(1e-3 * scale)


def reward_matched(env: Any, **overrides: Any) -> MPCSettings:
    """MPC settings whose stage cost is the env's reward (its constraint terms aside), on the reward's normalization.

    The env's reward is ``-(sum ((y - r) / s)^2 + rate_weight * sum ((u - u_prev) / span)^2 + violations)``; an
    MPC tracking steady-state targets (``C xs + D us = r``) costs ``(x - xs)' Q (x - xs) + (u - us)' R (u - us) +
    du' R_delta du`` a step. With ``Q = C' diag(1 / s^2) C``, ``R = 0`` and ``R_delta = rate_weight *
    diag(1 / span^2)`` the two are the same function (for a plant without feedthrough, ``D = 0``), and the env's
    bounds stay the MPC's hard constraints.

    Parameters
    ----------
    env : gymnasium.Env
        A pam_envs env (its ``step_cost`` and nominal plant).
    **overrides
        Other :class:`MPCSettings` fields (``horizon=30``, ...).

    Returns
    -------
    MPCSettings

    Raises
    ------
    ValueError
        For a plant with feedthrough (``D != 0``: its output error would need a cross term), or a reward without
        a move weight (``rate_weight = 0``: nothing would weigh the inputs).
    """
    base = env.unwrapped
    plant, cost = base.plant, base.step_cost
    if np.any(plant.d != 0.0):
        raise ValueError("the reward-matched MPC needs a plant without feedthrough (D = 0); this plant's D is not zero")
    if cost.rate_weight <= 0.0:
        raise ValueError(
            f"the reward-matched MPC needs a move weight in the reward; this env's rate_weight is {cost.rate_weight}"
        )
    scale = np.asarray(cost.reference_scale, dtype=np.float64)
    span = np.asarray(cost.input_span, dtype=np.float64)
    q = plant.c.T @ np.diag(1.0 / scale**2) @ plant.c
    fields = {"q": q, "r": np.zeros((plant.n_inputs, plant.n_inputs)), "r_delta": cost.rate_weight * np.diag(1.0 / span**2)}
    # The preset's horizons (its weights give way to the reward's).
    return settings_for(getattr(base, "params", None), None, {**fields, **overrides}, weights=False)


def settings_for(
    params: object, settings: MPCSettings | None = None, overrides: Mapping[str, Any] | None = None, *, weights: bool = True
) -> MPCSettings:
    """The settings an MPC's ``from_env`` builds: the given ones, or the preset's, with some fields replaced.

    Parameters
    ----------
    params : object
        The env's params (its ``tuning`` is read when ``settings`` is None).
    settings : MPCSettings, optional
        Settings to start from instead of the preset's.
    overrides : mapping, optional
        :class:`MPCSettings` fields to replace.
    weights : bool
        Take the preset's Q and R (see :meth:`MPCSettings.from_tuning`).

    Returns
    -------
    MPCSettings

    Raises
    ------
    TypeError
        For an override that is not an :class:`MPCSettings` field.
    ValueError
        For an invalid value.
    """
    base = MPCSettings.from_tuning(getattr(params, "tuning", None), weights=weights) if settings is None else settings
    return replace(base, **overrides) if overrides else base
