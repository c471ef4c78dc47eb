"""One episode of any policy: :func:`rollout` runs it and records every step in an :class:`Episode`.

Any object with SB3's ``predict(observation, state=None, episode_start=None,
deterministic=True) -> (action, state)`` works (SB3's ``PolicyPredictor``
protocol): the controllers of this project, SB3 models, or a hand-written policy.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from stable_baselines3.common.type_aliases import PolicyPredictor

    from pam_envs.plant import Limits

__all__ = ["SOLVER_ACCURACY", "VIOLATION_TOLERANCE", "Episode", "rollout", "violation_tolerances"]

VIOLATION_TOLERANCE = 1e-6
"""The smallest counting tolerance, as a fraction of a bound's magnitude: float rounding, not a violation.

:func:`violation_tolerances` raises it to what the QP solvers guarantee.
"""
SOLVER_ACCURACY = 1e-6
"""The primal accuracy the MPC's QP solvers are run at: OSQP's ``eps_abs`` and ``eps_rel``, DAQP's ``primal_tol``.

A test checks that ``controllers.mpc.solvers`` uses no looser setting.
"""


@dataclass(eq=False)
class Episode:
    """Everything one rollout recorded, one row per step ``k = 1..n`` (after the action at ``k - 1``).

    Parameters
    ----------
    dt : float
        The env's sample time [s].
    time, reward, predict_time : ndarray, shape (n,)
        Time after the step [s], reward, wall time of ``predict`` [s].
    state, output, reference, input, input_requested : ndarray, shape (n, dim)
        Absolute physical values; ``reference`` is the sample the output is scored against.
    violations : dict of str to ndarray, shape (n,)
        Magnitude of each constraint's violation [physical units].
    initial_output, initial_reference : ndarray, shape (ny,)
        At reset (time 0).
    reference_range : (ndarray, ndarray)
        The env's reference range, the denominator of NRMSE.
    output_names : tuple of str
        Names of the outputs.
    input_operating_point : ndarray, shape (nu,)
        The input the effort is measured from.
    violation_scale : dict of str to float
        Each constraint's bound magnitude.
    fallbacks : int
        Steps whose ``predict`` answered with a fallback (``diagnostics[0]["fallback"]``).
    interventions : ndarray of bool, shape (n,), optional
        A safety filter's ``diagnostics[0]["intervened"]`` per step (None for a policy without one).
    action_change : ndarray, shape (n,), optional
        And its ``diagnostics[0]["change"]``: how far it moved the policy's action (normalized units).
    limits : Limits, optional
        The env's limits during the episode (a scenario may have changed them): the plots draw them.
    metadata : dict
        What the caller attached (env, scenario, controller, seed).
    violation_tolerance : dict of str to float
        Each constraint's counting tolerance (:func:`violation_tolerances`, in the constraint's units);
        a constraint missing here is counted against ``VIOLATION_TOLERANCE`` times its scale.
    units : dict of str to str
        The unit of every state, input and output by name (for axis labels).
    """

    dt: float
    time: NDArray[np.float64]
    state: NDArray[np.float64]
    output: NDArray[np.float64]
    reference: NDArray[np.float64]
    input: NDArray[np.float64]
    input_requested: NDArray[np.float64]
    violations: dict[str, NDArray[np.float64]]
    reward: NDArray[np.float64]
    predict_time: NDArray[np.float64]
    initial_output: NDArray[np.float64]
    initial_reference: NDArray[np.float64]
    reference_range: tuple[NDArray[np.float64], NDArray[np.float64]]
    output_names: tuple[str, ...]
    input_operating_point: NDArray[np.float64]
    violation_scale: dict[str, float]
    fallbacks: int = 0
    interventions: NDArray[np.bool_] | None = None
    action_change: NDArray[np.float64] | None = None
    limits: Limits | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    violation_tolerance: dict[str, float] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)


def _violation_scale(limits: Limits) -> dict[str, float]:
    """Each constraint's bound magnitude (the largest finite one of a state; a rate's bound)."""
    scale = {}
    for name, low, high in zip(limits.state_names, limits.state_lower, limits.state_upper):
        finite = [abs(v) for v in (low, high) if np.isfinite(v)]
        if finite:
            scale[name] = max(max(finite), 1e-12)
    for name, rate in zip(limits.input_names, limits.input_rate):
        if np.isfinite(rate):
            scale[f"{name}_rate"] = float(rate)
    return scale


def violation_tolerances(limits: Limits, dt: float) -> dict[str, float]:
    """Each constraint's counting tolerance: an excess at most this large is the QP solver's accuracy, not a violation.

    OSQP stops when ``|A z - s| <= eps_abs + eps_rel max(|A z|, |s|)`` (max
    norms over all rows), DAQP when every constraint holds to ``primal_tol``;
    both run at :data:`SOLVER_ACCURACY`. The MPC's QP rows hold the bounded
    states in their own units, the input rates as changes per step and the
    inputs normalized to [-1, 1], so ``|s|`` is at most the bounds' largest
    magnitude ``B`` (at least 1) plus a free response within the observation
    bounds (twice the reachable span): at most ``5 B``. The tolerance is then
    ``SOLVER_ACCURACY (1 + 5 B)`` in a state's units and that over ``dt`` for
    a rate, plus the float32 rounding of a normalized action (``2**-24`` of the
    range, per ``dt``) for a rate; never below :data:`VIOLATION_TOLERANCE` of
    the bound. Every controller is counted against the same tolerances; peaks
    and integrals are reported raw.

    Parameters
    ----------
    limits : Limits
        The episode's limits.
    dt : float
        Sample time [s].

    Returns
    -------
    dict of str to float
        Constraint name (a state's, or ``<input>_rate``) -> tolerance in its units.
    """
    scale = _violation_scale(limits)
    rates = np.where(np.isfinite(limits.input_rate), limits.input_rate * dt, 0.0)
    states = [abs(v) for v in (*limits.state_lower, *limits.state_upper) if np.isfinite(v)]
    largest = max([1.0, *states, *rates.tolist()])
    solver = SOLVER_ACCURACY * (1.0 + 5.0 * largest)
    out = {}
    for name in limits.state_names:
        if name in scale:
            out[name] = float(max(solver, VIOLATION_TOLERANCE * scale[name]))
    for name, low, high, rate in zip(limits.input_names, limits.input_lower, limits.input_upper, limits.input_rate):
        if np.isfinite(rate):
            rounding = 2.0**-24 * (high - low) / dt
            out[f"{name}_rate"] = float(max(solver / dt + rounding, VIOLATION_TOLERANCE * rate))
    return out


_STARTED = np.array([True])
_STARTED.setflags(write=False)


def rollout(
    env: gym.Env,
    policy: PolicyPredictor,
    seed: int,
    options: Mapping[str, Any] | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> Episode:
    """Run one episode of ``policy`` on ``env`` from ``reset(seed=seed, options=options)`` and record every step.

    ``predict`` gets ``episode_start=True`` on the first step (None after it), so policies
    with memory start fresh; its wall time is recorded per step.

    Parameters
    ----------
    env : gymnasium.Env
        A pam_envs env (wrapped or not).
    policy : PolicyPredictor
        Anything with SB3's ``predict``; a ``diagnostics`` list (as the
        controllers here have) is read for fallbacks.
    seed : int
        The episode's seed: the same seed gives every policy the same episode.
    options : mapping, optional
        ``reset`` options (``x0``, ``reference``).
    metadata : mapping, optional
        Attached to the episode as is.

    Returns
    -------
    Episode
    """
    core = env.unwrapped
    obs, info = env.reset(seed=seed, options=dict(options) if options is not None else None)
    initial_output, initial_reference = np.asarray(info["output"], dtype=float), np.asarray(info["reference"], dtype=float)
    rows: dict[str, list[Any]] = {
        k: [] for k in ("time", "state", "output", "reference", "input", "input_requested", "reward", "predict_time")
    }
    violations: dict[str, list[float]] = {}
    fallbacks, start, done, state = 0, True, False, None
    filtered: list[tuple[bool, float]] = []  # a safety filter's (intervened, change) per step
    while not done:
        began = time.perf_counter()
        # Only predict is timed: the env's step is the same for every policy and is not the controller's cost.
        action, state = policy.predict(obs, state=state, episode_start=_STARTED if start else None, deterministic=True)
        rows["predict_time"].append(time.perf_counter() - began)
        start = False
        diagnostics = getattr(policy, "diagnostics", None)
        # SB3 models have no diagnostics; the controllers here report which fallback answered, if any.
        if diagnostics and diagnostics[0].get("fallback") is not None:
            fallbacks += 1
        if diagnostics and "intervened" in diagnostics[0]:
            filtered.append((bool(diagnostics[0]["intervened"]), float(diagnostics[0].get("change", 0.0))))
        obs, reward, terminated, truncated, info = env.step(action)
        for key in ("time", "state", "output", "reference", "input", "input_requested"):
            rows[key].append(info[key])
        rows["reward"].append(reward)
        for name, value in info["violations"].items():
            violations.setdefault(name, []).append(value)
        done = terminated or truncated
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    plant = core.plant  # type: ignore[attr-defined]
    return Episode(
        dt=core.dt,  # type: ignore[attr-defined]
        violations={k: np.asarray(v, dtype=np.float64) for k, v in violations.items()},
        initial_output=initial_output,
        initial_reference=initial_reference,
        reference_range=core.reference_range,  # type: ignore[attr-defined]
        output_names=tuple(plant.output_names),
        input_operating_point=np.asarray(plant.u_op, dtype=np.float64),
        violation_scale=_violation_scale(core.limits),  # type: ignore[attr-defined]
        violation_tolerance=violation_tolerances(core.limits, core.dt),  # type: ignore[attr-defined]
        units=plant.units,
        fallbacks=fallbacks,
        interventions=np.array([f[0] for f in filtered], dtype=bool) if filtered else None,
        action_change=np.array([f[1] for f in filtered]) if filtered else None,
        limits=core.limits,  # type: ignore[attr-defined]
        metadata=dict(metadata or {}),
        **arrays,
    )
