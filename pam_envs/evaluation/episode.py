"""One episode of any policy: :func:`rollout` runs it and records every step in an :class:`Episode`.

Any object with SB3's ``predict(observation, state=None, episode_start=None,
deterministic=True) -> (action, state)`` works (SB3's ``PolicyPredictor``
protocol): the controllers of this project, SB3 models, or a hand-written policy.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from numpy.typing import NDArray

if TYPE_CHECKING:
    from stable_baselines3.common.type_aliases import PolicyPredictor

    from pam_envs.plant import Limits

__all__ = ["SOLVER_ACCURACY", "VIOLATION_TOLERANCE", "Episode", "rollout", "rollout_batch", "violation_tolerances"]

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

_RECORDED = ("time", "state", "output", "reference", "input", "input_requested")
"""The info entries an episode records at every step, besides the reward and the violations.

:func:`rollout` and :func:`rollout_batch` each record them in their own loop
(a shared per-step helper cost 2 % of a PID episode's rollout).
"""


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
    rows: dict[str, list[Any]] = {k: [] for k in (*_RECORDED, "reward", "predict_time")}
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
        for key in _RECORDED:
            rows[key].append(info[key])
        rows["reward"].append(reward)
        for name, value in info["violations"].items():
            violations.setdefault(name, []).append(value)
        done = terminated or truncated
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    return _episode(
        core,
        arrays,
        {k: np.asarray(v, dtype=np.float64) for k, v in violations.items()},
        (initial_output, initial_reference),
        fallbacks,
        filtered,
        metadata,
    )


def rollout_batch(
    env: VectorEnv,
    policy: PolicyPredictor | Sequence[PolicyPredictor],
    seeds: Sequence[int],
    options: Mapping[str, Any] | None = None,
    metadata: Sequence[Mapping[str, Any]] | None = None,
) -> list[Episode]:
    """:func:`rollout` of N paired seeds at once, on a batched env that steps them together.

    ``env`` is a pam_envs batched env of N sub-envs (``gym.make_vec(id, N,
    vectorization_mode="vector_entry_point", autoreset_mode="Disabled")``,
    full infos), whose sub-env ``i`` equals the single env seeded
    ``seeds[i]`` bit for bit. ``policy`` is one policy that predicts for all
    N rows at once, or N policies that each predict their own row (as their
    rollouts would). Episode ``i`` is :func:`rollout`'s of ``seeds[i]``
    wherever each row gets the action that policy's single ``predict`` would
    give it: N policies always do; one batched policy does when its batched
    ``predict`` is exact (the controllers here solve row by row and are; an
    SB3 actor's batched forward is not, in its last float32 bits).

    ``predict_time``: with N policies, each call's wall time; with one, the
    batch's wall time over N, the cost per observation rather than the
    latency of one call.

    Parameters
    ----------
    env : gymnasium.vector.VectorEnv
        A :class:`~pam_envs.vector.TrackingVectorEnv` with ``infos="full"`` and ``autoreset_mode="Disabled"``.
    policy : PolicyPredictor or sequence of N PolicyPredictor
        One taking ``(N, obs_dim)`` observations and an ``episode_start`` per
        row (``diagnostics``, if any, one per row), or one per sub-env.
    seeds : sequence of int
        One per sub-env.
    options : mapping, optional
        ``reset`` options for every sub-env.
    metadata : sequence of mapping, optional
        One per sub-env, attached to its episode.

    Returns
    -------
    list of Episode
        One per seed, in order.

    Raises
    ------
    ValueError
        For an env that is not a pam_envs batched env with full infos and
        disabled autoreset; seeds, policies or metadata of another length than
        the sub-envs; or an env whose episodes may end apart (``terminate_on_violation``).
    RuntimeError
        If some sub-envs end before the others all the same (an env class that terminates on its own).
    """
    vector: Any = env.unwrapped
    # pam_envs.vector's TrackingVectorEnv, recognized by what this reads (importing it here would close an import circle).
    if not all(hasattr(vector, name) for name in ("envs", "infos", "autoreset_mode", "plant")):
        raise ValueError(f"rollout_batch needs a pam_envs batched env (gym.make_vec(id, N)), got {type(vector).__name__}")
    n = vector.num_envs
    if vector.infos != "full" or vector.autoreset_mode != AutoresetMode.DISABLED:
        raise ValueError(
            f"rollout_batch needs infos='full' and autoreset_mode='Disabled', got {vector.infos!r} and "
            f"{vector.autoreset_mode.value!r}: pass infos='full', autoreset_mode='Disabled' to gym.make_vec"
        )
    rows = list(policy) if isinstance(policy, Sequence) else None
    for name, given in (("seeds", seeds), ("policies", rows), ("metadata", metadata)):
        if given is not None and len(given) != n:
            raise ValueError(f"rollout_batch needs one of its {name} per sub-env ({n}), got {len(given)}")
    if vector.envs[0].terminate_on_violation:
        raise ValueError("rollout_batch runs episodes of equal length; terminate_on_violation ends them apart: use rollout")
    seed_list: Any = [int(s) for s in seeds]  # a seed per sub-env (VectorEnv's annotation says an int)
    obs, info = env.reset(seed=seed_list, options=dict(options) if options is not None else None)
    reset_output, reset_reference = np.asarray(info["output"], dtype=float), np.asarray(info["reference"], dtype=float)
    steps: dict[str, list[Any]] = {k: [] for k in (*_RECORDED, "reward", "predict_time")}
    violations: dict[str, list[NDArray[np.float64]]] = {}
    fallbacks = np.zeros(n, dtype=int)
    filtered: list[list[tuple[bool, float]]] = [[] for _ in range(n)]
    states: list[Any] = [None] * n
    action = np.empty((n, vector.plant.n_inputs), dtype=np.float32)
    start, done = True, False
    while not done:
        if rows is None:
            began = time.perf_counter()
            action, states[0] = policy.predict(  # type: ignore[union-attr]
                obs, state=states[0], episode_start=np.ones(n, dtype=bool) if start else None, deterministic=True
            )
            steps["predict_time"].append(np.full(n, (time.perf_counter() - began) / n))
            records = getattr(policy, "diagnostics", None) or []
        else:
            times, records = np.empty(n), []
            for i, one in enumerate(rows):
                began = time.perf_counter()
                action[i], states[i] = one.predict(
                    obs[i], state=states[i], episode_start=_STARTED if start else None, deterministic=True
                )
                times[i] = time.perf_counter() - began
                diagnostics = getattr(one, "diagnostics", None)
                records.append(diagnostics[0] if diagnostics else {})
            steps["predict_time"].append(times)
        start = False
        for i, record in enumerate(records):
            if record.get("fallback") is not None:
                fallbacks[i] += 1
            if "intervened" in record:
                filtered[i].append((bool(record["intervened"]), float(record.get("change", 0.0))))
        obs, reward, terminated, truncated, info = env.step(action)
        for key in _RECORDED:
            steps[key].append(info[key])
        steps["reward"].append(reward)
        for name, value in info["violations"].items():
            if not name.startswith("_"):  # Gymnasium's masks of the batched dict, not constraints
                violations.setdefault(name, []).append(value)
        ended = terminated | truncated
        done = bool(ended.all())
        if not done and ended.any():
            raise RuntimeError(f"sub-envs {np.flatnonzero(ended).tolist()} ended before the others")
    # Each episode's arrays contiguous, as rollout's are: numpy's sums then add in the same order.
    stacked = {k: np.asarray(v, dtype=np.float64) for k, v in steps.items()}
    stacked_violations = {k: np.asarray(v, dtype=np.float64) for k, v in violations.items()}
    return [
        _episode(
            vector.envs[i],
            {k: np.ascontiguousarray(v[:, i]) for k, v in stacked.items()},
            {k: np.ascontiguousarray(v[:, i]) for k, v in stacked_violations.items()},
            (reset_output[i].copy(), reset_reference[i].copy()),
            int(fallbacks[i]),
            filtered[i],
            None if metadata is None else metadata[i],
        )
        for i in range(n)
    ]


def _episode(
    core: Any,
    arrays: Mapping[str, NDArray[np.float64]],
    violations: dict[str, NDArray[np.float64]],
    initial: tuple[NDArray[np.float64], NDArray[np.float64]],
    fallbacks: int,
    filtered: Sequence[tuple[bool, float]],
    metadata: Mapping[str, Any] | None,
) -> Episode:
    """The :class:`Episode` of one recorded rollout on the single env ``core``."""
    plant = core.plant
    return Episode(
        dt=core.dt,
        violations=violations,
        initial_output=initial[0],
        initial_reference=initial[1],
        reference_range=core.reference_range,
        output_names=tuple(plant.output_names),
        input_operating_point=np.asarray(plant.u_op, dtype=np.float64),
        violation_scale=_violation_scale(core.limits),
        violation_tolerance=violation_tolerances(core.limits, core.dt),
        units=plant.units,
        fallbacks=fallbacks,
        interventions=np.array([f[0] for f in filtered], dtype=bool) if filtered else None,
        action_change=np.array([f[1] for f in filtered]) if filtered else None,
        limits=core.limits,
        metadata=dict(metadata or {}),
        **arrays,
    )
