"""The field's statistics for comparing methods (Agarwal et al., NeurIPS 2021, and their library ``rliable``).

Scores come as a matrix ``(runs, tasks)``: a run is one (training seed, episode) of a learned policy or one episode
of the others; a task is an env and scenario. The definitions are rliable's:

- :func:`iqm`: the interquartile mean, the mean of the middle 50 % of all scores (``scipy.stats.trim_mean`` at
  0.25 over the whole matrix);
- :func:`mean_of_means`: the mean over tasks of each task's mean;
- :func:`stratified_interval`: a percentile bootstrap interval that resamples the runs of each task independently
  (rliable's ``StratifiedBootstrap`` without task resampling);
- :func:`probability_of_improvement`: P(X > Y) per task as the Mann-Whitney U statistic over the pairs of runs,
  averaged over tasks;
- :func:`performance_profile`: the fraction of runs at or below each threshold, with a stratified bootstrap band.

``rliable`` itself does not install cleanly here: its bootstrap needs ``arch < 8``, which fails to import with
pandas 3. So these are written with numpy and SciPy, and ``tests/test_stats.py`` checks them against
``rliable.metrics`` (which imports without ``arch``) and against ``scipy.stats.bootstrap`` on one task.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.stats
from numpy.typing import ArrayLike, NDArray

__all__ = ["iqm", "mean_of_means", "performance_profile", "probability_of_improvement", "stratified_interval"]


def _matrix(scores: ArrayLike, name: str = "scores") -> NDArray[np.float64]:
    matrix = np.asarray(scores, dtype=np.float64)
    if matrix.ndim == 1:
        matrix = matrix[:, None]
    if matrix.ndim != 2 or matrix.shape[0] < 1 or matrix.shape[1] < 1:
        raise ValueError(f"`{name}` must be a (runs, tasks) matrix with at least one of each, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"`{name}` must be finite; it holds {int(np.sum(~np.isfinite(matrix)))} NaN or inf values")
    return matrix


def iqm(scores: ArrayLike) -> float:
    """The interquartile mean of all scores (rliable's ``aggregate_iqm``).

    Parameters
    ----------
    scores : array_like, shape (runs, tasks) or (runs,)

    Returns
    -------
    float
    """
    return float(scipy.stats.trim_mean(_matrix(scores), proportiontocut=0.25, axis=None))


def mean_of_means(scores: ArrayLike) -> float:
    """The mean over tasks of each task's mean score (rliable's ``aggregate_mean``).

    Parameters
    ----------
    scores : array_like, shape (runs, tasks) or (runs,)

    Returns
    -------
    float
    """
    return float(np.mean(np.mean(_matrix(scores), axis=0)))


def _resamples(matrix: NDArray[np.float64], reps: int, seed: int) -> NDArray[np.float64]:
    """``reps`` stratified resamples of a ``(runs, tasks)`` matrix: each task's runs drawn with replacement on their own."""
    runs, tasks = matrix.shape
    picks = np.random.default_rng(seed).integers(0, runs, size=(reps, runs, tasks))  # per replication, per task: which runs
    return np.take_along_axis(matrix[None, :, :], picks, axis=1)


def stratified_interval(
    scores: ArrayLike,
    statistic: Callable[[NDArray[np.float64]], float] = iqm,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """A percentile bootstrap interval of ``statistic``, resampling each task's runs on their own (stratified).

    Parameters
    ----------
    scores : array_like, shape (runs, tasks) or (runs,)
    statistic : callable
        Of a ``(runs, tasks)`` matrix: :func:`iqm` (default) or :func:`mean_of_means`.
    reps : int
        Bootstrap replications.
    confidence : float
        The interval's coverage.
    seed : int
        The resampling's seed (the same seed gives the same interval).

    Returns
    -------
    (float, float)
        The lower and upper bound.

    Raises
    ------
    ValueError
        For scores that are not a finite matrix, fewer than 2 replications, or a confidence outside (0, 1).
    """
    matrix = _matrix(scores)
    if reps < 2:
        raise ValueError(f"`reps` must be at least 2, got {reps}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"`confidence` must be in (0, 1), got {confidence}")
    resampled = _resamples(matrix, reps, seed)
    if statistic is iqm:  # the same statistic over each replication's scores, in one call
        values = scipy.stats.trim_mean(resampled.reshape(reps, -1), proportiontocut=0.25, axis=1)
    elif statistic is mean_of_means:
        values = resampled.mean(axis=1).mean(axis=1)
    else:
        values = np.array([statistic(sample) for sample in resampled])
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(values, [tail, 100.0 - tail])
    return float(low), float(high)


def probability_of_improvement(scores_x: ArrayLike, scores_y: ArrayLike) -> float:
    """P(X > Y): per task, the probability that a run of X scores above a run of Y, averaged over tasks.

    Higher scores are better here: give ``-J`` or ``-NRMSE`` to ask which method costs less.

    Parameters
    ----------
    scores_x, scores_y : array_like, shape (runs_x, tasks) and (runs_y, tasks)

    Returns
    -------
    float
        In [0, 1]; 0.5 for a task where both have the same scores.

    Raises
    ------
    ValueError
        For matrices with different numbers of tasks.
    """
    x, y = _matrix(scores_x, "scores_x"), _matrix(scores_y, "scores_y")
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"both methods need the same tasks: {x.shape[1]} against {y.shape[1]}")
    per_task = []
    for task in range(x.shape[1]):
        if np.array_equal(x[:, task], y[:, task]):
            per_task.append(0.5)
            continue
        u = scipy.stats.mannwhitneyu(x[:, task], y[:, task], alternative="greater").statistic
        per_task.append(float(u) / (x.shape[0] * y.shape[0]))
    return float(np.mean(per_task))


def performance_profile(
    gaps: ArrayLike, thresholds: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """rliable's performance profile of optimality gaps: the fraction of runs with gap <= tau, with a 95 % interval.

    Parameters
    ----------
    gaps : array_like, shape (runs, tasks)
    thresholds : array_like
        The taus.

    Returns
    -------
    fraction, low, high : ndarray, shape like ``thresholds``
        The interval is a stratified bootstrap (each task's runs resampled on their own, 1000 replications, seed 0).
    """
    gaps = _matrix(gaps, "gaps")
    fraction = np.mean(gaps.reshape(-1, 1) <= np.asarray(thresholds)[None, :], axis=0)
    resampled = _resamples(gaps, 1000, 0)
    replicated = np.mean(resampled.reshape(1000, -1)[:, :, None] <= np.asarray(thresholds)[None, None, :], axis=1)
    low, high = np.percentile(replicated, [2.5, 97.5], axis=0)
    return fraction, low, high
