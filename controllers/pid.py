"""Discrete PID on the output error, with a filtered derivative on the measurement and anti-windup."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from controllers._base import LinearPolicy, SolveInfo, env_model

if TYPE_CHECKING:
    from controllers._base import EnvLike
    from pam_envs.plant import Limits, LinearPlant

__all__ = ["DERIVATIVE_FILTER", "PIDPolicy", "simc_gains"]

DERIVATIVE_FILTER = 10.0
"""Default ``N`` of the derivative filter: its time constant is ``Td / N``."""


def simc_gains(plant: LinearPlant) -> tuple[float, float, float]:
    """Default PID gains of a SISO plant by Skogestad's SIMC rules.

    The continuous-time poles give time constants ``T_i = 1 / |lambda_i|``
    (slowest first; a complex pair counts as two of ``1 / |lambda|``). By the
    half rule the third is split between ``T2`` and the effective delay, and
    the delay also gets the faster ones plus half a sample (zero-order hold).
    With ``tau_c = max(theta, T2)``:
    ``kp = T1 / (K (tau_c + theta))``, ``Ti = min(T1, 4 (tau_c + theta))``,
    ``Td = T2``, where ``K`` is the DC gain.

    Parameters
    ----------
    plant : LinearPlant
        A stable single-input single-output model.

    Returns
    -------
    kp, ki, kd : float
        Proportional [input unit per output unit], integral [per s] and derivative [times s] gains.

    Raises
    ------
    ValueError
        If the plant is not SISO or has a pole at the origin or in the right half plane.
    """
    if plant.n_inputs != 1 or plant.n_outputs != 1:
        raise ValueError(
            f"PID needs a single-input single-output plant, got {plant.n_inputs} inputs and {plant.n_outputs} outputs"
        )
    poles = np.linalg.eigvals(plant.a)
    if np.any(poles.real >= 0):
        raise ValueError(f"SIMC default gains need a stable plant; its poles are {poles.tolist()}; give kp, ki, kd")
    constants = sorted((1.0 / abs(p) for p in poles), reverse=True)
    gain = float((plant.d - plant.c @ np.linalg.solve(plant.a, plant.b))[0, 0])
    slow = constants[0]
    second = constants[1] if len(constants) > 1 else 0.0
    # Half a sample: the zero-order hold's delay.
    delay = 0.5 * plant.dt
    if len(constants) > 2:
        second += 0.5 * constants[2]
        delay += 0.5 * constants[2] + sum(constants[3:])
    # SIMC's tau_c = theta for fast control, not below the second time constant (it is not cancelled).
    closed_loop = max(delay, second)
    kp = slow / (gain * (closed_loop + delay))
    integral_time = min(slow, 4.0 * (closed_loop + delay))
    return kp, kp / integral_time, kp * second


class PIDPolicy(LinearPolicy):
    """Output-error PID with SB3's ``predict``.

    ``u = u_op + kp e + I + D`` with ``e = r_{k+1} - y_k``, the derivative
    on the measurement through a first-order filter (time constant
    ``kd / (kp N)``), clipped to the actuator range and, when the limits
    have one, to the input-rate bound. The integrator is back-calculated
    from the clipped input (tracking time ``sqrt(Ti Td)``, or ``Ti`` without
    derivative), so it does not wind up while the actuator saturates.

    Parameters
    ----------
    plant : LinearPlant
        The nominal model (single-input single-output).
    limits : Limits
        The env's limits: the actuator range and the rate bound it respects.
    observation_layout : mapping of str to slice
        The env's observation layout (an outputs-only one gets a state observer).
    kp, ki, kd : float, optional
        Gains [input unit per output unit, per second, times second]; all
        three default to :func:`simc_gains` when none is given.
    derivative_filter : float
        ``N``: the derivative's filter time constant is ``Td / N``.

    Raises
    ------
    ValueError
        For a plant that is not SISO, non-finite gains, ``kp = 0`` with another gain set, or a non-positive filter.
    """

    needs_state = False
    """PID reads the output: an outputs-only observation needs no state estimate."""

    def __init__(
        self,
        plant: LinearPlant,
        limits: Limits,
        observation_layout: Mapping[str, slice],
        *,
        kp: float | None = None,
        ki: float | None = None,
        kd: float | None = None,
        derivative_filter: float = DERIVATIVE_FILTER,
    ) -> None:
        # PID needs just y: from the state it is C x + D u, an outputs-only observation holds it.
        super().__init__(plant, limits, observation_layout)
        self._outputs_only = "state" not in observation_layout
        if plant.n_inputs != 1 or plant.n_outputs != 1:
            raise ValueError(
                f"PIDPolicy needs a single-input single-output plant, got {plant.n_inputs} inputs and {plant.n_outputs} outputs"
            )
        if kp is None and ki is None and kd is None:
            kp, ki, kd = simc_gains(plant)
        kp, ki, kd = (0.0 if v is None else v for v in (kp, ki, kd))
        for name, value in [("kp", kp), ("ki", ki), ("kd", kd)]:
            if not math.isfinite(value):
                raise ValueError(f"`{name}` must be finite, got {value}")
        if kp == 0.0 and (ki != 0.0 or kd != 0.0):
            raise ValueError("`kp` must be nonzero when `ki` or `kd` is: the tracking and filter times are relative to it")
        if not (math.isfinite(derivative_filter) and derivative_filter > 0):
            raise ValueError(f"`derivative_filter` must be a positive number, got {derivative_filter}")
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self.derivative_filter = float(derivative_filter)
        dt = plant.dt
        integral_time = kp / ki if ki else math.inf
        derivative_time = kd / kp if kp else 0.0
        self._filter = derivative_time / derivative_filter
        # Astrom's rule of thumb for back-calculation: between Td and Ti.
        self._tracking_time = math.sqrt(integral_time * derivative_time) if derivative_time and ki else integral_time
        self._output_row = np.concatenate([plant.c[0], plant.d[0]])
        self._output_offset = float(plant.y_op[0] - plant.c[0] @ plant.x_op - plant.d[0] @ plant.u_op)
        self._u_op = float(plant.u_op[0])
        self._rate_step = float(limits.input_rate[0] * dt)
        self._dt = dt
        self._memory: dict[int, dict[str, float]] = {}

    @classmethod
    def from_env(
        cls,
        env: EnvLike,
        *,
        kp: float | None = None,
        ki: float | None = None,
        kd: float | None = None,
        derivative_filter: float = DERIVATIVE_FILTER,
    ) -> PIDPolicy:
        """Build from an env's nominal model.

        Parameters
        ----------
        env : gymnasium.Env
            A pam_envs env with one input and one output.
        kp, ki, kd : float, optional
            Gains; SIMC on the env's model when none is given.
        derivative_filter : float
            ``N`` of the derivative filter.

        Returns
        -------
        PIDPolicy
        """
        plant, limits, layout, _ = env_model(env)
        return cls(plant, limits, layout, kp=kp, ki=ki, kd=kd, derivative_filter=derivative_filter)

    def reset_memory(self, index: int) -> None:
        """Forget env ``index``'s integrator and derivative filter.

        Parameters
        ----------
        index : int
            The env's position in the batch.
        """
        self._memory.pop(index, None)

    def act(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], SolveInfo]:
        """One PID step (see :meth:`LinearPolicy.act`).

        Parameters
        ----------
        index : int
            The env's position in the batch.
        observation : ndarray

        Returns
        -------
        action : ndarray, shape (1,)
        info : SolveInfo
        """
        start = time.perf_counter()
        x, u_prev, reference = self.split(observation)
        previous = float(u_prev[0])
        y = float(x[0]) if self._outputs_only else float(self._output_row @ np.concatenate([x, u_prev])) + self._output_offset
        error = float(reference[0, 0]) - y
        memory = self._memory.get(index)
        if memory is None:
            memory = self._memory[index] = {"integral": 0.0, "derivative": 0.0, "measurement": y}
        dt = self._dt
        if self.kd:
            # Backward Euler of D(s) = -kd s / (Tf s + 1) on the measurement.
            memory["derivative"] = (self._filter * memory["derivative"] - self.kd * (y - memory["measurement"])) / (
                self._filter + dt
            )
        memory["measurement"] = y
        requested = self._u_op + self.kp * error + memory["integral"] + memory["derivative"]
        u = min(max(requested, float(self._u_low[0])), float(self._u_high[0]))
        if math.isfinite(self._rate_step):
            # The rate bound, as the actuator would impose it: the integrator then unwinds against the rate-limited input.
            u = min(max(u, previous - self._rate_step), previous + self._rate_step)
        if self.ki:
            memory["integral"] += self.ki * dt * error + (dt / self._tracking_time) * (u - requested)
        action = self.to_action(np.array([u]))
        return action, {"solve_time": time.perf_counter() - start, "status": "closed_form", "iterations": 0, "fallback": None}
