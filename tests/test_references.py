import numpy as np
import pytest

from pam_envs.references import (
    ArrayReference,
    RandomReference,
    ReferenceSpec,
    Sine,
    Step,
    Steps,
    rate_limit,
)


def spec(n=1001, dt=0.01, low=0.005, high=0.055, start=0.0351, max_rate=0.1):
    return ReferenceSpec(n, dt, np.array([low]), np.array([high]), np.array([start]), np.array([max_rate]))


def test_random_reference_respects_its_rate_limit_and_starts_at_the_start_value():
    s = spec(n=2001, dt=0.01, max_rate=0.02)
    values = RandomReference().generate(s, np.random.default_rng(0))[:, 0]
    rates = np.abs(np.diff(np.concatenate([[0.0351], values]))) / s.dt
    assert rates.max() <= 0.02 + 1e-12, rates.max()
    assert abs(values[0] - 0.0351) <= 0.02 * s.dt + 1e-12
    assert values.max() - values.min() > 0.5 * 0.05 * 0.9, "fills most of the range"


def test_random_reference_is_band_limited():
    s = spec(n=4096, dt=0.01, max_rate=1e9)
    values = RandomReference(bandwidth=1.0).generate(s, np.random.default_rng(0))[:, 0]
    # Hann window: without it the ends' mismatch leaks power to every frequency.
    power = np.abs(np.fft.rfft((values - values.mean()) * np.hanning(values.size))) ** 2
    freqs = np.fft.rfftfreq(values.size, s.dt)
    above = power[freqs > 3.0].sum() / power.sum()
    assert above < 1e-3, f"{above:.2e} of the power lies above 3x the bandwidth"


def test_step_switches_at_its_time():
    values = Step(level=0.05, time=1.0).generate(spec(), np.random.default_rng(0))[:, 0]
    np.testing.assert_array_equal(values[:100], 0.0351)
    np.testing.assert_array_equal(values[100:], 0.05)


def test_steps_hold_each_level_for_the_interval():
    values = Steps(levels=[0.01, 0.02, 0.03], interval=0.5, start_time=1.0).generate(spec(), np.random.default_rng(0))[:, 0]
    np.testing.assert_array_equal(values[:100], 0.0351)
    np.testing.assert_array_equal(values[100:150], 0.01)
    np.testing.assert_array_equal(values[150:200], 0.02)
    np.testing.assert_array_equal(values[200:], 0.03)


def test_random_steps_draw_the_asked_number_of_levels():
    values = Steps(n_levels=4).generate(spec(), np.random.default_rng(0))[:, 0]
    assert len(np.unique(values)) == 5  # the start value plus four levels


def test_sine_has_its_frequency_and_amplitude():
    values = Sine(frequency=0.5, amplitude=0.01, offset=0.03, phase=0.0).generate(spec(), np.random.default_rng(0))[:, 0]
    t = np.arange(1001) * 0.01
    np.testing.assert_allclose(values, 0.03 + 0.01 * np.sin(np.pi * t))


def test_array_reference_holds_its_last_value_and_resamples():
    held = ArrayReference([0.01, 0.02]).generate(spec(n=5), np.random.default_rng(0))[:, 0]
    np.testing.assert_array_equal(held, [0.01, 0.02, 0.02, 0.02, 0.02])
    resampled = ArrayReference([0.01, 0.03], dt=0.04).generate(spec(n=5), np.random.default_rng(0))[:, 0]
    np.testing.assert_allclose(resampled, [0.01, 0.015, 0.02, 0.025, 0.03])


def test_rate_limit_moves_at_most_max_step():
    out = rate_limit(np.array([[1.0], [1.0], [-1.0]]), 0.5, [0.0])
    np.testing.assert_allclose(out[:, 0], [0.5, 1.0, 0.5])


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: ArrayReference([0.01, np.nan]), "reference array must be finite"),
        (lambda: ArrayReference(np.zeros((0,))), r"shape \(n,\) or \(n, channels\) with n >= 1, got \(0,\)"),
        (lambda: ArrayReference([0.01], dt=-1.0), r"`dt` of a reference array must be positive \[s\], got -1.0"),
        (lambda: ArrayReference(np.zeros((3, 2))).generate(spec(), None), r"must have 1 channel\(s\), got 2"),
        (
            lambda: Steps(levels=[0.01], interval=-1.0).generate(spec(), None),
            r"Steps `interval` must be > 0 \[s\], got -1.0",
        ),
        (lambda: Steps(n_levels=0).generate(spec(), np.random.default_rng(0)), r"Steps `n_levels` must be >= 1, got 0"),
        (
            lambda: RandomReference(bandwidth=80.0).generate(spec(), np.random.default_rng(0)),
            r"`bandwidth` must be in \(0, 50.0\) Hz for dt=0.01, got 80.0",
        ),
        (
            lambda: RandomReference(fill=1.5).generate(spec(), np.random.default_rng(0)),
            r"RandomReference `fill` must be in \(0, 1\], got 1.5",
        ),
    ],
)
def test_bad_reference_arguments_raise(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_default_sine_respects_the_rate_limit():
    s = spec(n=2001, dt=0.001, low=-91.0, high=91.0, start=0.0, max_rate=100.0)
    values = Sine().generate(s, np.random.default_rng(0))[:, 0]
    rate = np.abs(np.diff(values)).max() / s.dt
    assert rate <= 100.0 * 1.001, rate
