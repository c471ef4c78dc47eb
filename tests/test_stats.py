"""The evaluator's statistics against rliable's own definitions and SciPy's bootstrap."""

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pam_envs.evaluation.stats import iqm, mean_of_means, probability_of_improvement, stratified_interval


def rliable_metrics():
    return pytest.importorskip("rliable.metrics", reason="rliable is in the dev extra (its metrics import without arch)")


MATRICES = arrays(np.float64, st.tuples(st.integers(1, 12), st.integers(1, 4)), elements=st.floats(-1e3, 1e3))


@settings(max_examples=200, deadline=None)
@given(MATRICES)
def test_iqm_and_mean_are_rliables(scores):
    metrics = rliable_metrics()
    assert iqm(scores) == pytest.approx(float(metrics.aggregate_iqm(scores)), rel=1e-12, abs=1e-12)
    assert mean_of_means(scores) == pytest.approx(float(metrics.aggregate_mean(scores)), rel=1e-12, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(MATRICES, st.integers(1, 12), st.integers(0, 2**32 - 1))
def test_probability_of_improvement_is_rliables(x, runs_y, seed):
    metrics = rliable_metrics()
    y = np.random.default_rng(seed).normal(size=(runs_y, x.shape[1])) * 100
    y[: min(runs_y, x.shape[0]) // 2] = x[: min(runs_y, x.shape[0]) // 2]  # ties too
    assert probability_of_improvement(x, y) == pytest.approx(float(metrics.probability_of_improvement(x, y)), abs=1e-12)
    assert probability_of_improvement(x, x) == 0.5


def test_on_one_task_the_stratified_interval_is_scipys_percentile_bootstrap():
    scores = np.random.default_rng(3).gamma(2.0, 1.5, size=(40, 1))
    ours = stratified_interval(scores, mean_of_means, reps=20000, seed=1)
    theirs = scipy.stats.bootstrap((scores[:, 0],), np.mean, n_resamples=20000, method="percentile", rng=np.random.default_rng(2))
    width = theirs.confidence_interval.high - theirs.confidence_interval.low
    assert ours[0] == pytest.approx(theirs.confidence_interval.low, abs=0.05 * width)
    assert ours[1] == pytest.approx(theirs.confidence_interval.high, abs=0.05 * width)


def test_the_interval_is_stratified_by_task():
    # Two tasks of very different scale: resampling runs within each task keeps one task's runs from standing in
    # for the other's, so the interval of the mean is narrower than a bootstrap over all scores pooled.
    rng = np.random.default_rng(0)
    scores = np.column_stack([rng.normal(0.0, 1.0, 10), rng.normal(100.0, 1.0, 10)])
    low, high = stratified_interval(scores, mean_of_means, reps=4000)
    pooled = scipy.stats.bootstrap((scores.ravel(),), np.mean, n_resamples=4000, method="percentile", rng=rng)
    assert low <= mean_of_means(scores) <= high
    assert high - low < 0.2 * (pooled.confidence_interval.high - pooled.confidence_interval.low)
    assert stratified_interval(scores, reps=500, seed=7) == stratified_interval(scores, reps=500, seed=7)


def test_bad_scores_are_refused_naming_the_problem():
    with pytest.raises(ValueError, match="must be finite; it holds 1 NaN or inf"):
        iqm([[1.0, np.nan]])
    with pytest.raises(ValueError, match="both methods need the same tasks: 2 against 3"):
        probability_of_improvement(np.ones((3, 2)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="`confidence` must be in"):
        stratified_interval(np.ones((3, 2)), confidence=1.0)
