"""Separately excited DC motor: parameters, presets and ``DCMotor-v0``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from pam_envs.plant import Limits, LinearPlant, Tuning, Weights, check_interval, check_positive
from pam_envs.simulation import LinearSimulator
from pam_envs.tracking import TrackingEnv, resolve_params

__all__ = ["PRESETS", "DCMotorEnv", "DCMotorParams"]


@dataclass(frozen=True)
class DCMotorParams:
    """Physical parameters and limits of a separately excited DC motor (report eq. 1.9).

    The defaults are the report's: a ~400 V, 64 A, 22 kW industrial machine
    whose back EMF at the rated 91 rad/s is 355 V.

    Parameters
    ----------
    resistance : float
        Armature resistance R_a [ohm].
    inductance : float
        Armature inductance L_a [H].
    machine_constant : float
        Machine (back-EMF and torque) constant c [V s = N m / A].
    inertia : float
        Rotor and load inertia J [kg m^2].
    friction : float
        Viscous friction coefficient b [N m s].
    dt : float
        Control sample time [s].
    duration : float
        Default episode length [s].
    voltage_limit : float
        Actuator range ``|u| <= voltage_limit`` [V] (hard: the converter saturates).
    current_limit : float
        Monitored bound ``|i| <= current_limit`` [A] (1.5 x rated by default).
    speed_limit : float
        Monitored bound ``|omega| <= speed_limit`` [rad/s].
    voltage_rate_limit : float or None
        Monitored bound on ``|du/dt|`` [V/s]; None for none.
    reference_range : (float, float)
        Span of the speed references [rad/s]: plus and minus the rated speed.
    reference_max_rate : float
        Largest acceleration a smooth reference asks for [rad/s^2]; at rated
        speed the 400 V converter leaves about 64 A, i.e. 125 rad/s^2.
    disturbance_range : (float, float)
        Span of random load torques T_L [N m].
    tuning : Tuning
        The controllers' defaults: diagonal Q (current, speed) and R (voltage)
        of LQR and MPC; the MPC's horizons are its own (p 10, m 3). Default
        preset: a 1 rad/s speed error costs as much as 96 A of current or
        126 V of voltage (Bryson's rule with a 1 rad/s speed tolerance and R
        raised tenfold), tuned so that MPC (p 10, m 3) tracks random and sine
        references to about 0.5 % of the range while holding 96 A. Offset-free
        controllers assume a load torque (``disturbance_model="load"``): it is
        what a drive meets, and it enters the speed equation through E, so the
        estimated current stays the measured one and the current bound holds
        (an output-disturbance model misreads a load as a speed offset and
        plans against a wrong current). Report preset: the report's
        Q = diag(10, 1e4), R = 1.
    """

    # The report's machine (eq. 1.9): a 400 V, 64 A, 22 kW industrial motor; 355 V back EMF at 91 rad/s.
    resistance: float = 0.705
    inductance: float = 9.05e-3
    machine_constant: float = 3.9
    inertia: float = 2.0
    friction: float = 0.0963
    dt: float = 1e-3
    duration: float = 2.0
    voltage_limit: float = 400.0
    # 1.5 x rated current: what a converter's current limit would allow for short transients.
    current_limit: float = 96.0
    speed_limit: float = 100.0
    voltage_rate_limit: float | None = None
    reference_range: tuple[float, float] = (-91.0, 91.0)
    # At rated speed the 400 V converter leaves about 64 A of headroom: ~125 rad/s^2, so 100 is reachable.
    reference_max_rate: float = 100.0
    disturbance_range: tuple[float, float] = (-200.0, 200.0)
    tuning: Tuning = Tuning(
        lqr=Weights(state=(1 / 96**2, 1.0), input=(1 / 126.5**2,)),
        mpc=Weights(state=(1 / 96**2, 1.0), input=(1 / 126.5**2,)),
        disturbance_model="load",
    )

    uncertain_fields: ClassVar[tuple[str, ...]] = ("resistance", "inductance", "machine_constant", "inertia", "friction")

    def __post_init__(self) -> None:
        check_positive(
            self, *self.uncertain_fields, "dt", "duration", "voltage_limit", "current_limit", "speed_limit", "reference_max_rate"
        )
        if self.voltage_rate_limit is not None:
            check_positive(self, "voltage_rate_limit")
        check_interval(self, "reference_range", "disturbance_range")

    @classmethod
    def report(cls) -> DCMotorParams:
        """The report's setup: dt 4 ms, 0.2 s episodes, constraints off (|u|, |i|, |omega| <= 1e4).

        Returns
        -------
        DCMotorParams
            The ``"report"`` preset, with the report's Q = diag(10, 1e4) and R = 1 for LQR and MPC.
        """
        # The report's Q = diag(10, 1e4), R = 1, for both controllers.
        weights = Weights(state=(10.0, 1e4), input=(1.0,))
        return cls(
            dt=4e-3,
            duration=0.2,
            voltage_limit=1e4,
            current_limit=1e4,
            speed_limit=1e4,
            reference_max_rate=1e4,
            tuning=Tuning(lqr=weights, mpc=weights),
        )

    def plant(self) -> LinearPlant:
        """The state-space model.

        Returns
        -------
        LinearPlant
            States (current, speed), input voltage, output speed, disturbance the load torque; operating point rest.
        """
        r, ind, c, j, b = self.resistance, self.inductance, self.machine_constant, self.inertia, self.friction
        return LinearPlant(
            a=np.array([[-r / ind, -c / ind], [c / j, -b / j]]),
            b=np.array([[1 / ind], [0.0]]),
            c=np.array([[0.0, 1.0]]),
            d=np.array([[0.0]]),
            e=np.array([[0.0], [-1 / j]]),
            dt=self.dt,
            state_names=("current", "speed"),
            state_units=("A", "rad/s"),
            input_names=("voltage",),
            input_units=("V",),
            output_names=("speed",),
            output_units=("rad/s",),
            disturbance_names=("load_torque",),
            disturbance_units=("N m",),
        )

    def limits(self) -> Limits:
        """Default limits.

        Returns
        -------
        Limits
            The converter's voltage range, the current and speed bounds, and the voltage-rate bound if set.
        """
        rate = np.inf if self.voltage_rate_limit is None else self.voltage_rate_limit
        return Limits(
            input_names=("voltage",),
            input_lower=np.array([-self.voltage_limit]),
            input_upper=np.array([self.voltage_limit]),
            state_names=("current", "speed"),
            state_lower=np.array([-self.current_limit, -self.speed_limit]),
            state_upper=np.array([self.current_limit, self.speed_limit]),
            input_rate=np.array([rate]),
        )

    def simulator(self) -> LinearSimulator:
        """The true plant's simulator: the model itself, exactly discretized.

        Returns
        -------
        LinearSimulator
        """
        return LinearSimulator(self.plant())


PRESETS: dict[str, DCMotorParams] = {"default": DCMotorParams(), "report": DCMotorParams.report()}
"""Named parameter sets for ``DCMotor-v0``'s ``params=`` option."""


class DCMotorEnv(TrackingEnv):
    """Speed tracking on a separately excited DC motor (``DCMotor-v0``).

    ``di/dt = (u - R i - c omega) / L``, ``J domega/dt = c i - b omega - T_L``,
    sampled with an exact zero-order hold. The operating point is rest (zero).

    ## Action Space

    | index | action | unit | maps onto |
    |---|---|---|---|
    | 0 | converter duty cycle in [-1, 1] | - | armature voltage in [-400, 400] V |

    ## Observation Space

    | index | observation | unit | default bounds |
    |---|---|---|---|
    | 0 | armature current i | A | reachable span x 2 |
    | 1 | speed omega | rad/s | reachable span x 2 |
    | 2 | previous applied voltage | V | [-400, 400] |
    | 3 ... 2+P | speed reference r_{k+1..k+P} | rad/s | output bounds |

    ## Rewards

    As :class:`~pam_envs.tracking.TrackingEnv`: ``-(e^2 + 0.01 du^2 + sum v)``
    with the speed error normalized by the 182 rad/s reference span.

    ## Starting State

    Rest (0 A, 0 rad/s) with 0 V applied, or ``reset(options={"x0": [i, omega]})``.

    ## Episode End

    Truncated after ``duration`` (2 s = 2000 steps by default, 0.2 s = 50
    steps under ``"report"``).

    ## Arguments

    ``params``: a :class:`DCMotorParams` or a preset name (``"default"``,
    ``"report"``); the rest as :class:`~pam_envs.tracking.TrackingEnv`. The
    constraints monitored are ``"current"``, ``"speed"`` and, when a rate
    bound is set, ``"voltage_rate"``; the disturbance is a load torque [N m].

    ## Version History

    - v0: initial version (the report's preset was named ``"seed"`` before 0.2.0).
    """

    def __init__(self, params: DCMotorParams | str = "default", **kwargs: Any) -> None:
        super().__init__(resolve_params(params, DCMotorParams, PRESETS), **kwargs)
