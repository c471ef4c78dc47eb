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

__all__ = ["Episode", "rollout"]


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
        Each constraint's bound magnitude, the yardstick of the counting tolerance.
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


def _violation_scale(limits: Limits) -> dict[str, float]:
    """Each constraint's bound magnitude, the yardstick of :data:`~pam_envs.evaluation.metrics.VIOLATION_TOLERANCE`."""
    scale = {}
    for name, low, high in zip(limits.state_names, limits.state_lower, limits.state_upper):
        finite = [abs(v) for v in (low, high) if np.isfinite(v)]
        if finite:
            scale[name] = max(max(finite), 1e-12)
    for name, rate in zip(limits.input_names, limits.input_rate):
        if np.isfinite(rate):
            scale[f"{name}_rate"] = float(rate)
    return scale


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
        fallbacks=fallbacks,
        interventions=np.array([f[0] for f in filtered], dtype=bool) if filtered else None,
        action_change=np.array([f[1] for f in filtered]) if filtered else None,
        limits=core.limits,  # type: ignore[attr-defined]
        metadata=dict(metadata or {}),
        **arrays,
    )
