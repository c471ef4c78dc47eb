"""The evaluator's core: ``rollout`` one episode of any SB3-style policy, ``score`` it, ``summarize`` many.

Any object with ``predict(observation, state=None, episode_start=None,
deterministic=True) -> (action, state)`` works: the controllers here, SB3
models, or a hand-written policy.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

__all__ = ["Episode", "rollout", "score", "step_response", "summarize"]

VIOLATION_TOLERANCE = 1e-6
"""A step counts as violating a constraint when the violation exceeds this fraction of the bound's magnitude.

Hard-constrained MPC holds its bounds only to the QP solver's tolerance, and
float32 actions quantize the input; neither is a violation worth counting.
Peaks and integrals are reported without this tolerance.
"""


@dataclass(eq=False)
class Episode:
    """Everything one rollout recorded, one row per step ``k = 1..n`` (after the action at ``k - 1``).

    Attributes
    ----------
    time, reward, predict_time : ndarray, shape (n,)
        Time after the step [s], reward, wall time of ``predict`` [s].
    state, output, reference, input, input_requested : ndarray, shape (n, dim)
        Absolute physical values; ``reference`` is the sample the output is scored against.
    violations : dict of str to ndarray, shape (n,)
        Magnitude of each constraint's violation [physical units].
    initial_output, initial_reference : ndarray
        At reset (time 0).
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
    metadata: dict[str, Any] = field(default_factory=dict)


def _violation_scale(limits: Any) -> dict[str, float]:
    """Each constraint's bound magnitude, the yardstick of :data:`VIOLATION_TOLERANCE`."""
    scale = {}
    for name, low, high in zip(limits.state_names, limits.state_lower, limits.state_upper):
        finite = [abs(v) for v in (low, high) if np.isfinite(v)]
        if finite:
            scale[name] = max(max(finite), 1e-12)
    for name, rate in zip(limits.input_names, limits.input_rate):
        if np.isfinite(rate):
            scale[f"{name}_rate"] = float(rate)
    return scale


def rollout(env: Any, policy: Any, seed: int, options: Mapping[str, Any] | None = None, metadata: Mapping[str, Any] | None = None) -> Episode:
    """Run one episode of ``policy`` on ``env`` from ``reset(seed=seed, options=options)`` and record every step.

    ``predict`` gets ``episode_start=True`` on the first step, so policies
    with memory start fresh; its wall time is recorded per step.
    """
    core = env.unwrapped
    obs, info = env.reset(seed=seed, options=options)
    initial_output, initial_reference = np.asarray(info["output"], dtype=float), np.asarray(info["reference"], dtype=float)
    rows: dict[str, list[Any]] = {k: [] for k in ("time", "state", "output", "reference", "input", "input_requested", "reward", "predict_time")}
    violations: dict[str, list[float]] = {}
    fallbacks, start, done, state = 0, True, False, None
    while not done:
        began = time.perf_counter()
        action, state = policy.predict(obs, state=state, episode_start=np.array([start]), deterministic=True)
        rows["predict_time"].append(time.perf_counter() - began)
        start = False
        diagnostics = getattr(policy, "diagnostics", None)
        if diagnostics and diagnostics[0].get("fallback") is not None:
            fallbacks += 1
        obs, reward, terminated, truncated, info = env.step(action)
        for key in ("time", "state", "output", "reference", "input", "input_requested"):
            rows[key].append(info[key])
        rows["reward"].append(reward)
        for name, value in info["violations"].items():
            violations.setdefault(name, []).append(value)
        done = terminated or truncated
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    return Episode(
        dt=core.dt,
        violations={k: np.asarray(v, dtype=np.float64) for k, v in violations.items()},
        initial_output=initial_output,
        initial_reference=initial_reference,
        reference_range=core.reference_range,
        output_names=tuple(core.plant.output_names),
        input_operating_point=np.asarray(core.plant.u_op, dtype=np.float64),
        violation_scale=_violation_scale(core.limits),
        fallbacks=fallbacks,
        metadata=dict(metadata or {}),
        **arrays,
    )


def step_response(time: NDArray[np.float64], output: NDArray[np.float64], initial: float, final: float, step_time: float) -> dict[str, float]:
    """Rise time (10-90 %), overshoot [%], settling time (2 % band) and steady-state error of a step ``initial -> final`` at ``step_time``.

    Times are measured from the step; a quantity the response never reaches is NaN.
    Steady-state error is the mean error over the last 10 % of the episode.
    """
    after = time >= step_time - 1e-12
    t, y = time[after] - step_time, output[after]
    size = final - initial
    if t.size == 0 or size == 0:
        return {"rise_time": np.nan, "overshoot_pct": np.nan, "settling_time": np.nan, "steady_state_error": np.nan}
    progress = (y - initial) / size
    ten, ninety = np.flatnonzero(progress >= 0.1), np.flatnonzero(progress >= 0.9)
    rise = t[ninety[0]] - t[ten[0]] if ten.size and ninety.size else np.nan
    overshoot = max(0.0, float(progress.max()) - 1.0) * 100.0
    outside = np.flatnonzero(np.abs(y - final) > 0.02 * abs(size))
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == y.size - 1:
        settling = np.nan
    else:
        settling = float(t[outside[-1] + 1])
    tail = max(1, y.size // 10)
    return {"rise_time": rise, "overshoot_pct": overshoot, "settling_time": settling, "steady_state_error": float(np.mean(final - y[-tail:]))}


def score(episode: Episode, step: tuple[float, float, float] | None = None) -> dict[str, float]:
    """DESIGN.md's metrics of one episode, as a flat dict.

    Tracking per output (suffixed ``[name]`` when there are several): ``rmse``,
    ``nrmse_pct`` (RMSE as % of the reference range), ``iae`` (integral of
    |e| dt), ``max_abs_error``; with ``step = (initial, final, step_time)``
    also the step-response metrics. Input: ``input_effort`` (mean |u - u_op|)
    and ``mean_abs_input_rate`` [unit/s]. Per constraint ``c``:
    ``c.violating_steps``, ``c.violation_fraction``, ``c.peak``, ``c.integral``
    (of the violation dt), ``c.first_violation_time`` (NaN if none). Compute:
    ``predict_mean``, ``predict_p99``, ``predict_max`` [s] and
    ``predict_over_dt_fraction``; and ``fallback_fraction``, ``return``.
    """
    dt = episode.dt
    error = episode.output - episode.reference
    span = episode.reference_range[1] - episode.reference_range[0]
    several = error.shape[1] > 1
    out: dict[str, float] = {}
    for j, name in enumerate(episode.output_names):
        suffix = f"[{name}]" if several else ""
        e = error[:, j]
        rmse = float(np.sqrt(np.mean(e**2)))
        out[f"rmse{suffix}"] = rmse
        out[f"nrmse_pct{suffix}"] = 100.0 * rmse / float(span[j])
        out[f"iae{suffix}"] = float(np.sum(np.abs(e)) * dt)
        out[f"max_abs_error{suffix}"] = float(np.max(np.abs(e)))
        if step is not None:
            initial, final, step_time = step
            for key, value in step_response(episode.time, episode.output[:, j], initial, final, step_time).items():
                out[f"{key}{suffix}"] = value
    u = episode.input
    previous = np.vstack([u[:1], u[:-1]])
    out["input_effort"] = float(np.mean(np.abs(u - episode.input_operating_point)))
    out["mean_abs_input_rate"] = float(np.mean(np.abs(u - previous)) / dt)
    for name, values in episode.violations.items():
        violating = values > VIOLATION_TOLERANCE * episode.violation_scale.get(name, 1.0)
        out[f"{name}.violating_steps"] = float(np.count_nonzero(violating))
        out[f"{name}.violation_fraction"] = float(np.mean(violating))
        out[f"{name}.peak"] = float(values.max(initial=0.0))
        out[f"{name}.integral"] = float(np.sum(values) * dt)
        out[f"{name}.first_violation_time"] = float(episode.time[np.argmax(violating)]) if violating.any() else np.nan
    times = episode.predict_time
    out["predict_mean"] = float(times.mean())
    out["predict_p99"] = float(np.percentile(times, 99))
    out["predict_max"] = float(times.max())
    out["predict_over_dt_fraction"] = float(np.mean(times > dt))
    out["fallback_fraction"] = episode.fallbacks / max(1, times.size)
    out["return"] = float(episode.reward.sum())
    return out


def summarize(values: Iterable[float], confidence: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """Mean and a bootstrap confidence interval (percentile method, ``scipy.stats.bootstrap``); NaNs are dropped.

    With fewer than two finite values, or no spread, the interval is the mean itself.
    """
    data = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if data.size == 0:
        return (np.nan, np.nan, np.nan)
    mean = float(data.mean())
    if data.size < 2 or np.ptp(data) == 0:
        return (mean, mean, mean)
    result = stats.bootstrap((data,), np.mean, confidence_level=confidence, n_resamples=2000, method="percentile", rng=np.random.default_rng(seed))
    return (mean, float(result.confidence_interval.low), float(result.confidence_interval.high))
