"""The pneumatic muscle's force law and its one RK4 integrator, for one muscle (:class:`MuscleSimulator`) or N (:class:`MuscleStack`).

The model's physics lives in :class:`~pam_envs.pam_nonlinear.PAMNonlinearParams`;
this module knows only the numbers one step computes with
(:class:`MuscleCoefficients`). One substep loop, :func:`rk4_steps`, runs on
Python floats for one muscle and on numpy arrays for a batch: the same
operations in the same order, so a batched muscle equals the single one bit
for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pam_envs._arithmetic import ARRAYS, FLOATS, Arithmetic

__all__ = [
    "RK4_STABLE",
    "SCALAR_BELOW",
    "ForceLaw",
    "MuscleCoefficients",
    "MuscleSimulator",
    "MuscleStack",
    "muscle_force",
    "rk4_steps",
    "symbolic_arithmetic",
    "symbolic_step",
    "tondu_lopez",
]

Value = TypeVar("Value", float, NDArray[np.float64])

RK4_STABLE = 2.5
"""The largest ``|lambda| h`` the muscle's RK4 substep accepts (its stability region reaches 2.78 on the
real axis and 2.83 on the imaginary one: a margin for the nonlinearity)."""

SCALAR_BELOW = 48
"""A :class:`MuscleStack` of fewer muscles steps each with :meth:`MuscleSimulator.step` (faster there; the same numbers)."""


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


def tondu_lopez(
    radius: float, rest_length: float, braid_angle: float, contraction_factor: float, force_offset: float, elastic_force: float
) -> ForceLaw:
    """A fluidic muscle's :class:`ForceLaw` from its geometry (Tondu-Lopez form plus an elastic term).

    ``F = max(0, pi r0^2 P [a (1 - k eps)^2 - b] - F0 - k_el eps)``, ``eps = x / L0``,
    ``a = 3 / tan^2 alpha0``, ``b = 1 / sin^2 alpha0``, P in bar.

    Parameters
    ----------
    radius, rest_length : float
        r0 and L0 [m].
    braid_angle : float
        alpha0 [deg].
    contraction_factor : float
        k.
    force_offset, elastic_force : float
        F0 [N] and k_el [N per unit of contraction ratio].

    Returns
    -------
    ForceLaw
    """
    alpha = math.radians(braid_angle)
    a, b = 3.0 / math.tan(alpha) ** 2, 1.0 / math.sin(alpha) ** 2
    area = math.pi * radius**2 * 1e5  # per bar
    # Coefficients per metre of contraction and per bar, so the law is a few multiplications on (x, P).
    return ForceLaw(
        area * a,
        contraction_factor / rest_length,
        area * b,
        force_offset,
        elastic_force / rest_length,
    )


def muscle_force(contraction: Value, pressure: Value, law: tuple[float, float, float, float, float]) -> Value:
    """The muscle's force law, on floats or arrays (broadcast).

    ``F(x, P) = max(0, P (c_a (1 - k_r x)^2 - c_b) - F0 - k_x x)`` with the
    coefficients of ``law`` (:attr:`~pam_envs.pam_nonlinear.PAMNonlinearParams.force_law`).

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


class MuscleCoefficients(NamedTuple):
    """What one muscle's control step computes with (:meth:`~pam_envs.pam_nonlinear.PAMNonlinearParams.step_terms`).

    Attributes
    ----------
    constants : tuple of 10 floats
        Mean and half-difference of the damping, 1 / blend velocity, spring, preload, 1 / mass,
        regulator gain, 1 / time constant, hysteresis force, and the hysteresis state's rate per metre
        (1 / hysteresis length; 0 when the hysteresis force is 0, so the state stays at 0).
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


def rk4_steps(
    state: tuple[Value, Value, Value, Value],
    target: Value,
    load: Value,
    decay: Value,
    terms: Any,
    *,
    hysteretic: bool,
    arithmetic: Arithmetic = FLOATS,
) -> tuple[Value, Value, Value, Value]:
    """One control step of RK4 substeps: the muscle's one integrator, on floats or on arrays of muscles.

    The pressure lag ``tau P' = K sat(u) - P`` is linear with the input held, so
    the pressure at each stage is exact (``decay`` is its relaxation over half a
    substep); RK4 integrates contraction, velocity and, if ``hysteretic``, the
    hysteresis state; inelastic end stops act after each substep. The stages
    are written out: a helper per stage cost 8 % of the step.

    Parameters
    ----------
    state : (s, v, p, q)
        Contraction [m], velocity [m/s], pressure [bar], hysteresis state in [-1, 1].
    target : float or ndarray
        The pressure the regulator drives to [bar].
    load : float or ndarray
        Spring preload plus external force [N].
    decay : float or ndarray
        ``exp(-h / (2 tau))``.
    terms : MuscleCoefficients
        Its ``constants`` and ``law`` as floats, or as rows of arrays for a batch.
    hysteretic : bool
        Integrate the hysteresis state (with a zero hysteresis force it adds nothing: skipping it is faster).
    arithmetic : Arithmetic
        :data:`~pam_envs._arithmetic.FLOATS` (default) or :data:`~pam_envs._arithmetic.ARRAYS`.

    Returns
    -------
    (s, v, p, q)
        After the step.
    """
    s, v, p, q = state
    b_mean, b_half, inv_blend, ks, _, inv_m, _, _, fh, rate = terms.constants
    law = terms.law
    low, high = terms.stroke
    h = terms.h
    half, sixth = 0.5 * h, h / 6.0
    tanh, unit, stops = arithmetic.tanh, arithmetic.unit, arithmetic.stops
    q1 = q2 = q3 = qa = qb = qc = q  # unused without hysteresis
    for _ in range(terms.substeps):
        p_mid = target + (p - target) * decay
        p_end = target + (p_mid - target) * decay
        # Each stage's hysteresis terms in one branch: a branch per term cost 6 % of the step.
        f1 = muscle_force(s, p, law)
        if hysteretic:
            f1 = f1 - fh * q
            q1 = v * rate * (1.0 - abs(q) * (q * v > 0.0))
            qa = q + half * q1
        a1 = (f1 - (b_mean + b_half * tanh(v * inv_blend)) * v - ks * s - load) * inv_m
        v2 = v + half * a1
        s2 = s + half * v
        f2 = muscle_force(s2, p_mid, law)
        if hysteretic:
            f2 = f2 - fh * qa
            q2 = v2 * rate * (1.0 - abs(qa) * (qa * v2 > 0.0))
            qb = q + half * q2
        a2 = (f2 - (b_mean + b_half * tanh(v2 * inv_blend)) * v2 - ks * s2 - load) * inv_m
        v3 = v + half * a2
        s3 = s + half * v2
        f3 = muscle_force(s3, p_mid, law)
        if hysteretic:
            f3 = f3 - fh * qb
            q3 = v3 * rate * (1.0 - abs(qb) * (qb * v3 > 0.0))
            qc = q + h * q3
        a3 = (f3 - (b_mean + b_half * tanh(v3 * inv_blend)) * v3 - ks * s3 - load) * inv_m
        v4 = v + h * a3
        s4 = s + h * v3
        f4 = muscle_force(s4, p_end, law)
        if hysteretic:
            f4 = f4 - fh * qc
            q4 = v4 * rate * (1.0 - abs(qc) * (qc * v4 > 0.0))
            q = unit(q + sixth * (q1 + 2.0 * (q2 + q3) + q4))
        a4 = (f4 - (b_mean + b_half * tanh(v4 * inv_blend)) * v4 - ks * s4 - load) * inv_m
        s = s + sixth * (v + 2.0 * (v2 + v3) + v4)
        v = v + sixth * (a1 + 2.0 * (a2 + a3) + a4)
        p = p_end
        s, v = stops(s, v, low, high)
    return s, v, p, q


def symbolic_arithmetic() -> Arithmetic:
    """The :class:`~pam_envs._arithmetic.Arithmetic` of CasADi's symbols: the branches as ``if_else``, ``fmin`` and ``fmax``.

    Returns
    -------
    Arithmetic
    """
    import casadi as ca

    def stops(s: Any, v: Any, low: Any, high: Any) -> tuple[Any, Any]:
        return (
            ca.if_else(s < low, low, ca.if_else(s > high, high, s)),
            ca.if_else(s < low, ca.fmax(v, 0.0), ca.if_else(s > high, ca.fmin(v, 0.0), v)),
        )

    return Arithmetic(
        tanh=ca.tanh,
        unit=lambda q: ca.fmin(ca.fmax(q, -1.0), 1.0),
        excess=lambda v, low, high: ca.fmax(ca.fmax(v - high, low - v), 0.0),
        positive=lambda v: ca.fmax(v, 0.0),
        stops=stops,
        sin=ca.sin,
    )


def symbolic_step(terms: MuscleCoefficients) -> Any:
    """One control step of :func:`rk4_steps` as a CasADi function ``F(x, u, w) -> x+`` (for a nonlinear program).

    The same substeps, force law, lag and end stops as the env's own step (the branches as ``if_else``), so an
    optimizer that plans on ``F`` plans on the simulated plant itself. Needs CasADi (``pip install "pam-envs[oracle]"``).

    Parameters
    ----------
    terms : MuscleCoefficients
        The simulated muscle's (:meth:`MuscleSimulator.coefficients`).

    Returns
    -------
    casadi.Function
        Of the state ``(contraction, velocity, pressure)``, the input [V] as applied (not saturated: an optimizer
        bounds it to the valve's range, where a saturation's kink would only hide the gradient) and the external force [N].

    Raises
    ------
    ValueError
        For a muscle with hysteresis (its state is not in ``x``).
    """
    import casadi as ca

    if terms.constants[8] > 0.0:
        raise ValueError("symbolic_step models the muscle without hysteresis (hysteresis_force = 0)")
    symbolic = symbolic_arithmetic()
    x, u, w = ca.SX.sym("x", 3), ca.SX.sym("u"), ca.SX.sym("w")
    decay = math.exp(-(0.5 * terms.h) * terms.constants[7])
    # rk4_steps is typed for floats and arrays; on CasADi's symbols it runs the same operations.
    step: Any = rk4_steps
    s, v, p, _ = step((x[0], x[1], x[2], 0.0), terms.constants[6] * u, terms.constants[4] + w, decay, terms,
                      hysteretic=False, arithmetic=symbolic)  # fmt: skip
    return ca.Function("muscle_step", [x, u, w], [ca.vertcat(s, v, p)], ["x", "u", "w"], ["x_next"])


class MuscleSimulator:
    """RK4 integration of one muscle under a held input, ``dt / substep`` substeps per step (:func:`rk4_steps`).

    The loop runs on Python floats (it is the env's whole cost); the tests
    check it against SciPy's DOP853 on
    :meth:`~pam_envs.pam_nonlinear.PAMNonlinearParams.derivative`.

    Parameters
    ----------
    terms : MuscleCoefficients
        The muscle's step constants (:meth:`~pam_envs.pam_nonlinear.PAMNonlinearParams.simulator` builds it).
    """

    def __init__(self, terms: MuscleCoefficients) -> None:
        # A plain tuple: unpacking a NamedTuple 40 times a step cost 10 % of it.
        self._terms = MuscleCoefficients(terms.constants, (*terms.law,), terms.stroke, terms.voltage, terms.substeps, terms.h)
        self._hysteretic = terms.constants[8] > 0.0
        self._decay = math.exp(-(0.5 * terms.h) * terms.constants[7])  # pressure relaxation over half a substep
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
        terms = self._terms
        u_low, u_high = terms.voltage
        u = u_low if u < u_low else u_high if u > u_high else u
        # The regulator's setpoint held over the step; spring preload and external force act together.
        target, load = terms.constants[6] * u, terms.constants[4] + force
        s, v, p, self.hysteresis = rk4_steps(
            (s, v, p, self.hysteresis), target, load, self._decay, terms, hysteretic=self._hysteretic
        )
        return np.array([s, v, p, s])

    def coefficients(self) -> MuscleCoefficients:
        """What one step computes with, as :class:`MuscleStack` stacks it.

        Returns
        -------
        MuscleCoefficients
        """
        return self._terms

    def symbolic_step(self) -> Any:
        """This muscle's step as a CasADi function (:func:`symbolic_step`).

        Returns
        -------
        casadi.Function
        """
        return symbolic_step(self._terms)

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


class MuscleStack:
    """N :class:`MuscleSimulator` muscles in one numpy RK4 step (:func:`rk4_steps` on arrays), equal to each one's own step bit for bit.

    numpy's ``+ - * /`` and ``abs`` round as Python's floats do, ``tanh`` is
    the C library's as there, and a muscle without hysteresis has a zero
    hysteresis force and rate, so integrating the state for all adds exactly nothing to it.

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
        low, high, u_low, u_high = self._bounds
        u = np.where(z[3] < u_low, u_low, np.where(z[3] > u_high, u_high, z[3]))
        constants = tuple(self._constants)
        terms = MuscleCoefficients(constants, tuple(self._law), (low, high), (u_low, u_high), self._substeps, self._h)  # type: ignore[arg-type]
        hysteretic = bool((self._constants[8] > 0.0).any())
        s, v, p, self.hysteresis = rk4_steps(
            (z[0], z[1], z[2], self.hysteresis.copy()),
            constants[6] * u,
            constants[4] + z[4],
            self._decay,
            terms,
            hysteretic=hysteretic,
            arithmetic=ARRAYS,
        )
        return np.stack([s, v, p, s])
