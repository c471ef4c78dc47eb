"""The exoskeleton's elbow (``PAMExo-v0``): an antagonistic pair of DMSP-20-300 muscles on a pulley, moving a
patient's forearm and hand against gravity, with the patient's own EMG-driven torque in the loop.

The plant (:class:`ExoParams`): a flexor and an extensor muscle, each with the nonlinear muscle's force law
(:func:`~pam_envs.muscle.tondu_lopez`), regulator lag and valve, on a pulley of radius ``r``, each pre-stretched
at mid-range; the forearm, hand and cuff from Winter's anthropometric table (:data:`WINTER`); gravity; the
relaxed joint's passive stiffness and damping; inelastic end stops at the range of motion. The patient
(:class:`Patient`): a torque from a flexor and an extensor EMG envelope through activation dynamics, an
electromechanical delay and a gain scaled by the impairment, plus an optional velocity-dependent spastic
resistance; the controller does not measure it. The reference (:class:`IntentReference`) is the angle the
patient intends, from the same two EMG channels through the project's chain (agonist minus antagonist).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq

from pam_envs._arithmetic import FLOATS, Arithmetic
from pam_envs.emg import EMGChain, EMGReference
from pam_envs.muscle import ForceLaw, muscle_force, tondu_lopez
from pam_envs.pam_nonlinear import PAMNonlinearParams
from pam_envs.plant import Limits, LinearPlant, Tuning, Weights, check_interval, check_positive
from pam_envs.references import ReferenceGenerator, ReferenceSpec
from pam_envs.signals import make_reference
from pam_envs.tracking import TrackingEnv, resolve_params

__all__ = [
    "INTENT_REST",
    "PRESETS",
    "WINTER",
    "ExoParams",
    "ExoSimulator",
    "IntentReference",
    "PAMExoEnv",
    "Patient",
    "Segment",
    "intent",
]

_MUSCLE = PAMNonlinearParams()
_DEG = math.pi / 180.0
INTENT_REST = 40.0
"""The angle a patient intends with both muscles relaxed [deg] (:class:`IntentReference`'s default)."""


class Segment(NamedTuple):
    """A body segment's row of an anthropometric table, as fractions.

    Attributes
    ----------
    mass : float
        Segment mass / body mass.
    centre : float
        Centre of mass from the proximal end / segment length.
    gyration : float
        Radius of gyration about the centre of mass / segment length.
    length : float
        Segment length / body height.
    """

    mass: float
    centre: float
    gyration: float
    length: float


WINTER: dict[str, Segment] = {
    "forearm": Segment(0.016, 0.430, 0.303, 0.146),
    "hand": Segment(0.006, 0.506, 0.297, 0.108),
}
"""Forearm (elbow to wrist axis) and hand (wrist axis to the second knuckle of the middle finger): D. A. Winter,
*Biomechanics and Motor Control of Human Movement*, 4th ed., Wiley 2009, Table 4.1 (masses, centres of mass,
radii of gyration, after Dempster 1955) and Figure 4.1 (segment lengths as fractions of height, after Drillis
and Contini 1966)."""


class JointTerms(NamedTuple):
    """What one evaluation of the joint's torques computes with (:attr:`ExoParams.joint_terms`), as plain floats.

    Attributes
    ----------
    pulley_radius, mid_angle, pretension : float
        r [m], the angle of equal contractions [rad], each muscle's contraction there [m].
    law : tuple of 5 floats
        The muscles' force law (:func:`~pam_envs.muscle.muscle_force`'s ``law``).
    gravity_moment : float
        ``m g l`` [N m].
    passive_stiffness, passive_rest, joint_damping : float
        [N m/rad], [rad], [N m s/rad] (the relaxed joint's and the muscles' damping).
    spasticity, spasticity_threshold : float
        [N m s/rad], [rad/s].
    """

    pulley_radius: float
    mid_angle: float
    pretension: float
    law: tuple[float, float, float, float, float]
    gravity_moment: float
    passive_stiffness: float
    passive_rest: float
    joint_damping: float
    spasticity: float
    spasticity_threshold: float


def muscle_pull(angle: Any, flexor: Any, extensor: Any, terms: JointTerms) -> Any:
    """The two muscles' torque ``r (F(x_f, P_f) - F(x_e, P_e))``.

    Parameters
    ----------
    angle : float
        [rad].
    flexor, extensor : float
        Pressures [bar].
    terms : JointTerms

    Returns
    -------
    float
        [N m], positive flexing.
    """
    r = terms.pulley_radius
    shift = r * (angle - terms.mid_angle)
    law = terms.law
    return r * (muscle_force(terms.pretension + shift, flexor, law) - muscle_force(terms.pretension - shift, extensor, law))


def spastic_resistance(speed: Any, spasticity: float, threshold: float, arithmetic: Arithmetic = FLOATS) -> Any:
    """The spastic resistance to an extension faster than a threshold: ``spasticity * max(0, -speed - threshold)``.

    Parameters
    ----------
    speed : float
        Joint speed [rad/s], negative extending.
    spasticity : float
        [N m s/rad].
    threshold : float
        [rad/s].
    arithmetic : Arithmetic
        On Python floats (default), or on CasADi's symbols (:meth:`ExoSimulator.symbolic_step`).

    Returns
    -------
    float
        [N m], positive flexing.
    """
    return spasticity * arithmetic.positive(-speed - threshold)


def joint_torque(angle: Any, speed: Any, flexor: Any, extensor: Any, terms: JointTerms, arithmetic: Arithmetic = FLOATS) -> Any:
    """Every torque on the joint but the patient's voluntary one [N m]: the one torque balance of the model and the integrator.

    The muscles' pull, gravity, the relaxed joint's spring, the joint's damping and the spastic resistance to fast
    extension (:meth:`Patient.spastic_torque`).

    Parameters
    ----------
    angle, speed : float
        [rad], [rad/s].
    flexor, extensor : float
        Pressures [bar].
    terms : JointTerms
    arithmetic : Arithmetic
        On Python floats (default), or on CasADi's symbols (:meth:`ExoSimulator.symbolic_step`).

    Returns
    -------
    float
        [N m], positive flexing.
    """
    return (
        muscle_pull(angle, flexor, extensor, terms)
        - terms.gravity_moment * arithmetic.sin(angle)
        - terms.passive_stiffness * (angle - terms.passive_rest)
        - terms.joint_damping * speed
        + spastic_resistance(speed, terms.spasticity, terms.spasticity_threshold, arithmetic)
    )


@dataclass(frozen=True)
class ExoParams:
    """A one-degree-of-freedom elbow exoskeleton driven by two DMSP-20-300 muscles, with its wearer's forearm.

    Angles are elbow flexion from full extension (0 rad); the upper arm hangs vertically, so gravity pulls the
    forearm towards extension with ``m g l sin(theta)``. The flexor's contraction grows with the angle, the
    extensor's shrinks: ``x_f = x0 + r (theta - theta_mid)``, ``x_e = x0 - r (theta - theta_mid)``. Dynamics::

        I theta'' = r (F(x_f, P_f) - F(x_e, P_e)) - 2 b_m r^2 theta'     (the exoskeleton's torque on the arm)
                    - m g l sin(theta) - k_p (theta - theta_p) - b_p theta'  (gravity, the relaxed joint)
                    + tau_patient                                      (voluntary and spastic; unmeasured)
        tau P_i' = K sat(u_i, 0, 10) - P_i,   i = f, e

    with the nonlinear muscle's force law ``F`` (:func:`~pam_envs.muscle.tondu_lopez`) and inelastic end stops.

    Every number and its source:

    - Muscles, regulators, valves: the nonlinear muscle's (:class:`~pam_envs.PAMNonlinearParams`: FESTO's
      DMSP-20-300 data sheet and its fitted force law), 0-10 V onto 0-6 bar, tau 80 ms.
    - ``pulley_radius`` 22 mm: the issue's 20-25 mm, so that the 140-degree range takes 54 mm of each
      muscle's 75 mm stroke.
    - ``pretension`` 30 mm: each muscle's contraction at mid-range; both stay between 3 and 57 mm of
      contraction over the whole range, so neither reaches its end of stroke.
    - ``body_mass`` 75 kg, ``body_height`` 1.75 m: an adult; segments from :data:`WINTER`.
    - ``cuff_mass`` 0.3 kg at ``cuff_distance`` 0.15 m from the elbow: assumed (a forearm cuff with its strap).
    - ``passive_stiffness`` 1 N m/rad about ``passive_rest`` 70 deg, ``passive_damping`` 0.2 N m s/rad:
      assumed, of the order measured on the relaxed elbow (MacKay et al., J. Biomech. 19(3), 1986, who also
      report both rising with flexion, which this model leaves out).
    - ``muscle_damping`` 100 N s/m per muscle: assumed (the braid's friction).
    - ``range_of_motion`` 0-140 deg: the elbow's flexion range; the end stops sit there.
    - ``angle_bounds`` 5-135 deg: the constraint, 5 deg inside each stop (a rehabilitation range).
    - ``speed_limit`` 90 deg/s: the issue's rehabilitation limit.
    - ``torque_limit`` 6 N m: the interaction torque's bound; assumed, about twice the forearm and hand's
      gravity torque at 90 deg (3.3 N m).
    - ``reference_range`` 15-125 deg and ``reference_max_rate`` 60 deg/s: inside the bounds.

    Parameters
    ----------
    radius, rest_length, braid_angle, contraction_factor, force_offset, elastic_force : float
        Each muscle's force law, as :class:`~pam_envs.PAMNonlinearParams`.
    time_constant, regulator_gain : float
        Each pressure regulator's lag [s] and gain [bar/V].
    pulley_radius : float
        r [m].
    pretension : float
        Each muscle's contraction at mid-range x0 [m].
    body_mass, body_height : float
        The wearer [kg], [m].
    cuff_mass, cuff_distance : float
        The cuff [kg] and its distance from the elbow [m].
    passive_stiffness, passive_rest, passive_damping : float
        The relaxed joint: k_p [N m/rad], theta_p [deg], b_p [N m s/rad].
    muscle_damping : float
        b_m per muscle [N s/m].
    gravity : float
        [m/s^2].
    range_of_motion : (float, float)
        End stops [deg]; the muscles' geometry is centred on their middle.
    angle_bounds : (float, float)
        The monitored range [deg].
    speed_limit : float
        Largest joint speed [deg/s].
    pressure_bounds : (float, float)
        [bar].
    torque_limit : float
        Largest interaction torque [N m].
    voltage_bounds : (float, float)
        Each valve's range [V].
    voltage_rate_limit : float or None
        [V/s], per valve.
    operating_angle, operating_pressure : float
        Where ``plant()`` linearizes: the angle [deg] and the mean pressure of the two muscles (the
        co-contraction) [bar].
    patient : Patient
        The wearer's own torque.
    substep, dt, duration : float
        RK4 step, control step, episode [s].
    reference_range_deg : (float, float)
        The references' span [deg] (``reference_range`` in rad).
    reference_max_rate_deg : float
        The references' largest rate [deg/s].
    disturbance_range : (float, float)
        Span of a random external torque [N m] (``disturbance=`` option), added to the patient's.
    tuning : Tuning
        LQR's and MPC's weights (Bryson's rule: 2 deg, 90 deg/s, 3 bar, 5 V) and the offset-free
        controllers' disturbance model (the patient's torque enters as a load).

    Raises
    ------
    ValueError
        For a field out of its range (the message names it), a muscle whose stroke the range of motion
        leaves, or a ``dt`` that is not a whole number of substeps.
    """

    radius: float = _MUSCLE.radius
    rest_length: float = _MUSCLE.rest_length
    braid_angle: float = _MUSCLE.braid_angle
    contraction_factor: float = _MUSCLE.contraction_factor
    force_offset: float = _MUSCLE.force_offset
    elastic_force: float = _MUSCLE.elastic_force
    time_constant: float = _MUSCLE.time_constant
    regulator_gain: float = _MUSCLE.regulator_gain
    pulley_radius: float = 0.022
    pretension: float = 0.030
    body_mass: float = 75.0
    body_height: float = 1.75
    cuff_mass: float = 0.3
    cuff_distance: float = 0.15
    passive_stiffness: float = 1.0
    passive_rest: float = 70.0
    passive_damping: float = 0.2
    muscle_damping: float = 100.0
    gravity: float = 9.81
    range_of_motion: tuple[float, float] = (0.0, 140.0)
    angle_bounds: tuple[float, float] = (5.0, 135.0)
    speed_limit: float = 90.0
    pressure_bounds: tuple[float, float] = (0.0, 6.0)
    torque_limit: float = 6.0
    voltage_bounds: tuple[float, float] = _MUSCLE.voltage_bounds
    voltage_rate_limit: float | None = _MUSCLE.voltage_rate_limit
    operating_angle: float = 70.0
    operating_pressure: float = 3.0
    patient: Patient = field(default_factory=lambda: Patient())
    substep: float = 0.001
    dt: float = 0.01
    duration: float = 10.0
    reference_range_deg: tuple[float, float] = (15.0, 125.0)
    reference_max_rate_deg: float = 60.0
    disturbance_range: tuple[float, float] = (-1.0, 1.0)
    tuning: Tuning = field(
        default_factory=lambda: Tuning(
            # Bryson-style: 2 deg of angle error, 90 deg/s of speed, 3 bar, 5 V.
            lqr=Weights(state=(1 / (2 * _DEG) ** 2, 1 / (90 * _DEG) ** 2, 1 / 9.0, 1 / 9.0), input=(1 / 25.0, 1 / 25.0)),
            mpc=Weights(state=(1 / (2 * _DEG) ** 2, 1 / (90 * _DEG) ** 2, 1 / 9.0, 1 / 9.0), input=(1 / 25.0, 1 / 25.0)),
            disturbance_model="load",
            # The angle alone cannot tell the co-contraction (the two pressures' sum) from rest; the
            # pressures' model is exact (a linear lag), so measuring them adds no offset.
            measured=("angle", "flexor_pressure", "extensor_pressure"),
        )
    )

    uncertain_fields: ClassVar[tuple[str, ...]] = (
        "force_offset",
        "elastic_force",
        "time_constant",
        "regulator_gain",
        "body_mass",
        "cuff_mass",
        "passive_stiffness",
        "passive_damping",
        "muscle_damping",
    )

    def __post_init__(self) -> None:
        if isinstance(self.patient, dict):  # a saved env spec holds it as a dict (EnvSpec.to_json: dataclasses.asdict)
            object.__setattr__(self, "patient", Patient(**self.patient))
        if not isinstance(self.patient, Patient):
            raise TypeError(f"ExoParams.patient must be a Patient, got {type(self.patient).__name__} {self.patient!r}")
        check_positive(
            self, "radius", "rest_length", "braid_angle", "contraction_factor", "time_constant", "regulator_gain",
            "pulley_radius", "pretension", "body_mass", "body_height", "cuff_distance", "speed_limit", "torque_limit",
            "operating_pressure", "substep", "dt", "duration", "reference_max_rate_deg",
        )  # fmt: skip
        for name in (
            "force_offset",
            "elastic_force",
            "cuff_mass",
            "passive_stiffness",
            "passive_damping",
            "muscle_damping",
            "gravity",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"ExoParams.{name} must be a finite number >= 0, got {value!r}")
        check_interval(self, "range_of_motion", "angle_bounds", "pressure_bounds", "voltage_bounds", "reference_range_deg")
        check_interval(self, "disturbance_range")
        low, high = self.range_of_motion
        if not (low <= self.angle_bounds[0] and self.angle_bounds[1] <= high):
            raise ValueError(
                f"ExoParams.angle_bounds {self.angle_bounds} must lie inside the range of motion {self.range_of_motion} deg"
            )
        if not (self.angle_bounds[0] <= self.reference_range_deg[0] and self.reference_range_deg[1] <= self.angle_bounds[1]):
            raise ValueError(
                f"ExoParams.reference_range_deg {self.reference_range_deg} must lie inside the angle bounds {self.angle_bounds} deg"
            )
        if not low <= self.operating_angle <= high:
            raise ValueError(
                f"ExoParams.operating_angle {self.operating_angle} deg lies outside the range of motion {self.range_of_motion}"
            )
        travel = self.pulley_radius * (high - low) * _DEG / 2
        stroke = _MUSCLE.stroke[1]
        if not (self.pretension - travel >= 0.0 and self.pretension + travel <= stroke):
            raise ValueError(
                f"ExoParams: over the range of motion each muscle's contraction spans {1e3 * (self.pretension - travel):.1f} to "
                f"{1e3 * (self.pretension + travel):.1f} mm, outside its stroke of 0 to {1e3 * stroke:.0f} mm; change `pretension` "
                "or `pulley_radius`"
            )
        substeps = self.dt / self.substep
        if abs(substeps - round(substeps)) > 1e-9 * substeps:
            raise ValueError(f"ExoParams.dt ({self.dt}) must be a whole number of substeps ({self.substep}); change `substep`")

    # ----------------------------------------------------------------- body and muscles
    @property
    def force_law(self) -> ForceLaw:
        """Each muscle's :class:`~pam_envs.muscle.ForceLaw`."""
        return tondu_lopez(
            self.radius, self.rest_length, self.braid_angle, self.contraction_factor, self.force_offset, self.elastic_force
        )

    @property
    def body(self) -> tuple[float, float, float]:
        """``(mass [kg], m l [kg m], inertia about the elbow [kg m^2])`` of forearm, hand and cuff (:data:`WINTER`)."""
        forearm, hand = WINTER["forearm"], WINTER["hand"]
        length = forearm.length * self.body_height
        parts = [  # (mass, centre of mass from the elbow, radius of gyration about it)
            (forearm.mass * self.body_mass, forearm.centre * length, forearm.gyration * length),
            (
                hand.mass * self.body_mass,
                length + hand.centre * hand.length * self.body_height,
                hand.gyration * hand.length * self.body_height,
            ),
            (self.cuff_mass, self.cuff_distance, 0.0),
        ]
        mass = sum(m for m, _, _ in parts)
        moment = sum(m * d for m, d, _ in parts)
        inertia = sum(m * (d * d + k * k) for m, d, k in parts)
        return mass, moment, inertia

    @property
    def inertia(self) -> float:
        """The moment of inertia about the elbow [kg m^2]."""
        return self.body[2]

    @property
    def gravity_moment(self) -> float:
        """``m g l`` [N m]: the gravity torque with the forearm horizontal."""
        return self.body[1] * self.gravity

    @property
    def disturbance_bound(self) -> tuple[float]:
        """The bound on the linear model's unmeasured disturbance, the patient's torque [N m]: ``robust-mpc`` tightens for it.

        :meth:`Patient.torque_bound` at the speed limit.
        """
        return (self.patient.torque_bound(self.speed_limit),)

    @property
    def max_pressure(self) -> float:
        """The regulators' largest pressure ``K u_max`` [bar]."""
        return self.regulator_gain * self.voltage_bounds[1]

    @property
    def reference_range(self) -> tuple[float, float]:
        """The references' span [rad]."""
        return self.reference_range_deg[0] * _DEG, self.reference_range_deg[1] * _DEG

    @property
    def reference_max_rate(self) -> float:
        """[rad/s]."""
        return self.reference_max_rate_deg * _DEG

    @property
    def stops(self) -> tuple[float, float]:
        """The end stops [rad]."""
        return self.range_of_motion[0] * _DEG, self.range_of_motion[1] * _DEG

    @property
    def mid_angle(self) -> float:
        """The angle where both muscles have contracted by ``pretension`` [rad]."""
        return 0.5 * (self.stops[0] + self.stops[1])

    def contractions(self, angle: float) -> tuple[float, float]:
        """The two muscles' contractions at an angle.

        Parameters
        ----------
        angle : float
            [rad].

        Returns
        -------
        (float, float)
            ``(x_f, x_e)`` [m].
        """
        shift = self.pulley_radius * (angle - self.mid_angle)
        return self.pretension + shift, self.pretension - shift

    def muscle_torque(self, angle: float, flexor: float, extensor: float) -> float:
        """The muscles' static torque ``r (F_f - F_e)``.

        Parameters
        ----------
        angle : float
            [rad].
        flexor, extensor : float
            Pressures [bar].

        Returns
        -------
        float
            [N m], positive flexing.
        """
        return muscle_pull(angle, flexor, extensor, self.joint_terms)

    def static_torque(self, angle: float, flexor: float, extensor: float) -> float:
        """Every torque on the joint at rest: muscles, gravity and the relaxed joint's spring.

        Parameters
        ----------
        angle : float
            [rad].
        flexor, extensor : float
            Pressures [bar].

        Returns
        -------
        float
            [N m]; zero at an equilibrium.
        """
        return joint_torque(angle, 0.0, flexor, extensor, self.joint_terms)

    @property
    def joint_damping(self) -> float:
        """The joint's viscous damping, the relaxed joint's plus the muscles' ``2 b_m r^2`` [N m s/rad]."""
        return self.passive_damping + 2.0 * self.muscle_damping * self.pulley_radius**2

    @property
    def joint_terms(self) -> JointTerms:
        """The numbers :func:`joint_torque` computes with."""
        patient = self.patient
        return JointTerms(
            self.pulley_radius,
            self.mid_angle,
            self.pretension,
            (*self.force_law,),
            self.gravity_moment,
            self.passive_stiffness,
            self.passive_rest * _DEG,
            self.joint_damping,
            patient.spasticity,
            patient.spasticity_threshold * _DEG,
        )

    def interaction_torque(self, state: Sequence[float]) -> float:
        """The exoskeleton's torque on the arm [N m]: the muscles' pull and their damping (a massless frame).

        Parameters
        ----------
        state : sequence of 4 floats
            (angle [rad], speed [rad/s], flexor pressure [bar], extensor pressure [bar]).

        Returns
        -------
        float
            [N m], positive flexing.
        """
        angle, speed, flexor, extensor = (float(v) for v in state[:4])
        return self.arm_torque(angle, speed, flexor, extensor)

    def arm_torque(self, angle: Any, speed: Any, flexor: Any, extensor: Any) -> Any:
        """:meth:`interaction_torque` on separate values: Python floats or CasADi's symbols (the oracle's NLP).

        Parameters
        ----------
        angle, speed : float
            [rad], [rad/s].
        flexor, extensor : float
            Pressures [bar].

        Returns
        -------
        float
            [N m], positive flexing.
        """
        return muscle_pull(angle, flexor, extensor, self.joint_terms) - 2.0 * self.muscle_damping * self.pulley_radius**2 * speed

    def derivative(self, state: ArrayLike, u: ArrayLike, torque: float = 0.0) -> NDArray[np.float64]:
        """The model ``(theta', omega', P_f', P_e')`` (the end stops aside).

        Parameters
        ----------
        state : array_like, shape (4,)
            (angle [rad], speed [rad/s], flexor and extensor pressure [bar]).
        u : array_like, shape (2,)
            Valve setpoints [V], saturated to ``voltage_bounds``.
        torque : float
            The patient's voluntary torque [N m] (the spastic part is computed here from the speed).

        Returns
        -------
        ndarray, shape (4,)
        """
        angle, speed, flexor, extensor = (float(v) for v in np.asarray(state, dtype=np.float64))
        low, high = self.voltage_bounds
        u_f, u_e = (min(max(float(v), low), high) for v in np.asarray(u, dtype=np.float64).reshape(2))
        total = joint_torque(angle, speed, flexor, extensor, self.joint_terms) + torque
        k, tau = self.regulator_gain, self.time_constant
        return np.array([speed, total / self.inertia, (k * u_f - flexor) / tau, (k * u_e - extensor) / tau])

    # ----------------------------------------------------------------- statics and the local model
    def stiffness(self, angle: float, flexor: float, extensor: float) -> float:
        """The joint's static stiffness ``-d(static torque)/d theta`` [N m/rad], analytic.

        Muscles ``-r^2 (dF_f/dx + dF_e/dx)`` (0 for a slack one), gravity ``m g l cos(theta)``, the relaxed
        joint ``k_p``. It rises with both pressures: the co-contraction of an antagonistic pair.

        Parameters
        ----------
        angle : float
            [rad].
        flexor, extensor : float
            Pressures [bar].

        Returns
        -------
        float
            [N m/rad].
        """
        law = self.force_law
        r = self.pulley_radius
        muscles = 0.0
        for x, pressure in zip(self.contractions(angle), (flexor, extensor)):
            if muscle_force(x, pressure, law) > 0.0:
                ratio = 1.0 - law.contraction_gain * x
                muscles += 2.0 * pressure * law.active_area * law.contraction_gain * ratio + law.elastic
        return r * r * muscles + self.gravity_moment * math.cos(angle) + self.passive_stiffness

    def torque_gains(self, angle: float, flexor: float, extensor: float) -> tuple[float, float]:
        """How the muscles' torque changes with each pressure (0 for a slack muscle).

        Parameters
        ----------
        angle : float
            [rad].
        flexor, extensor : float
            Pressures [bar].

        Returns
        -------
        (float, float)
            ``(d tau/d P_f, d tau/d P_e)`` [N m/bar].
        """
        law = self.force_law
        gains = []
        for x, pressure in zip(self.contractions(angle), (flexor, extensor)):
            ratio = 1.0 - law.contraction_gain * x
            gains.append(law.active_area * ratio * ratio - law.passive_area if muscle_force(x, pressure, law) > 0.0 else 0.0)
        return self.pulley_radius * gains[0], -self.pulley_radius * gains[1]

    def equilibrium(self, flexor: float, extensor: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The static equilibrium at two pressures: where the static torque vanishes (or an end stop).

        Parameters
        ----------
        flexor, extensor : float
            Pressures [bar] in ``[0, K u_max]``.

        Returns
        -------
        x : ndarray, shape (4,)
            (angle [rad], 0, flexor, extensor).
        u : ndarray, shape (2,)
            The valve setpoints that hold those pressures [V].

        Raises
        ------
        ValueError
            For a pressure outside the regulators' range, or pressures with several equilibria in the range.
        """
        for name, pressure in (("flexor", flexor), ("extensor", extensor)):
            if not 0.0 <= pressure <= self.max_pressure:
                raise ValueError(
                    f"{name} pressure {pressure} bar lies outside the regulators' range [0, {self.max_pressure}] bar"
                )
        low, high = self.stops
        grid = np.linspace(low, high, 281)
        torque = np.array([self.static_torque(a, flexor, extensor) for a in grid])
        if torque[0] <= 0.0:
            angle = low
        elif torque[-1] >= 0.0:
            angle = high
        else:
            falls = np.flatnonzero((torque[:-1] > 0.0) & (torque[1:] <= 0.0))
            if falls.size != 1:
                raise ValueError(f"pressures {flexor}, {extensor} bar hold the arm at {falls.size} stable angles; give others")
            i = int(falls[0])
            angle = brentq(lambda a: self.static_torque(a, flexor, extensor), grid[i], grid[i + 1], xtol=1e-14)
        k = self.regulator_gain
        return np.array([angle, 0.0, flexor, extensor]), np.array([flexor / k, extensor / k])

    def pressures_at(self, angle: float, mean_pressure: float) -> tuple[float, float]:
        """The pressures that hold the arm still at an angle with a given co-contraction ``(P_f + P_e) / 2``.

        The force law is affine in the pressure where a muscle is taut, so the balance ``static torque = 0``
        and the mean fix both pressures in closed form.

        Parameters
        ----------
        angle : float
            [rad].
        mean_pressure : float
            [bar].

        Returns
        -------
        (float, float)
            Flexor and extensor pressure [bar].

        Raises
        ------
        ValueError
            If no pair of taut muscles within the regulators' range holds that angle with that mean.
        """
        law = self.force_law
        x_f, x_e = self.contractions(angle)

        def terms(x: float) -> tuple[float, float]:  # F = P alpha - beta where taut
            ratio = 1.0 - law.contraction_gain * x
            return law.active_area * ratio * ratio - law.passive_area, law.offset + law.elastic * x

        (a_f, b_f), (a_e, b_e) = terms(x_f), terms(x_e)
        needed = (
            self.gravity_moment * math.sin(angle) + self.passive_stiffness * (angle - self.passive_rest * _DEG)
        ) / self.pulley_radius
        # a_f P_f - b_f - (a_e P_e - b_e) = needed,  P_f + P_e = 2 mean
        flexor = (needed + b_f - b_e + a_e * 2.0 * mean_pressure) / (a_f + a_e)
        extensor = 2.0 * mean_pressure - flexor
        taut = flexor * a_f - b_f > 0.0 and extensor * a_e - b_e > 0.0
        if not (taut and 0.0 <= flexor <= self.max_pressure and 0.0 <= extensor <= self.max_pressure):
            raise ValueError(
                f"no pair of taut muscles in [0, {self.max_pressure}] bar holds {angle / _DEG:.4g} deg with a mean pressure of "
                f"{mean_pressure} bar (it would take {flexor:.3g} and {extensor:.3g} bar); choose another mean pressure"
            )
        return flexor, extensor

    def rest_point(self, angle: float, mean_pressure: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The state and valve setpoints that hold the arm still at an angle with a co-contraction.

        Parameters
        ----------
        angle : float
            [deg].
        mean_pressure : float
            ``(P_f + P_e) / 2`` [bar].

        Returns
        -------
        x : ndarray, shape (4,)
            (angle [rad], 0, flexor pressure, extensor pressure).
        u : ndarray, shape (2,)
            [V].

        Raises
        ------
        ValueError
            As :meth:`pressures_at`.
        """
        theta = float(angle) * _DEG
        flexor, extensor = self.pressures_at(theta, mean_pressure)
        k = self.regulator_gain
        return np.array([theta, 0.0, flexor, extensor]), np.array([flexor / k, extensor / k])

    @property
    def state_range(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The box the model is valid in, ``(low, high)`` over the state: the end stops and ``[0, K u_max]`` bar."""
        low, high = self.stops
        return np.array([low, -np.inf, 0.0, 0.0]), np.array([high, np.inf, self.max_pressure, self.max_pressure])

    def jacobians(self, state: ArrayLike, u: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(df/dx, df/du)`` of :meth:`derivative`, analytic.

        Parameters
        ----------
        state : array_like, shape (4,)
        u : array_like, shape (2,)
            [V] (the valves' gain does not depend on it inside their range).

        Returns
        -------
        a : ndarray, shape (4, 4)
        b : ndarray, shape (4, 2)
        """
        theta, speed, flexor, extensor = (float(v) for v in np.asarray(state, dtype=np.float64))
        inertia, tau, k = self.inertia, self.time_constant, self.regulator_gain
        g_f, g_e = self.torque_gains(theta, flexor, extensor)
        patient = self.patient
        # The spastic resistance acts above a threshold extension speed, with slope -spasticity in the speed.
        spastic = patient.spasticity if -speed > patient.spasticity_threshold * _DEG else 0.0
        a = np.array(
            [
                [0.0, 1.0, 0.0, 0.0],
                [
                    -self.stiffness(theta, flexor, extensor) / inertia,
                    -(self.joint_damping + spastic) / inertia,
                    g_f / inertia,
                    g_e / inertia,
                ],
                [0.0, 0.0, -1.0 / tau, 0.0],
                [0.0, 0.0, 0.0, -1.0 / tau],
            ]
        )
        b = np.array([[0.0, 0.0], [0.0, 0.0], [k / tau, 0.0], [0.0, k / tau]])
        return a, b

    def linearize(self, x_op: ArrayLike, u_op: ArrayLike) -> LinearPlant:
        """The local linear model at a state and valve setpoints, as :meth:`PAMNonlinearParams.linearize` writes it.

        Away from an equilibrium the first-order model ``x' = f0 + A (x - x0) + B (u - u0)`` has a drift
        ``f0``; the plant writes it as ``A (x - x_op) + B (u - u0)`` with ``x_op = x0 - A^-1 f0``, the local
        model's own equilibrium (adaptive MPC re-linearizes so at every step), taken at the valve setpoints
        ``u_op`` of the nominal co-contraction (``operating_pressure``, the setpoints' difference kept): two
        valves and one angle leave the co-contraction free, and a controller's targets stay near ``u_op``.
        :meth:`rest_point` gives the equilibrium of an angle and a co-contraction.

        Parameters
        ----------
        x_op : array_like, shape (4,)
            (angle [rad], speed [rad/s], flexor and extensor pressure [bar]).
        u_op : array_like, shape (2,)
            Valve setpoints [V].

        Returns
        -------
        LinearPlant
            States (angle, speed, flexor pressure, extensor pressure), inputs the two valves, output the angle,
            disturbance the patient's torque [N m].

        Raises
        ------
        ValueError
            For a point that is not finite or lies outside :attr:`state_range` and the valves' range.
        """
        x0 = np.asarray(x_op, dtype=np.float64).reshape(-1)
        u0 = np.asarray(u_op, dtype=np.float64).reshape(-1)
        if x0.shape != (4,) or u0.shape != (2,) or not (np.all(np.isfinite(x0)) and np.all(np.isfinite(u0))):
            raise ValueError(
                f"linearize needs a finite state (angle, speed, flexor and extensor pressure) and two valve setpoints, got "
                f"x_op={x0.tolist()}, u_op={u0.tolist()}"
            )
        low, high = self.state_range
        tolerance = 1e-9
        if (
            np.any(x0 < low - tolerance)
            or np.any(x0 > high + tolerance)
            or np.any(u0 < self.voltage_bounds[0] - tolerance)
            or np.any(u0 > self.voltage_bounds[1] + tolerance)
        ):
            raise ValueError(
                f"cannot linearize outside the model's range: x_op={x0.tolist()} within {low.tolist()} .. {high.tolist()}, "
                f"u_op={u0.tolist()} within {list(self.voltage_bounds)} V"
            )
        a, b = self.jacobians(x0, u0)
        drift = self.derivative(x0, u0)
        # The same affine model about the valve setpoints of the nominal co-contraction (their difference kept):
        # a controller's steady-state targets, the least change of these setpoints, then keep the muscles'
        # co-contraction at operating_pressure instead of wherever the last input left it.
        u_ref = u0 + (self.operating_pressure / self.regulator_gain - float(np.mean(u0)))
        equilibrium = x0 + np.linalg.solve(a, b @ (u0 - u_ref) - drift)
        return LinearPlant(
            a=a,
            b=b,
            c=np.array([[1.0, 0.0, 0.0, 0.0]]),
            d=np.zeros((1, 2)),
            e=np.array([[0.0], [1.0 / self.inertia], [0.0], [0.0]]),
            dt=self.dt,
            x_op=equilibrium,
            u_op=u_ref,
            state_names=("angle", "speed", "flexor_pressure", "extensor_pressure"),
            state_units=("rad", "rad/s", "bar", "bar"),
            input_names=("flexor_valve", "extensor_valve"),
            input_units=("V", "V"),
            output_names=("angle",),
            output_units=("rad",),
            disturbance_names=("patient_torque",),
            disturbance_units=("N m",),
        )

    def plant(self) -> LinearPlant:
        """The nominal linear model controllers are given.

        Returns
        -------
        LinearPlant
            :meth:`linearize` at the :meth:`rest_point` of ``operating_angle`` with ``operating_pressure``.
        """
        return self.linearize(*self.rest_point(self.operating_angle, self.operating_pressure))

    def limits(self) -> Limits:
        """The monitored bounds and the valves' range.

        Returns
        -------
        Limits
            Angle (``angle_bounds``), speed, both pressures; both valves 0-10 V (hard) and their rate.
        """
        rate = math.inf if self.voltage_rate_limit is None else self.voltage_rate_limit
        speed = self.speed_limit * _DEG
        p_low, p_high = self.pressure_bounds
        return Limits(
            input_names=("flexor_valve", "extensor_valve"),
            input_lower=np.array([self.voltage_bounds[0]] * 2),
            input_upper=np.array([self.voltage_bounds[1]] * 2),
            state_names=("angle", "speed", "flexor_pressure", "extensor_pressure"),
            state_lower=np.array([self.angle_bounds[0] * _DEG, -speed, p_low, p_low]),
            state_upper=np.array([self.angle_bounds[1] * _DEG, speed, p_high, p_high]),
            input_rate=np.array([rate, rate]),
        )

    def simulator(self) -> ExoSimulator:
        """The true plant's simulator.

        Returns
        -------
        ExoSimulator
            RK4 on :meth:`derivative`'s model, with the end stops.
        """
        return ExoSimulator(self)


@dataclass(frozen=True)
class Patient:
    """The wearer's own torque: EMG-driven and impaired, with an optional spastic resistance.

    From a flexor and an extensor EMG envelope ``e_f, e_e`` (normalized, in [0, 1]) delayed by the
    electromechanical delay, first-order activation dynamics (faster rising than falling) give ``a_f, a_e``;
    the voluntary torque is ``impairment * gain * (a_f - a_e)``. The spastic resistance opposes the stretch of
    the elbow's flexors above a threshold speed: ``spasticity * max(0, -omega - threshold)`` (in flexion).

    Parameters
    ----------
    impairment : float
        In [0, 1]: 0 a passive arm, 1 a healthy one.
    gain : float
        A healthy arm's torque at full activation difference [N m]. 4 N m by default, the order of the forearm's
        gravity torque: the envelopes are normalized to the task's largest activity, not to a maximal voluntary
        contraction (which would give 50-70 N m at the elbow), so this is a task gain, assumed.
    delay : float
        Electromechanical delay [s]: 60 ms, the project's EMG chain's (40-100 ms are reported).
    activation_time, deactivation_time : float
        Activation dynamics' time constants [s]: 15 and 50 ms, OpenSim's Thelen (2003) muscle defaults.
    spasticity : float
        Velocity gain of the spastic resistance [N m s/rad] (0: none).
    spasticity_threshold : float
        Extension speed above which it acts [deg/s].

    Raises
    ------
    ValueError
        For a value out of its range.
    """

    impairment: float = 0.5
    gain: float = 4.0
    delay: float = 0.06
    activation_time: float = 0.015
    deactivation_time: float = 0.05
    spasticity: float = 0.0
    spasticity_threshold: float = 30.0

    def __post_init__(self) -> None:
        if not (isinstance(self.impairment, (int, float)) and 0.0 <= self.impairment <= 1.0):
            raise ValueError(f"Patient.impairment must be in [0, 1] (0 passive, 1 healthy), got {self.impairment!r}")
        check_positive(self, "activation_time", "deactivation_time")
        for name in ("gain", "delay", "spasticity", "spasticity_threshold"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"Patient.{name} must be a finite number >= 0, got {value!r}")

    def spastic_torque(self, speed: float) -> float:
        """The spastic resistance at a joint speed.

        Parameters
        ----------
        speed : float
            [rad/s], negative extending.

        Returns
        -------
        float
            [N m], positive flexing (against a fast extension), 0 below the threshold.
        """
        return spastic_resistance(speed, self.spasticity, self.spasticity_threshold * _DEG)

    def torque_bound(self, speed_limit: float) -> float:
        """The largest torque this patient puts on the joint at speeds within a limit [N m].

        The voluntary torque's ``impairment * gain`` (the activations lie in [0, 1]) plus the spastic
        resistance at the limit.

        Parameters
        ----------
        speed_limit : float
            [deg/s].

        Returns
        -------
        float
        """
        return self.impairment * self.gain + self.spastic_torque(-speed_limit * _DEG)

    def activation(self, envelope: NDArray[np.float64], rate: float) -> NDArray[np.float64]:
        """Activation dynamics on envelopes ``(n, 2)`` sampled at ``rate`` [Hz] (exact for a held input per sample).

        Parameters
        ----------
        envelope : ndarray, shape (n, channels)
            Normalized envelopes in [0, 1].
        rate : float
            Their sampling rate [Hz].

        Returns
        -------
        ndarray, shape (n, channels)
        """
        up = math.exp(-1.0 / (rate * self.activation_time))
        down = math.exp(-1.0 / (rate * self.deactivation_time))
        columns = []
        for column in np.asarray(envelope, dtype=np.float64).T.tolist():  # Python floats: a numpy call per sample costs 7x
            state = column[0]  # at rest on the first sample
            values = []
            for e in column:
                state = e + (state - e) * (up if e > state else down)
                values.append(state)
            columns.append(values)
        return np.array(columns).T.reshape(np.shape(envelope))

    def torque(self, chain: EMGChain, times: NDArray[np.float64]) -> NDArray[np.float64]:
        """The voluntary torque at the env's sample times [N m], from an episode's EMG chain.

        Parameters
        ----------
        chain : EMGChain
            Its ``activation`` (normalized envelopes, flexor then extensor, at ``chain.rate``, sample 0 at the
            episode's start).
        times : ndarray
            The env's sample times [s].

        Returns
        -------
        ndarray, shape (len(times),)

        Raises
        ------
        ValueError
            For a chain of one EMG channel.
        """
        if self.impairment == 0.0 or self.gain == 0.0:
            return np.zeros(times.size)
        envelope = np.asarray(chain.activation, dtype=np.float64)
        if envelope.shape[1] < 2:
            raise ValueError("the patient's torque needs a flexor and an extensor EMG channel; the chain has one")
        active = self.activation(envelope[:, :2], chain.rate)
        emg_times = np.arange(active.shape[0]) / chain.rate
        delayed = np.column_stack([np.interp(times - self.delay, emg_times, column) for column in active.T])
        return self.impairment * self.gain * (delayed[:, 0] - delayed[:, 1])

    def torque_for(self, reference: NDArray[np.float64], low: float, rest: float, high: float, dt: float) -> NDArray[np.float64]:
        """The voluntary torque of a patient who intends a reference that no EMG made (steps, sines, a recorded angle).

        The activation that :class:`IntentReference` would map onto each angle (the flexor's above ``rest``,
        the extensor's below), through the activation dynamics: the torque of a patient who wants that angle.
        The reference is already the intent after the electromechanical delay, so no delay is added.

        Parameters
        ----------
        reference : ndarray, shape (n,)
            The intended angle per sample [rad].
        low, rest, high : float
            The reference range's bottom, the relaxed intent and the top [rad].
        dt : float
            Sample time [s].

        Returns
        -------
        ndarray, shape (n,)
            [N m].
        """
        if self.impairment == 0.0 or self.gain == 0.0:
            return np.zeros(reference.size)
        offset = np.asarray(reference, dtype=np.float64) - rest
        drive = np.column_stack([np.clip(offset / (high - rest), 0.0, 1.0), np.clip(-offset / (rest - low), 0.0, 1.0)])
        active = self.activation(drive, 1.0 / dt)
        return self.impairment * self.gain * (active[:, 0] - active[:, 1])


@dataclass(frozen=True)
class IntentReference(ReferenceGenerator):
    """The angle the patient intends, from a flexor and an extensor EMG channel: rest plus agonist minus antagonist.

    The project's chain (:class:`~pam_envs.EMGReference`) maps the flexor's activation above the extensor's onto
    the span from ``rest`` up to the range's top, the extensor's onto the span down to its bottom; the same EMG
    drives the patient's torque (:meth:`chain`, :class:`Patient`).

    Parameters
    ----------
    emg : EMGReference
        The EMG source and chain (simulated by default; a two-channel recording via ``EMGReference.from_file``).
    rest : float
        The intended angle with both muscles relaxed [deg].
    """

    emg: EMGReference = field(default_factory=EMGReference)
    rest: float = INTENT_REST

    def _signed(self, spec: ReferenceSpec) -> ReferenceSpec:
        rest = self.rest * _DEG
        if not spec.low[0] < rest < spec.high[0]:
            raise ValueError(f"IntentReference.rest {self.rest} deg must lie inside the env's reference range")
        return replace(spec, low=spec.low - rest, high=spec.high - rest, start=spec.start - rest)

    def chain(self, spec: ReferenceSpec, rng: np.random.Generator) -> EMGChain:
        """The whole chain of one episode, its reference in absolute angles [rad].

        Parameters
        ----------
        spec : ReferenceSpec
        rng : numpy.random.Generator

        Returns
        -------
        EMGChain
        """
        chain = self.emg.chain(self._signed(spec), rng)
        return replace(chain, reference=chain.reference + self.rest * _DEG)

    def segment(self, spec: ReferenceSpec, rng: np.random.Generator) -> tuple[float, float] | None:
        """Where in a recording an episode's EMG comes from (:meth:`EMGReference.segment`; None for simulated EMG).

        Parameters
        ----------
        spec : ReferenceSpec
        rng : numpy.random.Generator

        Returns
        -------
        (float, float) or None
        """
        return self.emg.segment(self._signed(spec), rng)

    def generate(self, spec: ReferenceSpec, rng: np.random.Generator) -> NDArray[np.float64]:
        """One episode's intended angle [rad].

        Parameters
        ----------
        spec : ReferenceSpec
        rng : numpy.random.Generator

        Returns
        -------
        ndarray, shape (spec.n_samples, 1)
        """
        return np.clip(self.chain(spec, rng).reference, spec.low, spec.high)


def intent(reference: ReferenceGenerator) -> ReferenceGenerator:
    """A reference generator for the elbow: an :class:`~pam_envs.EMGReference` becomes the patient's intent on it.

    Parameters
    ----------
    reference : ReferenceGenerator
        What :func:`~pam_envs.signals.make_reference` made of the env's or ``reset``'s ``reference``.

    Returns
    -------
    ReferenceGenerator
        An :class:`IntentReference` on an EMG reference; any other generator as it is.
    """
    return IntentReference(emg=reference) if isinstance(reference, EMGReference) else reference


class ExoSimulator:
    """RK4 on :meth:`ExoParams.derivative`'s model under held valve commands, with inelastic end stops.

    The pressures follow their regulators' linear lag exactly at each RK4 stage (as the nonlinear muscle's
    :func:`~pam_envs.muscle.rk4_steps`); angle and speed are integrated by RK4 at ``substep``.

    Parameters
    ----------
    params : ExoParams
    """

    def __init__(self, params: ExoParams) -> None:
        self.params = params
        self._terms = params.joint_terms
        self._substeps = round(params.dt / params.substep)
        self._h = params.substep
        self._decay = math.exp(-0.5 * params.substep / params.time_constant)
        self._inverse_inertia = 1.0 / params.inertia

    def reset(self) -> None:
        """Nothing to forget: the state is all in ``x``."""

    def output(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """The measured angle.

        Parameters
        ----------
        x : array_like, shape (4,)
        u : array_like, shape (2,)

        Returns
        -------
        ndarray, shape (1,)
        """
        return np.array([float(np.asarray(x, dtype=np.float64)[0])])

    def step(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """Advance one control step.

        Parameters
        ----------
        z : ndarray, shape (8,)
            ``[angle, speed, P_f, P_e, u_f, u_e, patient torque, 1]``.

        Returns
        -------
        ndarray, shape (5,)
            ``[angle, speed, P_f, P_e, angle]``.
        """
        angle, speed, flexor, extensor, u_f, u_e, load = (float(v) for v in z[:7])
        p = self.params
        low_u, high_u = p.voltage_bounds
        target_f = p.regulator_gain * min(max(u_f, low_u), high_u)
        target_e = p.regulator_gain * min(max(u_e, low_u), high_u)
        angle, speed, flexor, extensor = self._integrate((angle, speed, flexor, extensor), target_f, target_e, load)
        return np.array([angle, speed, flexor, extensor, angle])

    def _integrate(
        self, state: tuple[Any, Any, Any, Any], target_f: Any, target_e: Any, load: Any, arithmetic: Arithmetic = FLOATS
    ) -> tuple[Any, Any, Any, Any]:
        """The substeps of one control step from ``state`` (angle, speed, pressures) towards the pressure targets [bar]."""
        angle, speed, flexor, extensor = state
        decay, h = self._decay, self._h
        half, sixth = 0.5 * h, h / 6.0
        low, high = self.params.stops
        terms, inverse = self._terms, self._inverse_inertia
        torque = joint_torque
        for _ in range(self._substeps):
            f_mid = target_f + (flexor - target_f) * decay
            e_mid = target_e + (extensor - target_e) * decay
            f_end = target_f + (f_mid - target_f) * decay
            e_end = target_e + (e_mid - target_e) * decay
            a1 = (torque(angle, speed, flexor, extensor, terms, arithmetic) + load) * inverse
            v2 = speed + half * a1
            a2 = (torque(angle + half * speed, v2, f_mid, e_mid, terms, arithmetic) + load) * inverse
            v3 = speed + half * a2
            a3 = (torque(angle + half * v2, v3, f_mid, e_mid, terms, arithmetic) + load) * inverse
            v4 = speed + h * a3
            a4 = (torque(angle + h * v3, v4, f_end, e_end, terms, arithmetic) + load) * inverse
            angle = angle + sixth * (speed + 2.0 * (v2 + v3) + v4)
            speed = speed + sixth * (a1 + 2.0 * (a2 + a3) + a4)
            flexor, extensor = f_end, e_end
            # Inelastic end stops: the joint stops there, and may only leave inwards.
            angle, speed = arithmetic.stops(angle, speed, low, high)
        return angle, speed, flexor, extensor

    def symbolic_step(self) -> Any:
        """One control step of :meth:`step` as a CasADi function ``F(x, u, w) -> x+`` (for a nonlinear program).

        The same substeps, force law, lags, spastic resistance and end stops (the branches as ``if_else`` and
        ``fmax``), so an optimizer that plans on ``F`` plans on the simulated joint itself. Needs CasADi
        (``pip install "pam-envs[oracle]"``).

        Returns
        -------
        casadi.Function
            Of the state ``(angle, speed, P_f, P_e)``, the two valve setpoints [V] as applied (not saturated: an
            optimizer bounds them to the valves' range, where a saturation's kink would only hide the gradient)
            and the patient's torque [N m].
        """
        import casadi as ca

        from pam_envs.muscle import symbolic_arithmetic

        x, u, w = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym("w")
        k = self.params.regulator_gain
        angle, speed, flexor, extensor = self._integrate((x[0], x[1], x[2], x[3]), k * u[0], k * u[1], w, symbolic_arithmetic())
        return ca.Function("exo_step", [x, u, w], [ca.vertcat(angle, speed, flexor, extensor)], ["x", "u", "w"], ["x_next"])

    def symbolic_checks(self) -> list[tuple[Any, float]]:
        """The joint's bound beyond its state bounds, on CasADi's symbols: the interaction torque's.

        Returns
        -------
        list of (casadi.Function, float)
            ``(T(x), bound)``: the exoskeleton's torque on the arm (:meth:`ExoParams.interaction_torque`) and its
            limit, scored as the env scores it, ``max(0, |T| - bound) / bound``.
        """
        import casadi as ca

        x = ca.SX.sym("x", 4)
        torque = self.params.arm_torque(x[0], x[1], x[2], x[3])
        return [(ca.Function("interaction_torque", [x], [torque], ["x"], ["torque"]), self.params.torque_limit)]

    @staticmethod
    def stack(simulators: Sequence[Any]) -> _LoopStack:
        """Simulators stepped one after the other (the exoskeleton has no vectorized integrator).

        Parameters
        ----------
        simulators : sequence of ExoSimulator

        Returns
        -------
        SimulatorStack
        """
        return _LoopStack(list(simulators))


class _LoopStack:
    """N simulators on feature-major arrays, each stepped by its own :meth:`ExoSimulator.step`."""

    def __init__(self, simulators: list[Any]) -> None:
        self._simulators = simulators

    def set(self, index: int, simulator: Any) -> None:
        self._simulators[index] = simulator

    def step(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.column_stack([s.step(z[:, i]) for i, s in enumerate(self._simulators)])

    def output(self, x: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.column_stack([s.output(x[:, i], u[:, i]) for i, s in enumerate(self._simulators)])


PRESETS: dict[str, ExoParams] = {
    "default": ExoParams(),
    "passive": ExoParams(patient=Patient(impairment=0.0)),
    "healthy": ExoParams(patient=Patient(impairment=1.0)),
    "spastic": ExoParams(patient=Patient(impairment=0.5, spasticity=0.5)),
}
"""Named parameter sets for ``PAMExo-v0``'s ``params=`` option: the patient's impairment 0.5 (default), 0
(a passive arm), 1 (healthy), and 0.5 with a spastic resistance to fast extension."""


class PAMExoEnv(TrackingEnv):
    """Elbow angle tracking with an antagonistic pair of pneumatic muscles on a patient's arm (``PAMExo-v0``).

    :class:`ExoParams`' plant, integrated by RK4 at 1 ms under the 10 ms control step. The reference is the
    angle the patient intends (:class:`IntentReference`: two EMG channels through the project's chain); the
    patient's own torque (:class:`Patient`), from the same EMG, acts on the joint unmeasured. ``plant`` is
    the linearization at 70 deg with 3 bar in each muscle, so every linear controller runs unchanged, with
    two inputs.

    ## Action Space

    ``Box(-1, 1, (2,))``: the flexor's and the extensor's valve commands onto 0-10 V each.

    ## Observation Space

    ``[angle, speed, flexor pressure, extensor pressure, previous valve commands (2), r_{k+1..k+P}]``.

    ## Rewards

    As every env of the suite: ``-(e^2 + rate_weight * sum du^2 + violation_weight * sum v_c)``, the angle
    error over the reference span, each valve's move over its range, and every constraint's violation
    over its scale, the interaction torque's among them.

    ## Constraints

    ``angle`` (5-135 deg; the end stops at 0 and 140 deg are hard), ``speed`` (90 deg/s), both pressures
    (0-6 bar), both valves' rates, and ``interaction_torque`` (6 N m), each in ``info["violations"]``.

    ## Info

    Every env's entries, ``disturbance`` the patient's voluntary torque, and ``patient_torque`` (voluntary and
    spastic) and ``interaction_torque`` [N m] after the step.

    ## Starting State

    At rest at the operating point (70 deg, 3 bar in each muscle), or ``reset(options={"x0": ...})``.

    ## Episode End

    Truncated after ``duration`` (10 s = 1000 steps).

    ## Arguments

    ``params``: an :class:`ExoParams` or a preset (``"default"``, ``"passive"``, ``"healthy"``, ``"spastic"``);
    ``reference="emg"`` (the default) is the patient's intent; the rest as :class:`~pam_envs.tracking.TrackingEnv`.

    ## Version History

    - v0: initial version.

    Parameters
    ----------
    params : ExoParams or str
        The plant and patient, or a preset's name.
    reference : str, ReferenceGenerator or array_like
        ``"emg"`` or an :class:`~pam_envs.EMGReference`: the patient's intent (:class:`IntentReference`), the torque
        from the same EMG; any other reference of the suite: the patient intends it (:meth:`Patient.torque_for`).
    **kwargs
        As :class:`~pam_envs.tracking.TrackingEnv`.
    """

    def __init__(self, params: ExoParams | str = "default", *, reference: Any = "emg", **kwargs: Any) -> None:
        super().__init__(resolve_params(params, ExoParams, PRESETS), reference=reference, **kwargs)

    def _reference_generator(self, value: Any, what: str) -> ReferenceGenerator:
        """An EMG reference (``"emg"``, ``"emg-fresh"``, an :class:`~pam_envs.EMGReference`) is the patient's intent."""
        return intent(make_reference(value, what=what))

    def _reference_disturbance(self, generator: ReferenceGenerator, spec: ReferenceSpec, seed: int) -> NDArray[np.float64] | None:
        """The patient's voluntary torque: from the EMG the intended angle came from, or from the reference itself.

        With :class:`IntentReference`, the same EMG's envelopes (:meth:`Patient.torque`); with any other reference,
        the torque of a patient who intends it (:meth:`Patient.torque_for`).
        """
        simulated = self.simulated_params
        assert isinstance(simulated, ExoParams)
        patient = simulated.patient
        samples = self.episode_steps + self.reference_preview + 1
        if isinstance(generator, IntentReference):
            chain = generator.chain(spec, np.random.default_rng(seed))
            return patient.torque(chain, np.arange(samples, dtype=np.float64) * self.dt)[:, None]
        reference = np.asarray(generator.generate(spec, np.random.default_rng(seed)), dtype=np.float64)[:, 0]
        reference = np.pad(reference, (0, samples - reference.size), mode="edge")
        low, high = self.params.reference_range
        return patient.torque_for(reference, low, INTENT_REST * _DEG, high, self.dt)[:, None]

    def step(self, action: ArrayLike) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """One step (see the class docstring); the interaction torque is scored with the other constraints.

        Parameters
        ----------
        action : array_like, shape (2,)
            The two valve commands in [-1, 1].

        Returns
        -------
        observation, reward, terminated, truncated, info
            As :meth:`~pam_envs.tracking.TrackingEnv.step`, ``info`` with the patient's and the interaction torque.
        """
        k = self._k
        observation, reward, terminated, truncated, info = super().step(action)
        state = info["state"]
        params = self.simulated_params
        assert isinstance(params, ExoParams)
        torque = params.interaction_torque(state)
        excess = abs(torque) - params.torque_limit
        violation = excess if excess > 0.0 else 0.0
        info["violations"]["interaction_torque"] = violation
        if violation > 0.0:
            reward -= self.violation_weight * violation / params.torque_limit
            if self.terminate_on_violation and not terminated:
                terminated, truncated = True, False
        voluntary = float(self._disturbance_rows[k][0]) if self._disturbance_rows is not None else 0.0
        info["interaction_torque"] = torque
        info["patient_torque"] = voluntary + params.patient.spastic_torque(float(state[1]))
        return observation, reward, terminated, truncated, info
