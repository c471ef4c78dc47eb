"""docs/design.md's metrics: :func:`score` one episode, :func:`summarize` many, and the helpers every report uses."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from pam_envs.evaluation.episode import SOLVER_ACCURACY, VIOLATION_TOLERANCE, Episode, violation_tolerances

__all__ = [
    "HOLD_MIN_STEP",
    "SOLVER_ACCURACY",
    "VIOLATION_TOLERANCE",
    "hold_errors",
    "score",
    "step_of",
    "step_response",
    "summarize",
    "t_interval",
    "violation_tolerances",
    "worst_violation",
]


def step_response(
    time: NDArray[np.float64], output: NDArray[np.float64], initial: float, final: float, step_time: float
) -> dict[str, float]:
    """Step-response metrics of a step ``initial -> final`` at ``step_time``.

    Times are measured from the step; a quantity the response never reaches is NaN.

    Parameters
    ----------
    time : ndarray, shape (n,)
        Sample times [s].
    output : ndarray, shape (n,)
        The response.
    initial, final : float
        Levels before and after the step.
    step_time : float
        When the step happens [s].

    Returns
    -------
    dict of str to float
        ``rise_time`` (10-90 %), ``overshoot_pct``, ``settling_time`` (2 % band) and
        ``steady_state_error`` (the mean error over the last 10 % of the samples after the step).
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
    return {
        "rise_time": rise,
        "overshoot_pct": overshoot,
        "settling_time": settling,
        "steady_state_error": float(np.mean(final - y[-tail:])),
    }


HOLD_MIN_STEP = 0.01
"""Holds whose level changed by less than this fraction of the reference range are not scored by :func:`hold_errors`."""


def hold_errors(episode: Episode) -> dict[str, float]:
    """How far the output ends each held level of a piecewise-constant reference from it.

    A hold is a run of samples at one reference level; its error is
    ``|y - r|`` at its last sample, relative to the level change that began
    it (holds that changed by less than :data:`HOLD_MIN_STEP` of the range are skipped).

    Parameters
    ----------
    episode : Episode
        An episode of a step-sequence reference (one output is scored: the first).

    Returns
    -------
    dict of str to float
        ``hold_error_pct``: the largest end-of-hold error as % of its step;
        ``hold_error``: the largest absolute one [output unit]; ``holds``: how many were scored.
    """
    reference, output = episode.reference[:, 0], episode.output[:, 0]
    span = float(episode.reference_range[1][0] - episode.reference_range[0][0])
    changes = np.flatnonzero(np.abs(np.diff(reference)) > 1e-12 * span)
    starts, ends = np.concatenate([[0], changes + 1]), np.concatenate([changes, [reference.size - 1]])
    previous = float(episode.initial_reference[0])
    relative, absolute = [], []
    for start, end in zip(starts.tolist(), ends.tolist()):
        level = float(reference[start])
        step, previous = abs(level - previous), level
        if step < HOLD_MIN_STEP * span:
            continue
        error = abs(float(output[end]) - level)
        relative.append(100.0 * error / step)
        absolute.append(error)
    return {
        "hold_error_pct": max(relative, default=np.nan),
        "hold_error": max(absolute, default=np.nan),
        "holds": float(len(relative)),
    }


def step_of(episode: Episode) -> tuple[float, float, float] | None:
    """Read a single-step reference off an episode.

    Parameters
    ----------
    episode : Episode

    Returns
    -------
    (float, float, float) or None
        ``(initial output, final reference, step time)``, or None if the reference never changes.
    """
    reference = episode.reference[:, 0]
    changed = np.flatnonzero(np.abs(reference - episode.initial_reference[0]) > 1e-12)
    if changed.size == 0:
        return None
    return float(episode.initial_output[0]), float(reference[-1]), float(episode.time[changed[0]] - episode.dt)


def score(episode: Episode, step: tuple[float, float, float] | None = None, holds: bool = False) -> dict[str, float]:
    """docs/design.md's metrics of one episode, as a flat dict.

    Tracking per output (suffixed ``[name]`` when there are several): ``rmse``,
    ``nrmse_pct`` (RMSE as % of the reference range), ``iae`` (integral of
    |e| dt), ``max_abs_error``; with ``step`` also the step-response metrics.
    Input: ``input_effort`` (mean |u - u_op|) and ``mean_abs_input_rate``
    [unit/s]. Per constraint ``c``: ``c.violating_steps``,
    ``c.violation_fraction``, ``c.peak``, ``c.integral`` (of the violation dt),
    ``c.first_violation_time`` (NaN if none). Compute: ``predict_mean``,
    ``predict_p99``, ``predict_max`` [s] and ``predict_over_dt_fraction``; and
    ``fallback_fraction``, ``return``; behind a safety filter also
    ``intervention_rate`` (fraction of steps it changed the action) and
    ``mean_action_change`` (mean |change|, normalized action units).

    Parameters
    ----------
    episode : Episode
    step : (float, float, float), optional
        ``(initial, final, step_time)`` of a step reference (:func:`step_of`).
    holds : bool
        Also score a step sequence's end-of-hold errors (:func:`hold_errors`).

    Returns
    -------
    dict of str to float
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
    if holds:
        out.update(hold_errors(episode))
    u = episode.input
    # The first step's rate counts from itself: the input before the episode is the operating input, not recorded.
    previous = np.vstack([u[:1], u[:-1]])
    out["input_effort"] = float(np.mean(np.abs(u - episode.input_operating_point)))
    out["mean_abs_input_rate"] = float(np.mean(np.abs(u - previous)) / dt)
    for name, values in episode.violations.items():
        # Counted against the solvers' accuracy (violation_tolerances); peaks and integrals are raw.
        tolerance = episode.violation_tolerance.get(name, VIOLATION_TOLERANCE * episode.violation_scale.get(name, 1.0))
        violating = values > tolerance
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
    if episode.interventions is not None and episode.action_change is not None:
        out["intervention_rate"] = float(np.mean(episode.interventions))
        out["mean_action_change"] = float(np.mean(episode.action_change))
    out["return"] = float(episode.reward.sum())
    return out


def worst_violation(metrics: Mapping[str, object]) -> float:
    """The largest fraction of steps violating any one constraint.

    Parameters
    ----------
    metrics : mapping
        A :func:`score` dict, or a row that contains one.

    Returns
    -------
    float
        ``max_c c.violation_fraction``, 0 when nothing is constrained.
    """
    return max((float(v) for k, v in metrics.items() if k.endswith(".violation_fraction") and v != ""), default=0.0)  # type: ignore[arg-type]


def summarize(values: Iterable[float], confidence: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """Mean and a bootstrap confidence interval (percentile method, ``scipy.stats.bootstrap``); NaNs are dropped.

    Parameters
    ----------
    values : iterable of float
        One value per episode.
    confidence : float
        Confidence level of the interval.
    seed : int
        Seed of the bootstrap resampling (the interval is reproducible).

    Returns
    -------
    mean, low, high : float
        With fewer than two finite values, or no spread, the interval is the mean itself; all NaN without a finite value.
    """
    data = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if data.size == 0:
        return (np.nan, np.nan, np.nan)
    mean = float(data.mean())
    if data.size < 2 or np.ptp(data) == 0:
        return (mean, mean, mean)
    # Percentile bootstrap with a fixed seed: the interval of a stored run can be recomputed exactly.
    result = stats.bootstrap(
        (data,), np.mean, confidence_level=confidence, n_resamples=2000, method="percentile", rng=np.random.default_rng(seed)
    )
    return (mean, float(result.confidence_interval.low), float(result.confidence_interval.high))


def t_interval(values: ArrayLike, confidence: float = 0.95) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Student's t interval of the mean over the first axis: for a few training seeds, where a bootstrap has too few values.

    Parameters
    ----------
    values : array_like, shape (seeds, ...)
        One value (or curve) per training seed.
    confidence : float
        Confidence level.

    Returns
    -------
    low, high : ndarray, shape (...)
        The mean itself with fewer than two seeds.
    """
    data = np.asarray(values, dtype=np.float64)
    mean = data.mean(axis=0)
    n = data.shape[0]
    if n < 2:
        return mean, mean
    half = stats.t.ppf(0.5 + confidence / 2, n - 1) * data.std(axis=0, ddof=1) / np.sqrt(n)
    return mean - half, mean + half
