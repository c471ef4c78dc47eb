"""Nonlinear pneumatic artificial muscle (FESTO DMSP-20-300 force law): parameters and ``PAMNonlinear-v0``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq

from pam_envs.pam import PAMParams, muscle_limits, muscle_plant
from pam_envs.plant import Limits, LinearPlant, Weights, check_interval, check_positive
from pam_envs.tracking import TrackingEnv, resolve_params

__all__ = ["PRESETS", "PAMNonlinearEnv", "PAMNonlinearParams"]

_PASCAL_PER_BAR = 1e5
_LINEAR = PAMParams()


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
    reference_range, reference_max_rate, disturbance_range, lqr_weights, mpc_weights, mpc_horizon, mpc_control_horizon
        As :class:`~pam_envs.PAMParams` (the same defaults).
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
    lqr_weights: Weights = _LINEAR.lqr_weights
    mpc_weights: Weights = _LINEAR.mpc_weights
    mpc_horizon: int = _LINEAR.mpc_horizon
    mpc_control_horizon: int = _LINEAR.mpc_control_horizon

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
            raise ValueError(f"PAMNonlinearParams.dt ({self.dt}) must be a whole number of substeps ({self.substep}); change `substep`")
        if not 0 < self.operating_pressure <= self.max_pressure:
            raise ValueError(f"PAMNonlinearParams.operating_pressure must be in (0, {self.max_pressure}] bar, got {self.operating_pressure}")

    # ----------------------------------------------------------------- the model
    @property
    def coefficients(self) -> tuple[float, float]:
        """Tondu-Lopez ``(a, b)`` = ``(3 / tan^2 alpha0, 1 / sin^2 alpha0)``."""
        alpha = math.radians(self.braid_angle)
        return 3.0 / math.tan(alpha) ** 2, 1.0 / math.sin(alpha) ** 2

    @property
    def max_pressure(self) -> float:
        """The regulator's largest pressure ``K u_max`` [bar]."""
        return self.regulator_gain * self.voltage_bounds[1]

    @property
    def state_range(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The box the model is valid in, ``(low, high)`` over (contraction, velocity, pressure): the end stops and ``[0, K u_max]``."""
        return np.array([self.stroke[0], -np.inf, 0.0]), np.array([self.stroke[1], np.inf, self.max_pressure])

    def muscle_force(self, contraction: ArrayLike, pressure: ArrayLike) -> NDArray[np.float64]:
        """``F(x, P)`` [N] at contraction [m] and pressure [bar] (broadcast)."""
        a, b = self.coefficients
        eps = np.asarray(contraction, dtype=np.float64) / self.rest_length
        area = math.pi * self.radius**2 * _PASCAL_PER_BAR
        force = area * np.asarray(pressure, dtype=np.float64) * (a * (1 - self.contraction_factor * eps) ** 2 - b) - self.force_offset - self.elastic_force * eps
        return np.maximum(force, 0.0)

    def equilibrium(self, pressure: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The static equilibrium ``(x, u)`` at a pressure [bar]: muscle force = spring + preload (or the lower stop).

        Raises
        ------
        ValueError
            If the pressure lies outside ``[0, K u_max]``.
        """
        pressure = float(pressure)
        if not 0.0 <= pressure <= self.max_pressure:
            raise ValueError(f"pressure {pressure} bar lies outside the regulator's range [0, {self.max_pressure}] bar")
        low, high = self.stroke

        def net(x: float) -> float:
            return float(self.muscle_force(x, pressure)) - self.spring * x - self.spring_preload

        if net(max(low, 0.0)) <= 0.0:
            contraction = max(low, 0.0)
        elif net(high) >= 0.0:
            contraction = high
        else:
            contraction = brentq(net, max(low, 0.0), high, xtol=1e-14)
        return np.array([contraction, 0.0, pressure]), np.array([pressure / self.regulator_gain])

    def derivative(self, state: ArrayLike, u: ArrayLike, force: float = 0.0) -> NDArray[np.float64]:
        """``(x', v', P')`` at a state ``(x, v, P)``, input [V] and external force [N] (hysteresis at rest)."""
        s, v, pressure = np.asarray(state, dtype=np.float64)
        voltage = float(np.clip(np.asarray(u, dtype=np.float64).reshape(-1)[0], 0.0, 10.0))
        b_mean, b_half = self._damping
        acceleration = (float(self.muscle_force(s, pressure)) - (b_mean + b_half * math.tanh(v / self.damping_blend)) * v - self.spring * s - self.spring_preload - force) / self.mass
        return np.array([v, acceleration, (self.regulator_gain * voltage - pressure) / self.time_constant])

    @property
    def _damping(self) -> tuple[float, float]:
        return 0.5 * (self.damping_contracting + self.damping_relaxing), 0.5 * (self.damping_contracting - self.damping_relaxing)

    def jacobians(self, state: ArrayLike, u: ArrayLike, method: str = "analytic") -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(df/dx, df/du)`` at a state and input, analytic or by central differences (``method="fd"``)."""
        state = np.asarray(state, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64).reshape(1)
        if method == "fd":
            steps = np.array([1e-7, 1e-6, 1e-6])
            a = np.column_stack([(self.derivative(state + h * e, u) - self.derivative(state - h * e, u)) / (2 * h) for h, e in zip(steps, np.eye(3))])
            b = ((self.derivative(state, u + 1e-5) - self.derivative(state, u - 1e-5)) / 2e-5)[:, None]
            return a, b
        if method != "analytic":
            raise ValueError(f"`method` must be 'analytic' or 'fd', got {method!r}")
        s, v, pressure = state
        a_coef, b_coef = self.coefficients
        area = math.pi * self.radius**2 * _PASCAL_PER_BAR
        eps = s / self.rest_length
        ratio = 1 - self.contraction_factor * eps
        active = float(self.muscle_force(s, pressure)) > 0.0
        df_ds = (-2 * area * pressure * a_coef * self.contraction_factor * ratio - self.elastic_force) / self.rest_length if active else 0.0
        df_dp = area * (a_coef * ratio**2 - b_coef) if active else 0.0
        b_mean, b_half = self._damping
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

        Raises
        ------
        ValueError
            If the point is not finite, or lies outside the model's range: contraction
            within the end stops, pressure in ``[0, K u_max]``, input within the voltage bounds.
        """
        x0 = np.asarray(x_op, dtype=np.float64).reshape(-1)
        u0 = np.asarray(u_op, dtype=np.float64).reshape(-1)
        if x0.shape != (3,) or u0.shape != (1,) or not (np.all(np.isfinite(x0)) and np.all(np.isfinite(u0))):
            raise ValueError(f"linearize needs a finite state (contraction, velocity, pressure) and one input, got x_op={x0.tolist()}, u_op={u0.tolist()}")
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
        equilibrium = x0 - np.linalg.solve(a, drift)
        return muscle_plant(a, b, mass=self.mass, dt=self.dt, x_op=equilibrium, u_op=u0)

    def plant(self) -> LinearPlant:
        """The linearization at the equilibrium of ``operating_pressure`` (3 bar: ``PAM-v0``'s model)."""
        return self.linearize(*self.equilibrium(self.operating_pressure))

    def limits(self) -> Limits:
        """As :meth:`PAMParams.limits`: contraction 0-60 mm, pressure 0-6 bar, input 0-10 V."""
        return muscle_limits(self)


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
    linear controller runs on this env unchanged; :meth:`linearize` gives it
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

    def linearize(self, x_op: ArrayLike, u_op: ArrayLike, method: str = "analytic") -> LinearPlant:
        """The nominal model linearized at ``(x_op, u_op)``: see :meth:`PAMNonlinearParams.linearize`."""
        return self.params.linearize(x_op, u_op, method)

    def _set_simulated(self, params: PAMNonlinearParams) -> None:
        self.simulated_params = params
        self._set_simulated_plant(params.plant())  # for the output map y = x1
        a, b = params.coefficients
        area = math.pi * params.radius**2 * _PASCAL_PER_BAR
        b_mean, b_half = params._damping
        self._constants = (
            area * a, params.contraction_factor / params.rest_length, area * b, params.force_offset, params.elastic_force / params.rest_length,
            b_mean, b_half, 1.0 / params.damping_blend, params.spring, params.spring_preload, 1.0 / params.mass,
            params.regulator_gain, 1.0 / params.time_constant, params.hysteresis_force, 1.0 / params.hysteresis_length,
        )  # fmt: skip
        self._substeps = round(params.dt / params.substep)
        self._h = params.substep
        self._stroke = params.stroke

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[NDArray[np.float32], dict[str, Any]]:
        self._hysteresis = 0.0
        return super().reset(seed=seed, options=options)

    def _advance(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        # RK4 on (x, v, h) with the pressure in closed form: tau P' = K u - P is linear with u held,
        # so P at each stage is exact. Written out on floats: this loop is the env's whole cost.
        s, v, p, u, force = z[:5].tolist()  # [x, u, w, 1]: this plant has one disturbance, the external force
        aa, kl, ab, f0, kel, b_mean, b_half, inv_blend, ks, fs0, inv_m, gain, inv_tau, fh, inv_xh = self._constants
        u = 0.0 if u < 0.0 else 10.0 if u > 10.0 else u
        target = gain * u
        load = fs0 + force
        hysteresis = fh > 0.0
        q = self._hysteresis
        low, high = self._stroke
        h = self._h
        half, sixth = 0.5 * h, h / 6.0
        decay = math.exp(-half * inv_tau)  # pressure relaxation over half a sub-step
        tanh = math.tanh

        def acceleration(s: float, v: float, p: float, q: float) -> float:
            ratio = 1.0 - kl * s
            f = p * (aa * ratio * ratio - ab) - f0 - kel * s
            return ((f if f > 0.0 else 0.0) - fh * q - (b_mean + b_half * tanh(v * inv_blend)) * v - ks * s - load) * inv_m

        def hysteresis_rate(v: float, q: float) -> float:
            return v * inv_xh * (1.0 - (abs(q) if q * v > 0.0 else 0.0))

        for _ in range(self._substeps):
            p_mid = target + (p - target) * decay
            p_end = target + (p_mid - target) * decay
            a1 = acceleration(s, v, p, q)
            v2 = v + half * a1
            q1 = hysteresis_rate(v, q) if hysteresis else 0.0
            a2 = acceleration(s + half * v, v2, p_mid, q + half * q1)
            v3 = v + half * a2
            q2 = hysteresis_rate(v2, q + half * q1) if hysteresis else 0.0
            a3 = acceleration(s + half * v2, v3, p_mid, q + half * q2)
            v4 = v + h * a3
            q3 = hysteresis_rate(v3, q + half * q2) if hysteresis else 0.0
            a4 = acceleration(s + h * v3, v4, p_end, q + h * q3)
            s += sixth * (v + 2.0 * (v2 + v3) + v4)
            if hysteresis:
                q += sixth * (q1 + 2.0 * (q2 + q3) + hysteresis_rate(v4, q + h * q3))
                q = -1.0 if q < -1.0 else 1.0 if q > 1.0 else q
            v += sixth * (a1 + 2.0 * (a2 + a3) + a4)
            p = p_end
            if s < low:  # inelastic end stops
                s = low
                v = v if v > 0.0 else 0.0
            elif s > high:
                s = high
                v = v if v < 0.0 else 0.0
        self._hysteresis = q
        return np.array([s, v, p, s])
