"""Linear pneumatic artificial muscle (report eq. 4.2): parameters, presets and ``PAM-v0``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import ArrayLike

from pam_envs.plant import Limits, LinearPlant, Tuning, Weights, check_interval, check_positive
from pam_envs.simulation import LinearSimulator
from pam_envs.tracking import TrackingEnv, resolve_params

__all__ = ["PRESETS", "MuscleBounds", "PAMEnv", "PAMParams", "muscle_limits", "muscle_plant"]


@dataclass(frozen=True)
class PAMParams:
    """A pneumatic muscle on a mass-spring-damper load, driven through a pressure regulator.

    ``x1' = x2``, ``x2' = -(k/m) x1 - (b/m) x2 + (gA/m) x3``,
    ``x3' = -(1/tau) x3 + (K/tau) u``, in deviations from the operating point.
    The defaults linearize a FESTO DMSP-20-300 driving an elbow orthosis
    (0.10 kg m^2 on a 50 mm pulley) at 3 bar: x3 is the muscle pressure [bar]
    and u the setpoint voltage of a proportional pressure regulator. The DC
    gain ``gA K / k`` is 6.74 mm/V.

    Parameters
    ----------
    mass : float
        Load mass m reflected to the muscle [kg].
    stiffness : float
        Stiffness k (muscle plus return spring, linearized) [N/m].
    damping : float
        Viscous damping b [N s/m].
    force_gain : float
        Force per unit pressure gA (the report's gamma times A) [N/bar].
    time_constant : float
        Pressure regulator time constant tau [s].
    regulator_gain : float
        Regulator gain K [bar/V].
    operating_contraction : float
        Contraction at the operating point [m].
    operating_voltage : float
        Input at the operating point [V]; the operating pressure is ``K u_op``.
    dt, duration : float
        Control sample time and default episode length [s].
    contraction_bounds, velocity_bounds, pressure_bounds : (float, float) or None
        Monitored state bounds [m], [m/s], [bar]; None for none.
    voltage_bounds : (float, float)
        Actuator range of the regulator setpoint [V] (hard).
    voltage_rate_limit : float or None
        Monitored bound on ``|du/dt|`` [V/s]; None for none.
    reference_range : (float, float)
        Span of the contraction references [m].
    reference_max_rate : float
        Largest contraction speed a smooth reference asks for [m/s].
    disturbance_range : (float, float)
        Span of random external forces on the load [N] (positive opposes contraction).
    tuning : Tuning
        The controllers' defaults: diagonal Q (contraction, velocity,
        pressure) and R (voltage) of LQR and MPC, and the MPC's horizons.
        Default preset: a 1 mm contraction error costs as much as 3 bar of
        pressure or 5 V of input (velocity free), tuned so that MPC (p 10,
        m 3, its own defaults) tracks random references to about 1.2 % of the
        range. MPC also weighs the valve's moves, R_delta = 0.1 / V^2: a
        proportional regulator should not be slammed across its range from
        one 10 ms sample to the next. The weight is the largest that keeps
        MPC's EMG tracking within 20 % of the unweighted NRMSE on seeds
        100-104, which no evaluation uses (``experiments/tune_input_rate.py``): it
        cuts the mean |du/dt| there from 56 to 42 V/s, NRMSE 3.4 -> 4.0 %.
        Offset-free controllers assume an external force on the load
        (``disturbance_model="load"``): a patient's limb pushing back, and the
        error of a stiffness or force law, act on the load as a force.
        Report preset: the report's MPC Q = diag(8000, 10, 100),
        R = 1e-9, p 35, m 6, and LQR Q = diag(1e4, 10, 100), R = 1.
    """

    # A FESTO DMSP-20-300 on an elbow orthosis (0.10 kg m^2 on a 50 mm pulley), linearized at 3 bar.
    mass: float = 40.0
    # Muscle stiffness 14461 N/m at 3 bar plus the 2000 N/m return spring.
    stiffness: float = 16461.0
    damping: float = 1150.0
    # dF/dP of the muscle at the 35.1 mm equilibrium of 3 bar.
    force_gain: float = 184.8
    time_constant: float = 0.08
    regulator_gain: float = 0.6
    operating_contraction: float = 0.0351
    operating_voltage: float = 5.0
    dt: float = 0.01
    duration: float = 10.0
    # 60 mm: 20 % of the 300 mm rest length, the bound docs/design.md sets for this muscle.
    contraction_bounds: tuple[float, float] | None = (0.0, 0.060)
    velocity_bounds: tuple[float, float] | None = None
    pressure_bounds: tuple[float, float] | None = (0.0, 6.0)
    voltage_bounds: tuple[float, float] = (0.0, 10.0)
    voltage_rate_limit: float | None = None
    reference_range: tuple[float, float] = (0.005, 0.055)
    reference_max_rate: float = 0.1
    disturbance_range: tuple[float, float] = (-50.0, 50.0)
    tuning: Tuning = Tuning(
        lqr=Weights(state=(1e6, 0.0, 1 / 3**2), input=(1 / 5**2,)),
        mpc=Weights(state=(1e6, 0.0, 1 / 3**2), input=(1 / 5**2,), input_rate=(0.1,)),
        disturbance_model="load",
    )

    uncertain_fields: ClassVar[tuple[str, ...]] = (
        "mass",
        "stiffness",
        "damping",
        "force_gain",
        "time_constant",
        "regulator_gain",
    )

    def __post_init__(self) -> None:
        check_positive(self, *self.uncertain_fields, "dt", "duration", "reference_max_rate")
        if self.voltage_rate_limit is not None:
            check_positive(self, "voltage_rate_limit")
        check_interval(self, "voltage_bounds", "reference_range", "disturbance_range")
        check_interval(self, "contraction_bounds", "velocity_bounds", "pressure_bounds", optional=True)
        for name in ("operating_contraction", "operating_voltage"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"PAMParams.{name} must be finite, got {getattr(self, name)!r}")

    @classmethod
    def report(cls) -> PAMParams:
        """The report's code values: m 0.03, b 0.5, k 0.04, K 0.6, tau 0.05, gamma 2000, A 3.14e-4.

        dt 0.02 s and 250 steps, |u| <= 6000, |du| <= 200 per step (1e4 V/s),
        state bounds (1, 1000, 1000), operating point zero.

        Returns
        -------
        PAMParams
            The ``"report"`` preset, with the report's weights and horizons (p 35, m 6).
        """
        return cls(
            # The report's MATLAB code values, not a physical muscle: kept to reproduce its figures.
            mass=0.03,
            stiffness=0.04,
            damping=0.5,
            force_gain=2000 * 3.14e-4,
            time_constant=0.05,
            regulator_gain=0.6,
            operating_contraction=0.0,
            operating_voltage=0.0,
            dt=0.02,
            duration=5.0,
            contraction_bounds=(-1.0, 1.0),
            velocity_bounds=(-1000.0, 1000.0),
            pressure_bounds=(-1000.0, 1000.0),
            voltage_bounds=(-6000.0, 6000.0),
            voltage_rate_limit=200 / 0.02,
            reference_range=(-1.0, 1.0),
            reference_max_rate=10.0,
            disturbance_range=(-0.1, 0.1),
            tuning=Tuning(
                lqr=Weights(state=(1e4, 10.0, 100.0), input=(1.0,)),
                mpc=Weights(state=(8000.0, 10.0, 100.0), input=(1e-9,)),
                horizon=35,
                control_horizon=6,
            ),
        )

    def plant(self) -> LinearPlant:
        """The linear model about the operating point.

        Returns
        -------
        LinearPlant
            States contraction [m], velocity [m/s], pressure [bar]; input voltage; output contraction;
            disturbance an external force [N].
        """
        m, k, b, ga = self.mass, self.stiffness, self.damping, self.force_gain
        tau, gain = self.time_constant, self.regulator_gain
        return muscle_plant(
            a=[[0.0, 1.0, 0.0], [-k / m, -b / m, ga / m], [0.0, 0.0, -1 / tau]],
            b=[[0.0], [0.0], [gain / tau]],
            mass=m,
            dt=self.dt,
            x_op=[self.operating_contraction, 0.0, gain * self.operating_voltage],
            u_op=[self.operating_voltage],
        )

    def limits(self) -> Limits:
        """Default limits.

        Returns
        -------
        Limits
            Contraction and pressure ranges, the regulator's input range, the voltage-rate bound if set.
        """
        return muscle_limits(self)

    def simulator(self) -> LinearSimulator:
        """The true plant's simulator: the linear model itself, exactly discretized.

        Returns
        -------
        LinearSimulator
        """
        return LinearSimulator(self.plant())


def muscle_plant(a: ArrayLike, b: ArrayLike, *, mass: float, dt: float, x_op: ArrayLike, u_op: ArrayLike) -> LinearPlant:
    """A muscle model in ``PAM-v0``'s layout (the linear PAM's and every linearization of the nonlinear one).

    Parameters
    ----------
    a : array_like, shape (3, 3)
        State matrix over contraction [m], velocity [m/s], pressure [bar].
    b : array_like, shape (3, 1)
        Input matrix of the regulator setpoint [V].
    mass : float
        Load mass [kg]; an external force [N] enters the velocity through ``-1 / mass``.
    dt : float
        Sample time [s].
    x_op, u_op : array_like, shapes (3,) and (1,)
        Operating point (absolute).

    Returns
    -------
    LinearPlant
        Output contraction, disturbance the external force.
    """
    return LinearPlant(
        a=np.asarray(a, dtype=np.float64),
        b=np.asarray(b, dtype=np.float64),
        c=np.array([[1.0, 0.0, 0.0]]),
        d=np.array([[0.0]]),
        # An external force (positive opposes contraction) acts on the load's velocity.
        e=np.array([[0.0], [-1 / mass], [0.0]]),
        dt=dt,
        x_op=np.asarray(x_op, dtype=np.float64),
        u_op=np.asarray(u_op, dtype=np.float64),
        state_names=("contraction", "velocity", "pressure"),
        state_units=("m", "m/s", "bar"),
        input_names=("voltage",),
        input_units=("V",),
        output_names=("contraction",),
        output_units=("m",),
        disturbance_names=("force",),
        disturbance_units=("N",),
    )


class MuscleBounds(Protocol):
    """The bound fields every muscle's params have (``PAMParams``, ``PAMNonlinearParams``)."""

    @property
    def contraction_bounds(self) -> tuple[float, float] | None:
        """Contraction range [m]."""

    @property
    def velocity_bounds(self) -> tuple[float, float] | None:
        """Velocity range [m/s]."""

    @property
    def pressure_bounds(self) -> tuple[float, float] | None:
        """Pressure range [bar]."""

    @property
    def voltage_bounds(self) -> tuple[float, float]:
        """Actuator range [V]."""

    @property
    def voltage_rate_limit(self) -> float | None:
        """Rate bound [V/s]."""


def muscle_limits(params: MuscleBounds) -> Limits:
    """The limits of a muscle's params (linear or nonlinear: the fields are the same).

    Parameters
    ----------
    params : MuscleBounds
        Its ``contraction_bounds``, ``velocity_bounds``, ``pressure_bounds``,
        ``voltage_bounds`` and ``voltage_rate_limit`` (None: unbounded).

    Returns
    -------
    Limits
    """
    bounds = [params.contraction_bounds, params.velocity_bounds, params.pressure_bounds]
    # Limits takes inf for no bound; the params say None.
    rate = np.inf if params.voltage_rate_limit is None else params.voltage_rate_limit
    return Limits(
        input_names=("voltage",),
        input_lower=np.array([params.voltage_bounds[0]]),
        input_upper=np.array([params.voltage_bounds[1]]),
        state_names=("contraction", "velocity", "pressure"),
        state_lower=np.array([-np.inf if b is None else b[0] for b in bounds]),
        state_upper=np.array([np.inf if b is None else b[1] for b in bounds]),
        input_rate=np.array([rate]),
    )


PRESETS: dict[str, PAMParams] = {"default": PAMParams(), "report": PAMParams.report()}
"""Named parameter sets for ``PAM-v0``'s ``params=`` option."""


class PAMEnv(TrackingEnv):
    """Contraction tracking on a linear pneumatic artificial muscle (``PAM-v0``).

    The report's 3-state model (eq. 4.2) with physical parameters: a FESTO
    DMSP-20-300 on an elbow orthosis, linearized at 3 bar (35.1 mm, 5 V).
    Observations and limits are absolute; the model acts on deviations.

    ## Action Space

    | index | action | unit | maps onto |
    |---|---|---|---|
    | 0 | valve command in [-1, 1] | - | regulator setpoint in [0, 10] V |

    ## Observation Space

    | index | observation | unit | default bounds |
    |---|---|---|---|
    | 0 | contraction x1 | m | reachable span x 2 |
    | 1 | contraction velocity x2 | m/s | reachable span x 2 |
    | 2 | muscle pressure x3 | bar | reachable span x 2 |
    | 3 | previous applied setpoint | V | [0, 10] |
    | 4 ... 3+P | contraction reference r_{k+1..k+P} | m | output bounds |

    ## Rewards

    As :class:`~pam_envs.tracking.TrackingEnv`: ``-(e^2 + 0.01 du^2 + sum v)``
    with the contraction error normalized by the 50 mm reference span.

    ## Starting State

    The operating point (35.1 mm, 0 m/s, 3 bar) with 5 V applied, or
    ``reset(options={"x0": [x1, x2, x3]})``.

    ## Episode End

    Truncated after ``duration`` (10 s = 1000 steps by default, 5 s = 250
    steps under ``"report"``).

    ## Arguments

    ``params``: a :class:`PAMParams` or a preset name (``"default"``,
    ``"report"``); the rest as :class:`~pam_envs.tracking.TrackingEnv`. The
    constraints monitored are ``"contraction"`` (0-60 mm), ``"pressure"``
    (0-6 bar), and ``"velocity"`` / ``"voltage_rate"`` when bounded; the
    disturbance is an external force [N].

    ## Version History

    - v0: initial version (the report's preset was named ``"seed"`` before 0.2.0).
    """

    def __init__(self, params: PAMParams | str = "default", **kwargs: Any) -> None:
        super().__init__(resolve_params(params, PAMParams, PRESETS), **kwargs)
