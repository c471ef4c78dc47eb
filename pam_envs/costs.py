"""A step's reward, constraint violations and info, written once for the single env and the batched one.

:class:`StepCost` scores one step on Python floats (``TrackingEnv.step``)
or on rows of N envs (``TrackingVectorEnv.step``) with the same operations in
the same order (:mod:`pam_envs._arithmetic`), so every sub-env of the
batched env gets the single env's reward to the last bit; :func:`step_info`
names the info entries both return.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

from pam_envs._arithmetic import FLOATS, Arithmetic

__all__ = ["INFO_KEYS", "StepCost", "step_info"]

INFO_KEYS = ("state", "output", "reference", "input", "input_requested", "saturated", "violations", "disturbance", "time")
"""The entries of a step's info, in order (see ``TrackingEnv``'s docstring for their meaning)."""


class StepCost(NamedTuple):
    """The reward of a step and its constraint violations.

    ``reward = -(sum e^2 + rate_weight * sum du^2 + violation_weight * sum v_c)``
    with ``e = (y - r) / reference span``, ``du = (u - u_prev) / input span``
    and ``v_c`` each constraint's violation over its scale.

    Attributes
    ----------
    reference_scale : list of float
        Span of the references, per output.
    input_span : list of float
        Actuator range, per input.
    state_checks : list of (str, int, float, float, float)
        ``(name, state index, lower, upper, scale)`` per bounded state.
    rate_checks : list of (str, int, float)
        ``(name, input index, bound)`` per rate-bounded input [unit/s].
    dt : float
        Sample time [s].
    rate_weight, violation_weight : float
        The reward's weights.
    """

    reference_scale: Sequence[float]
    input_span: Sequence[float]
    state_checks: Sequence[tuple[str, int, float, float, float]]
    rate_checks: Sequence[tuple[str, int, float]]
    dt: float
    rate_weight: float
    violation_weight: float

    def score(
        self, x: Any, y: Any, r: Any, u: Any, u_prev: Any, arithmetic: Arithmetic = FLOATS
    ) -> tuple[Any, Any, dict[str, Any]]:
        """Score one step.

        Parameters
        ----------
        x, y, r, u, u_prev : sequences of float, or of arrays
            State and output after the step, the reference they are scored against, the applied
            (saturated) input and the one before. With :data:`~pam_envs._arithmetic.ARRAYS`, each
            entry is a row over the batch.
        arithmetic : Arithmetic
            Floats (default) or arrays.

        Returns
        -------
        reward : float or ndarray
        penalty : float or ndarray
            The sum of the normalized violations (positive when any constraint is violated).
        violations : dict of str to float or ndarray
            Each constraint's violation in its own unit (a rate in unit/s).
        """
        reference_scale, input_span, state_checks, rate_checks, dt, rate_weight, violation_weight = self
        tracking = input_rate = penalty = 0.0
        for yi, ri, scale in zip(y, r, reference_scale):
            e = (yi - ri) / scale
            tracking = tracking + e * e
        for ui, pi, scale in zip(u, u_prev, input_span):
            d = (ui - pi) / scale
            input_rate = input_rate + d * d
        violations = {}
        if state_checks:
            excess = arithmetic.excess
            for name, i, low, high, scale in state_checks:
                v = excess(x[i], low, high)
                violations[name] = v
                penalty = penalty + v / scale
        if rate_checks:
            positive = arithmetic.positive
            for name, j, bound in rate_checks:
                v = positive(abs(u[j] - u_prev[j]) / dt - bound)
                violations[name] = v
                penalty = penalty + v / bound
        reward = -(tracking + rate_weight * input_rate + violation_weight * penalty)
        return reward, penalty, violations


def step_info(
    state: Any,
    output: Any,
    reference: Any,
    applied: Any,
    requested: Any,
    saturated: Any,
    violations: dict[str, Any],
    disturbance: Any,
    time: Any,
) -> dict[str, Any]:
    """A step's info (the keys of :data:`INFO_KEYS`), for one env or as batched rows.

    Parameters
    ----------
    state, output, reference : array
        After the step: the state, the measured output and the reference it was scored against.
    applied, requested : array
        The input applied (saturated) and the one the action asked for.
    saturated : bool or array of bool
        Whether the action left [-1, 1].
    violations : dict
        :meth:`StepCost.score`'s.
    disturbance : array
        The disturbance that acted over the step.
    time : float or array
        Simulated time after the step [s].

    Returns
    -------
    dict
    """
    # A literal: building it from INFO_KEYS with zip cost 0.8 us a step.
    return {
        "state": state,
        "output": output,
        "reference": reference,
        "input": applied,
        "input_requested": requested,
        "saturated": saturated,
        "violations": violations,
        "disturbance": disturbance,
        "time": time,
    }
