"""Nonlinear pneumatic artificial muscle (FESTO DMSP-20-300 force law): its params, its RK4 simulator and ``PAMNonlinear-v0``.

The force law is one function, :func:`muscle_force`: the model
(:meth:`PAMNonlinearParams.derivative`, equilibria, linearizations), its
Jacobians and the integrator (:class:`MuscleSimulator`) all call it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq

from pam_envs.pam import PAMParams, muscle_limits, muscle_plant
from pam_envs.plant import Limits, LinearPlant, Tuning, check_interval, check_positive
from pam_envs.tracking import TrackingEnv, resolve_params

__all__ = [
    "PRESETS",
    "RK4_STABLE",
    "SCALAR_BELOW",
    "ForceLaw",
    "MuscleCoefficients",
    "MuscleSimulator",
    "MuscleStack",
    "PAMNonlinearEnv",
    "PAMNonlinearParams",
    "muscle_force",
]

_PASCAL_PER_BAR = 1e5
_LINEAR = PAMParams()

Value = TypeVar("Value", float, NDArray[np.float64])


class ForceLaw(NamedTuple):
    """Coefficients of the muscle's force law ``F = max(0, P (c_a r^2 - c_b) - F0 - k_x x)``, ``r = 1 - k_r x``.

    Attributes
    ----------
    active_area : float
        ``c_a = pi r0^2 a`` in N/bar (``a = 3 / tan^2 alpha0``).
    contraction_gain : float
        ``k_r = k / L0`` [1/m]: the Tondu-Lopez correction per metre of contraction.
    passive_area : float
        ``c_b = pi r0^2 b`` in N/bar (``b = 1 / sin^2 alpha0``).
    offset : float
        ``F0`` [N].
    elastic : float
        ``k_x = k_el / L0`` [N/m].
    """

    active_area: float
    contraction_gain: float
    passive_area: float
    offset: float
    elastic: float


def muscle_force(contraction: Value, pressure: Value, law: tuple[float, float, float, float, float]) -> Value:
    """The muscle's force law, on floats or arrays (broadcast).

    ``F(x, P) = max(0, P (c_a (1 - k_r x)^2 - c_b) - F0 - k_x x)`` with the
    coefficients of ``law`` (:attr:`PAMNonlinearParams.force_law`).

    Parameters
    ----------
    contraction : float or ndarray
        Contraction x [m].
    pressure : float or ndarray
        Muscle pressure P [bar].
    law : ForceLaw or tuple of 5 floats
        The muscle's coefficients (a plain tuple in the same order is accepted: it unpacks faster).

    Returns
    -------
    float or ndarray
        Force F [N] (0 where the muscle is slack).
    """
    # Unpacked once per call: the integrator calls this 40 times a control step.
    active_area, contraction_gain, passive_area, offset, elastic = law
    ratio = 1.0 - contraction_gain * contraction
    force = pressure * (active_area * ratio * ratio - passive_area) - offset - elastic * contraction
    return 0.5 * (force + abs(force))  # max(force, 0) on floats and arrays alike


@dataclass(frozen=True)
class PAMNonlinearParams:
    """A DMSP-20-300 fluidic muscle on an elbow orthosis, with its measured nonlinear force law.

    Muscle force (Tondu-Lopez form plus an elastic term), ``eps = x / L0``::

        F(x, P) = max(0, pi r0^2 P [a (1 - k eps)^2 - b] - F0 - k_el eps),
        a = 3 / tan^2(alpha0),  b = 1 / sin^2(alpha0)

    Load and regulator::

        m x'' = F - F_h h - c(x') - k_s x - F_s0 - F_ext
        tau P' = K sat(u, 0, 10) - P

    with direction-dependent damping ``c(v) = (b_mean + b_half tanh(v / v_s)) v``
    (``b_mean +- b_half`` = 1500 N s/m contracting, 800 relaxing, blended over
    ``v_s`` so that the model stays smooth and its slope at rest is the mean,
    1150) and inelastic end stops at 0 and 75 mm. ``h`` is an optional
    Bouc-Wen-type hysteresis state in [-1, 1],
    ``h' = (v / x_h) (1 - (0.5 + 0.5 sign(h v)) |h|)``, scaled by
    ``hysteresis_force`` (0, off, by default). The defaults give the static
    equilibria 5.3, 22.3, 35.1, 45.1, 53.3, 60.0 mm at 1 ... 6 bar, and at
    3 bar a muscle stiffness of 14461 N/m and dF/dP = 184.8 N/bar: the
    linearization there is ``PAM-v0``'s model.

    Parameters
    ----------
    radius, rest_length : float
        Muscle radius r0 [m] and rest length L0 [m].
    braid_angle : float
        Braid angle alpha0 at rest [deg].
    contraction_factor : float
        Tondu-Lopez correction k of the contraction ratio.
    force_offset, elastic_force : float
        F0 [N] and k_el [N per unit of contraction ratio].
    mass, spring, spring_preload : float
        Load m [kg], return spring k_s [N/m] and its preload F_s0 [N].
    damping_contracting, damping_relaxing : float
        Viscous damping [N s/m] while contracting (x' > 0) and relaxing.
    damping_blend : float
        Velocity v_s over which the damping switches direction [m/s].
    time_constant, regulator_gain : float
        Pressure regulator tau [s] and K [bar/V].
    stroke : (float, float)
        End stops [m].
    hysteresis_force, hysteresis_length : float
        Hysteresis amplitude F_h [N] (0: off) and the displacement x_h over which it saturates [m].
    substep : float
        RK4 step [s]; ``dt`` must be a whole number of them.
    operating_pressure : float
        Pressure [bar] whose equilibrium is the operating point of ``plant()``.
    dt, duration, contraction_bounds, velocity_bounds, pressure_bounds, voltage_bounds, voltage_rate_limit,
    reference_range, reference_max_rate, disturbance_range, tuning
        As :class:`~pam_envs.PAMParams` (the same defaults).

    Raises
    ------
    ValueError
        For a field out of its range (the message names it), a ``dt`` that is
        not a whole number of ``substep``, an operating pressure outside ``(0, K u_max]``, or
        a load so light (or stiff, or damped) that the RK4 substep would be unstable
        (``stiffest_rate * substep > RK4_STABLE``).
    """

    radius: float = 0.010
    rest_length: float = 0.300
    braid_angle: float = 24.87
    contraction_factor: float = 0.778
    force_offset: float = 94.7
    elastic_force: float = 2477.0
    mass: float = 40.0
    spring: float = 2000.0
    spring_preload: float = 100.0
    damping_contracting: float = 1500.0
    damping_relaxing: float = 800.0
    damping_blend: float = 0.002
    time_constant: float = 0.08
    regulator_gain: float = 0.6
    stroke: tuple[float, float] = (0.0, 0.075)
    hysteresis_force: float = 0.0
    hysteresis_length: float = 0.002
    substep: float = 0.001
    operating_pressure: float = 3.0
    dt: float = 0.01
    duration: float = 10.0
    contraction_bounds: tuple[float, float] | None = _LINEAR.contraction_bounds
    velocity_bounds: tuple[float, float] | None = _LINEAR.velocity_bounds
    pressure_bounds: tuple[float, float] | None = _LINEAR.pressure_bounds
    voltage_bounds: tuple[float, float] = _LINEAR.voltage_bounds
    voltage_rate_limit: float | None = _LINEAR.voltage_rate_limit
    reference_range: tuple[float, float] = _LINEAR.reference_range
    reference_max_rate: float = _LINEAR.reference_max_rate
    disturbance_range: tuple[float, float] = _LINEAR.disturbance_range
    tuning: Tuning = _LINEAR.tuning

    uncertain_fields: ClassVar[tuple[str, ...]] = (
        "force_offset",
        "elastic_force",
        "mass",
        "spring",
        "damping_contracting",
        "damping_relaxing",
        "time_constant",
        "regulator_gain",
    )

    def __post_init__(self) -> None:
        check_positive(
            self, "radius", "rest_length", "braid_angle", "contraction_factor", "mass", "spring", "damping_contracting",
            "damping_relaxing", "damping_blend", "time_constant", "regulator_gain", "hysteresis_length", "substep",
            "operating_pressure", "dt", "duration", "reference_max_rate",
        )  # fmt: skip
        if not 0 < self.braid_angle < 90:
            raise ValueError(f"PAMNonlinearParams.braid_angle must be in (0, 90) degrees, got {self.braid_angle}")
        for name in ("force_offset", "elastic_force", "spring_preload", "hysteresis_force"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"PAMNonlinearParams.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        check_interval(self, "stroke", "voltage_bounds", "reference_range", "disturbance_range")
        check_interval(self, "contraction_bounds", "velocity_bounds", "pressure_bounds", optional=True)
        if self.voltage_rate_limit is not None:
            check_positive(self, "voltage_rate_limit")
        substeps = self.dt / self.substep
        if abs(substeps - round(substeps)) > 1e-9 * substeps:
            raise ValueError(
                f"PAMNonlinearParams.dt ({self.dt}) must be a whole number of substeps ({self.substep}); change `substep`"
            )
        if not 0 < self.operating_pressure <= self.max_pressure:
            raise ValueError(
                f"PAMNonlinearParams.operating_pressure must be in (0, {self.max_pressure}] bar, got {self.operating_pressure}"
            )
        rate = self.stiffest_rate
        if rate * self.substep > RK4_STABLE:
            raise ValueError(
                f"PAMNonlinearParams: mass {self.mass:.4g} kg with stiffness up to {self.max_stiffness:.4g} N/m and damping up to "
                f"{self.max_damping:.4g} N s/m moves at up to {rate:.4g} 1/s, too fast for the RK4 substep of {self.substep} s "
                f"(|lambda h| = {rate * self.substep:.3g} > {RK4_STABLE}); use a smaller `substep` (dt a whole number of them) or a heavier mass"
            )

    # ----------------------------------------------------------------- integrability
    @property
    def max_stiffness(self) -> float:
        """An upper bound of ``-dF/dx`` over the stroke and pressures, plus the load spring [N/m]."""
        active, gain, _, _, elastic = self.force_law
        # dF/dx = -2 P a_A k_r (1 - k_r x) - k_el: largest at full pressure and zero contraction.
        return self.spring + 2.0 * self.max_pressure * active * gain + elastic

    @property
    def max_damping(self) -> float:
        """An upper bound of the damping force's slope ``d c(v) / dv`` [N s/m] (the tanh blend adds up to 1.2 |b_half|)."""
        b_mean, b_half = self.damping_terms
        return b_mean + 1.2 * abs(b_half)

    @property
    def stiffest_rate(self) -> float:
        """The largest |eigenvalue| of the load's local dynamics ``m x'' = -b x' - k x`` over the range [1/s]."""
        b, k = self.max_damping / self.mass, self.max_stiffness / self.mass
        disc = b * b - 4.0 * k
        return 0.5 * (b + math.sqrt(disc)) if disc >= 0 else math.sqrt(k)

    # ----------------------------------------------------------------- the model
    @property
    def coefficients(self) -> tuple[float, float]:
        """Tondu-Lopez ``(a, b)`` = ``(3 / tan^2 alpha0, 1 / sin^2 alpha0)``."""
        alpha = math.radians(self.braid_angle)
        return 3.0 / math.tan(alpha) ** 2, 1.0 / math.sin(alpha) ** 2

    @property
    def force_law(self) -> ForceLaw:
        """The coefficients :func:`muscle_force` takes."""
        a, b = self.coefficients
        area = math.pi * self.radius**2 * _PASCAL_PER_BAR
        # Coefficients per metre of contraction and per bar, so the law is a few multiplications on (x, P).
        return ForceLaw(
            area * a,
            self.contraction_factor / self.rest_length,
            area * b,
            self.force_offset,
            self.elastic_force / self.rest_length,
        )

    @property
    def damping_terms(self) -> tuple[float, float]:
        """``(b_mean, b_half)``: damping ``c(v) = (b_mean + b_half tanh(v / v_s)) v`` [N s/m]."""
        return 0.5 * (self.damping_contracting + self.damping_relaxing), 0.5 * (self.damping_contracting - self.damping_relaxing)

    @property
    def max_pressure(self) -> float:
        """The regulator's largest pressure ``K u_max`` [bar]."""
        return self.regulator_gain * self.voltage_bounds[1]

    @property
    def state_range(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The box the model is valid in, ``(low, high)`` over (contraction, velocity, pressure): the end stops and ``[0, K u_max]``."""
        return np.array([self.stroke[0], -np.inf, 0.0]), np.array([self.stroke[1], np.inf, self.max_pressure])

    def muscle_force(self, contraction: ArrayLike, pressure: ArrayLike) -> NDArray[np.float64]:
        """The force law :func:`muscle_force` with these params' coefficients.

        Parameters
        ----------
        contraction : array_like
            Contraction [m].
        pressure : array_like
            Pressure [bar] (broadcast against ``contraction``).

        Returns
        -------
        ndarray
            Force [N].
        """
        return muscle_force(np.asarray(contraction, dtype=np.float64), np.asarray(pressure, dtype=np.float64), self.force_law)

    def equilibrium(self, pressure: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The static equilibrium at a pressure: muscle force = spring + preload (or an end stop).

        Parameters
        ----------
        pressure : float
            Muscle pressure [bar].

        Returns
        -------
        x : ndarray, shape (3,)
            (contraction [m], 0 m/s, pressure [bar]).
        u : ndarray, shape (1,)
            The regulator setpoint that holds that pressure [V].

        Raises
        ------
        ValueError
            If the pressure lies outside ``[0, K u_max]``.
        """
        pressure = float(pressure)
        if not 0.0 <= pressure <= self.max_pressure:
            raise ValueError(f"pressure {pressure} bar lies outside the regulator's range [0, {self.max_pressure}] bar")
        low, high = self.stroke
        law = self.force_law

        def net(x: float) -> float:
            return muscle_force(x, pressure, law) - self.spring * x - self.spring_preload

        # A slack muscle rests on the lower stop; one that out-pulls the spring everywhere, on the upper one.
        if net(max(low, 0.0)) <= 0.0:
            contraction = max(low, 0.0)
        elif net(high) >= 0.0:
            contraction = high
        else:
            contraction = brentq(net, max(low, 0.0), high, xtol=1e-14)
        return np.array([contraction, 0.0, pressure]), np.array([pressure / self.regulator_gain])

    def derivative(self, state: ArrayLike, u: ArrayLike, force: float = 0.0) -> NDArray[np.float64]:
        """The model ``(x', v', P')`` (the hysteresis state at rest).

        Parameters
        ----------
        state : array_like, shape (3,)
            (contraction [m], velocity [m/s], pressure [bar]).
        u : array_like, shape (1,)
            Regulator setpoint [V], saturated to ``voltage_bounds``.
        force : float
            External force on the load [N] (positive opposes contraction).

        Returns
        -------
        ndarray, shape (3,)
        """
        s, v, pressure = np.asarray(state, dtype=np.float64)
        low, high = self.voltage_bounds
        voltage = float(np.clip(np.asarray(u, dtype=np.float64).reshape(-1)[0], low, high))
        b_mean, b_half = self.damping_terms
        # Direction-dependent damping, blended over damping_blend so that the model stays differentiable at rest.
        damping = (b_mean + b_half * math.tanh(v / self.damping_blend)) * v
        acceleration = (
            float(muscle_force(float(s), float(pressure), self.force_law))
            - damping
            - self.spring * s
            - self.spring_preload
            - force
        ) / self.mass
        return np.array([v, acceleration, (self.regulator_gain * voltage - pressure) / self.time_constant])

    def jacobians(
        self, state: ArrayLike, u: ArrayLike, method: str = "analytic"
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(df/dx, df/du)`` of :meth:`derivative`, analytic or by central differences.

        Parameters
        ----------
        state : array_like, shape (3,)
            (contraction, velocity, pressure).
        u : array_like, shape (1,)
            Input [V].
        method : {"analytic", "fd"}
            The force law's partial derivatives, or central differences of :meth:`derivative`.

        Returns
        -------
        a : ndarray, shape (3, 3)
        b : ndarray, shape (3, 1)

        Raises
        ------
        ValueError
            For an unknown ``method``.
        """
        state = np.asarray(state, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64).reshape(1)
        if method == "fd":
            steps = np.array([1e-7, 1e-6, 1e-6])
            a = np.column_stack(
                [
                    (self.derivative(state + h * e, u) - self.derivative(state - h * e, u)) / (2 * h)
                    for h, e in zip(steps, np.eye(3))
                ]
            )
            b = ((self.derivative(state, u + 1e-5) - self.derivative(state, u - 1e-5)) / 2e-5)[:, None]
            return a, b
        if method != "analytic":
            raise ValueError(f"`method` must be 'analytic' or 'fd', got {method!r}")
        s, v, pressure = (float(value) for value in state)
        law = self.force_law
        ratio = 1.0 - law.contraction_gain * s
        # The partial derivatives of muscle_force; zero where the muscle is slack.
        # Where the muscle is slack the force is 0 whatever x and P: no gain, the adaptive MPC's cue to skip the model.
        active = muscle_force(s, pressure, law) > 0.0
        df_ds = -2.0 * pressure * law.active_area * law.contraction_gain * ratio - law.elastic if active else 0.0
        df_dp = law.active_area * ratio * ratio - law.passive_area if active else 0.0
        b_mean, b_half = self.damping_terms
        t = math.tanh(v / self.damping_blend)
        dc_dv = b_mean + b_half * t + v * b_half * (1 - t * t) / self.damping_blend
        m, tau = self.mass, self.time_constant
        a = np.array([[0.0, 1.0, 0.0], [(df_ds - self.spring) / m, -dc_dv / m, df_dp / m], [0.0, 0.0, -1 / tau]])
        b = np.array([[0.0], [0.0], [self.regulator_gain / tau]])
        return a, b

    def linearize(self, x_op: ArrayLike, u_op: ArrayLike, method: str = "analytic") -> LinearPlant:
        """The local linear model at a state ``(x, v, P)`` and input, as a :class:`~pam_envs.LinearPlant`.

        At an equilibrium the plant's operating point is that point. Elsewhere
        the first-order model ``x' = f0 + A (x - x0) + B (u - u0)`` has the
        drift ``f0``; the returned plant writes it as ``A (x - x_op) + B (u - u0)``
        with ``x_op = x0 - A^-1 f0``, the local model's own equilibrium, so
        that every linear controller (steady-state targets included) uses it as is.

        Parameters
        ----------
        x_op : array_like, shape (3,)
            State to linearize at (absolute).
        u_op : array_like, shape (1,)
            Input to linearize at [V].
        method : {"analytic", "fd"}
            How :meth:`jacobians` differentiates.

        Returns
        -------
        LinearPlant
            In ``PAM-v0``'s layout, sampled at ``dt``.

        Raises
        ------
        ValueError
            If the point is not finite, or lies outside the model's range: contraction
            within the end stops, pressure in ``[0, K u_max]``, input within the voltage bounds.
        """
        x0 = np.asarray(x_op, dtype=np.float64).reshape(-1)
        u0 = np.asarray(u_op, dtype=np.float64).reshape(-1)
        if x0.shape != (3,) or u0.shape != (1,) or not (np.all(np.isfinite(x0)) and np.all(np.isfinite(u0))):
            raise ValueError(
                f"linearize needs a finite state (contraction, velocity, pressure) and one input, got x_op={x0.tolist()}, u_op={u0.tolist()}"
            )
        tolerance = 1e-9
        low, high = self.stroke
        problems = []
        if not low - tolerance <= x0[0] <= high + tolerance:
            problems.append(f"contraction {x0[0]} m outside the end stops [{low}, {high}] m")
        if not -tolerance <= x0[2] <= self.max_pressure + tolerance:
            problems.append(f"pressure {x0[2]} bar outside [0, {self.max_pressure}] bar")
        if not self.voltage_bounds[0] - tolerance <= u0[0] <= self.voltage_bounds[1] + tolerance:
            problems.append(f"input {u0[0]} V outside the voltage bounds {list(self.voltage_bounds)} V")
        if problems:
            raise ValueError(f"cannot linearize outside the model's range: {'; '.join(problems)}")
        a, b = self.jacobians(x0, u0, method)
        drift = self.derivative(x0, u0)
        # The local model's own equilibrium: targets computed from it agree with the plant at every true equilibrium.
        equilibrium = x0 - np.linalg.solve(a, drift)
        return muscle_plant(a, b, mass=self.mass, dt=self.dt, x_op=equilibrium, u_op=u0)

    def plant(self) -> LinearPlant:
        """The nominal linear model controllers are given.

        Returns
        -------
        LinearPlant
            The linearization at the equilibrium of ``operating_pressure`` (3 bar: ``PAM-v0``'s model).
        """
        return self.linearize(*self.equilibrium(self.operating_pressure))

    def limits(self) -> Limits:
        """Default limits, as :meth:`PAMParams.limits`.

        Returns
        -------
        Limits
            Contraction 0-60 mm, pressure 0-6 bar, input 0-10 V.
        """
        return muscle_limits(self)

    def simulator(self) -> MuscleSimulator:
        """The true plant's simulator: RK4 on the nonlinear model.

        Returns
        -------
        MuscleSimulator
        """
        return MuscleSimulator(self)


class MuscleSimulator:
    """RK4 integration of :class:`PAMNonlinearParams`' model under a held input, ``dt / substep`` substeps per step.

    The pressure lag ``tau P' = K sat(u) - P`` is linear with ``u`` held, so
    the pressure at each RK4 stage is exact (closed form); RK4 integrates
    contraction, velocity and the optional hysteresis state, with inelastic
    end stops after each substep. The loop is written out on Python floats
    (it is the env's whole cost) and calls :func:`muscle_force` for the
    force; the tests check it against SciPy's DOP853 on :meth:`PAMNonlinearParams.derivative`.

    Parameters
    ----------
    params : PAMNonlinearParams
        The muscle to simulate.
    """

    def __init__(self, params: PAMNonlinearParams) -> None:
        self.params = params
        self.law = params.force_law
        # A plain tuple: unpacking a NamedTuple 40 times a step cost 10 % of it.
        self._law: tuple[float, float, float, float, float] = (*self.law,)
        b_mean, b_half = params.damping_terms
        self._constants = (
            b_mean, b_half, 1.0 / params.damping_blend, params.spring, params.spring_preload, 1.0 / params.mass,
            params.regulator_gain, 1.0 / params.time_constant, params.hysteresis_force, 1.0 / params.hysteresis_length,
        )  # fmt: skip
        # dt is checked to be a whole number of substeps in PAMNonlinearParams.
        self._substeps = round(params.dt / params.substep)
        self._h = params.substep
        self._stroke = params.stroke
        self._voltage = params.voltage_bounds
        self.hysteresis = 0.0
        """The hysteresis state h in [-1, 1]."""

    def reset(self) -> None:
        """Start the hysteresis state at 0."""
        self.hysteresis = 0.0

    def output(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """The measured contraction.

        Parameters
        ----------
        x : array_like, shape (3,)
            State (contraction, velocity, pressure).
        u : array_like, shape (1,)
            Input (unused: no feedthrough).

        Returns
        -------
        ndarray, shape (1,)
        """
        return np.array([float(np.asarray(x, dtype=np.float64)[0])])

    def step(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """One control step.

        Parameters
        ----------
        z : ndarray, shape (6,)
            ``[contraction, velocity, pressure, input, external force, 1]`` (absolute).

        Returns
        -------
        ndarray, shape (4,)
            ``[contraction, velocity, pressure, contraction]``: the state and the output after the step.
        """
        s, v, p, u, force = z[:5].tolist()
        b_mean, b_half, inv_blend, ks, fs0, inv_m, gain, inv_tau, fh, _ = self._constants
        law = self._law
        u_low, u_high = self._voltage
        u = u_low if u < u_low else u_high if u > u_high else u
        # The pressure the regulator drives to, with the setpoint held over the control step.
        target = gain * u
        # Spring preload and external force enter the acceleration together.
        load = fs0 + force
        low, high = self._stroke
        h = self._h
        half, sixth = 0.5 * h, h / 6.0
        decay = math.exp(-half * inv_tau)  # pressure relaxation over half a substep
        tanh = math.tanh
        if fh > 0.0:
            return self._step_with_hysteresis(s, v, p, target, load, decay)

        # The stages are written out (one call each, to the force law): a helper per stage cost 8 % of the step.
        for _ in range(self._substeps):
            p_mid = target + (p - target) * decay
            p_end = target + (p_mid - target) * decay
            a1 = (muscle_force(s, p, law) - (b_mean + b_half * tanh(v * inv_blend)) * v - ks * s - load) * inv_m
            v2 = v + half * a1
            s2 = s + half * v
            a2 = (muscle_force(s2, p_mid, law) - (b_mean + b_half * tanh(v2 * inv_blend)) * v2 - ks * s2 - load) * inv_m
            v3 = v + half * a2
            s3 = s + half * v2
            a3 = (muscle_force(s3, p_mid, law) - (b_mean + b_half * tanh(v3 * inv_blend)) * v3 - ks * s3 - load) * inv_m
            v4 = v + h * a3
            s4 = s + h * v3
            a4 = (muscle_force(s4, p_end, law) - (b_mean + b_half * tanh(v4 * inv_blend)) * v4 - ks * s4 - load) * inv_m
            s += sixth * (v + 2.0 * (v2 + v3) + v4)
            v += sixth * (a1 + 2.0 * (a2 + a3) + a4)
            p = p_end
            # After each substep: hitting a stop kills the velocity into it.
            if s < low:  # inelastic end stops
                s = low
                v = v if v > 0.0 else 0.0
            elif s > high:
                s = high
                v = v if v < 0.0 else 0.0
        return np.array([s, v, p, s])

    def _step_with_hysteresis(
        self, s: float, v: float, p: float, target: float, load: float, decay: float
    ) -> NDArray[np.float64]:
        """:meth:`step` with the hysteresis state integrated beside (x, v): a loop of its own keeps the default one lean."""
        b_mean, b_half, inv_blend, ks, _, inv_m, _, _, fh, inv_xh = self._constants
        law = self._law
        low, high = self._stroke
        h = self._h
        half, sixth = 0.5 * h, h / 6.0
        tanh = math.tanh
        q = self.hysteresis

        def acceleration(s: float, v: float, p: float, q: float) -> float:
            return (muscle_force(s, p, law) - fh * q - (b_mean + b_half * tanh(v * inv_blend)) * v - ks * s - load) * inv_m

        def rate(v: float, q: float) -> float:
            return v * inv_xh * (1.0 - (abs(q) if q * v > 0.0 else 0.0))

        for _ in range(self._substeps):
            p_mid = target + (p - target) * decay
            p_end = target + (p_mid - target) * decay
            a1 = acceleration(s, v, p, q)
            v2 = v + half * a1
            q1 = rate(v, q)
            a2 = acceleration(s + half * v, v2, p_mid, q + half * q1)
            v3 = v + half * a2
            q2 = rate(v2, q + half * q1)
            a3 = acceleration(s + half * v2, v3, p_mid, q + half * q2)
            v4 = v + h * a3
            q3 = rate(v3, q + half * q2)
            a4 = acceleration(s + h * v3, v4, p_end, q + h * q3)
            s += sixth * (v + 2.0 * (v2 + v3) + v4)
            q += sixth * (q1 + 2.0 * (q2 + q3) + rate(v4, q + h * q3))
            q = -1.0 if q < -1.0 else 1.0 if q > 1.0 else q
            v += sixth * (a1 + 2.0 * (a2 + a3) + a4)
            p = p_end
            if s < low:
                s = low
                v = v if v > 0.0 else 0.0
            elif s > high:
                s = high
                v = v if v < 0.0 else 0.0
        self.hysteresis = q
        return np.array([s, v, p, s])

    def coefficients(self) -> MuscleCoefficients:
        """What one step computes with, as :class:`MuscleStack` stacks it.

        Returns
        -------
        MuscleCoefficients
        """
        return MuscleCoefficients(self._constants, self._law, self._stroke, self._voltage, self._substeps, self._h)

    @staticmethod
    def stack(simulators: Sequence[MuscleSimulator]) -> MuscleStack:
        """N muscles stepped together (see :class:`MuscleStack`).

        Parameters
        ----------
        simulators : sequence of MuscleSimulator

        Returns
        -------
        MuscleStack
        """
        return MuscleStack(simulators)


class MuscleCoefficients(NamedTuple):
    """A :class:`MuscleSimulator`'s step constants, in the order its loop reads them.

    Attributes
    ----------
    constants : tuple of 10 floats
        Mean and half-difference of the damping, 1 / blend velocity, spring, preload, 1 / mass,
        regulator gain, 1 / time constant, hysteresis force, 1 / hysteresis length.
    law : tuple of 5 floats
        The force law (:func:`muscle_force`'s ``law``).
    stroke, voltage : (float, float)
        End stops [m] and the regulator's input range [V].
    substeps : int
        RK4 substeps per control step.
    h : float
        Substep [s].
    """

    constants: tuple[float, ...]
    law: tuple[float, float, float, float, float]
    stroke: tuple[float, float]
    voltage: tuple[float, float]
    substeps: int
    h: float


RK4_STABLE = 2.5
"""The largest ``|lambda| h`` the muscle's RK4 substep accepts (its stability region reaches 2.78 on the
real axis and 2.83 on the imaginary one: a margin for the nonlinearity)."""

SCALAR_BELOW = 48
"""A :class:`MuscleStack` of fewer muscles steps each with :meth:`MuscleSimulator.step` (faster there; the same numbers)."""


def _tanh(x: NDArray[np.float64]) -> NDArray[np.float64]:
    # math.tanh per element, not np.tanh: numpy's SIMD tanh differs from the C library's in the last
    # bit on about a third of inputs, and the batched muscle must equal the scalar one exactly.
    return np.fromiter(map(math.tanh, x.tolist()), dtype=np.float64, count=x.size)


class MuscleStack:
    """N :class:`MuscleSimulator` muscles in one numpy RK4 step, equal to each one's own step bit for bit.

    The same operations in the same order as :meth:`MuscleSimulator.step`,
    elementwise over the batch (numpy's ``+ - * /`` and ``abs`` round as
    Python's floats do; ``tanh`` is the C library's, as there).

    Parameters
    ----------
    simulators : sequence of MuscleSimulator
        Muscles with the same ``dt`` and substep (their physical parameters may differ).
    scalar_below : int
        Fewer muscles than this step one by one (:data:`SCALAR_BELOW`).

    Raises
    ------
    ValueError
        If the muscles' substeps differ.
    """

    def __init__(self, simulators: Sequence[MuscleSimulator], *, scalar_below: int = SCALAR_BELOW) -> None:
        steps = {(c.substeps, c.h) for c in (s.coefficients() for s in simulators)}
        if len(steps) != 1:
            raise ValueError(f"stacked muscles need one dt and substep, got (substeps, h) {sorted(steps)}")
        ((self._substeps, self._h),) = steps
        n = len(simulators)
        # Below this many muscles the scalar loop (about 18 us a muscle) beats the batched one (about 0.9 ms
        # a step plus 3.5 us a muscle, most of it dispatch): the stack then steps each muscle itself.
        self._scalar = n < scalar_below
        self._muscles = list(simulators)
        self._constants = np.zeros((10, n))
        self._law = np.zeros((5, n))
        self._bounds = np.zeros((4, n))  # stroke low, high; voltage low, high
        self._decay = np.zeros(n)
        self.hysteresis = np.zeros(n)
        for index, simulator in enumerate(simulators):
            self.set(index, simulator)

    def set(self, index: int, simulator: MuscleSimulator) -> None:
        """Replace muscle ``index`` (a sub-env drew new parameters at its reset); its hysteresis state restarts at 0.

        Parameters
        ----------
        index : int
        simulator : MuscleSimulator
        """
        self._muscles[index] = simulator
        terms = simulator.coefficients()
        self._constants[:, index] = terms.constants
        self._law[:, index] = terms.law
        self._bounds[:, index] = (*terms.stroke, *terms.voltage)
        self._decay[index] = math.exp(-(0.5 * terms.h) * terms.constants[7])  # the scalar step's decay, per muscle
        self.hysteresis[index] = simulator.hysteresis

    def output(self, x: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        """The measured contractions.

        Parameters
        ----------
        x : ndarray, shape (3, N)
        u : ndarray, shape (1, N)

        Returns
        -------
        ndarray, shape (1, N)
        """
        return x[:1].copy()

    def step(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """One control step of every muscle.

        Parameters
        ----------
        z : ndarray, shape (6, N)
            ``[contraction, velocity, pressure, input, external force, 1]``, one row each (feature-major).

        Returns
        -------
        ndarray, shape (4, N)
            ``[contraction, velocity, pressure, contraction]``.
        """
        if self._scalar:
            for muscle, state in zip(self._muscles, self.hysteresis.tolist()):
                muscle.hysteresis = state
            out = np.array([muscle.step(column) for muscle, column in zip(self._muscles, z.T)]).T
            self.hysteresis = np.array([muscle.hysteresis for muscle in self._muscles])
            return out
        s, v, p, u, force = z[0], z[1], z[2], z[3], z[4]
        b_mean, b_half, inv_blend, ks, fs0, inv_m, gain, _, fh, inv_xh = self._constants
        law: Any = tuple(self._law)  # muscle_force takes arrays as floats
        low, high, u_low, u_high = self._bounds
        u = np.where(u < u_low, u_low, np.where(u > u_high, u_high, u))
        target = gain * u
        load = fs0 + force
        h = self._h
        half, sixth = 0.5 * h, h / 6.0
        decay = self._decay
        hysteretic = fh > 0.0
        anyhysteretic = bool(hysteretic.any())
        q = self.hysteresis.copy()

        def acceleration(
            s: NDArray[np.float64], v: NDArray[np.float64], p: NDArray[np.float64], q: NDArray[np.float64]
        ) -> NDArray[np.float64]:
            force = muscle_force(s, p, law)
            if anyhysteretic:  # the scalar hysteresis loop's terms, in its order; the others keep theirs
                force = np.where(hysteretic, force - fh * q, force)
            return (force - (b_mean + b_half * _tanh(v * inv_blend)) * v - ks * s - load) * inv_m

        def rate(v: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.float64]:
            return v * inv_xh * (1.0 - np.where(q * v > 0.0, np.abs(q), 0.0))

        for _ in range(self._substeps):
            p_mid = target + (p - target) * decay
            p_end = target + (p_mid - target) * decay
            a1 = acceleration(s, v, p, q)
            v2 = v + half * a1
            if anyhysteretic:
                q1 = rate(v, q)
                qa, qb = q + half * q1, q
            else:
                qa = qb = q
            a2 = acceleration(s + half * v, v2, p_mid, qa)
            v3 = v + half * a2
            if anyhysteretic:
                q2 = rate(v2, qa)
                qb = q + half * q2
            a3 = acceleration(s + half * v2, v3, p_mid, qb)
            v4 = v + h * a3
            if anyhysteretic:
                q3 = rate(v3, qb)
                qc = q + h * q3
            else:
                qc = q
            a4 = acceleration(s + h * v3, v4, p_end, qc)
            s = s + sixth * (v + 2.0 * (v2 + v3) + v4)
            if anyhysteretic:
                q_next = q + sixth * (q1 + 2.0 * (q2 + q3) + rate(v4, qc))
                q_next = np.where(q_next < -1.0, -1.0, np.where(q_next > 1.0, 1.0, q_next))
                q = np.where(hysteretic, q_next, q)
            v = v + sixth * (a1 + 2.0 * (a2 + a3) + a4)
            p = p_end
            below = s < low
            above = ~below & (s > high)
            s = np.where(below, low, np.where(above, high, s))
            v = np.where(below, np.where(v > 0.0, v, 0.0), np.where(above, np.where(v < 0.0, v, 0.0), v))
        self.hysteresis = q
        return np.stack([s, v, p, s])


PRESETS: dict[str, PAMNonlinearParams] = {"default": PAMNonlinearParams()}
"""Named parameter sets for ``PAMNonlinear-v0``'s ``params=`` option."""


class PAMNonlinearEnv(TrackingEnv):
    """Contraction tracking on the nonlinear pneumatic muscle (``PAMNonlinear-v0``).

    :class:`PAMNonlinearParams`' model (DMSP-20-300 force law, orthosis load,
    direction-dependent damping, pressure regulator, end stops), integrated by
    RK4 with 1 ms sub-steps under the 10 ms control step, the input held (the
    regulator's linear pressure lag in closed form at each RK4 stage).
    Everything else is ``PAM-v0``'s: spaces, reward, limits, info, options.
    ``plant`` is the linearization at 3 bar (``PAM-v0``'s matrices), so every
    linear controller runs on this env unchanged; ``params.linearize`` gives it
    anywhere else. The local gain falls from 16.9 mm/bar at 1 bar to 6.8 at
    6 bar: one linear model is wrong at the extremes.

    ## Action Space

    As ``PAM-v0``: a valve command in [-1, 1] onto the regulator setpoint [0, 10] V.

    ## Observation Space

    As ``PAM-v0``: ``[contraction, velocity, pressure, previous setpoint, r_{k+1..k+P}]``.

    ## Rewards

    As ``PAM-v0``.

    ## Starting State

    The 3 bar equilibrium (35.1 mm, 0 m/s, 3 bar) with 5 V applied, or
    ``reset(options={"x0": ...})``; the hysteresis state starts at 0.

    ## Episode End

    Truncated after ``duration`` (10 s = 1000 steps).

    ## Arguments

    ``params``: a :class:`PAMNonlinearParams` or ``"default"``; the rest as
    :class:`~pam_envs.tracking.TrackingEnv` (``measurement_noise`` and
    ``parameter_spread``, which randomizes the force law, load and regulator,
    are off by default; hysteresis is a params field, off by default).

    ## Version History

    - v0: initial version.
    """

    def __init__(self, params: PAMNonlinearParams | str = "default", **kwargs: Any) -> None:
        super().__init__(resolve_params(params, PAMNonlinearParams, PRESETS), **kwargs)
