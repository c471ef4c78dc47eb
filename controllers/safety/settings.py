"""How a safety filter plans and solves: :class:`FilterSettings`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["FilterSettings", "Solver"]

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
