"""Bad arguments anywhere in the public API get a TypeError or ValueError that names the argument.

An audit fed about 870 bad values (wrong types, NaN, inf, negative, wrong
shapes) to the envs' keyword arguments, reset and step, the controllers'
predict, the MPC settings, the reference generators and the EMG chain; before
these checks about 85 distinct messages came from numpy, scipy or Python
("ufunc 'isfinite' not supported", "cannot unpack non-iterable float",
"float division by zero") without naming what was wrong.
"""

import math

import gymnasium as gym
import numpy as np
import pytest

import pam_envs  # noqa: F401
from controllers import LQRPolicy, MPCPolicy, PIDPolicy
from controllers.mpc import MPCSettings
from pam_envs import EMGProcessing, EMGReference
from pam_envs.references import RandomReference, Sine, Step, Steps

WRONG = ["x", [1.0, 2.0], {"a": 1}, None, math.nan, math.inf]


def refused(make, name):
    with pytest.raises((TypeError, ValueError)) as caught:
        make()
    assert name in str(caught.value), (name, str(caught.value))


ENV_NUMBERS = ["duration", "parameter_spread", "rate_weight", "violation_weight"]


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0", "PAMNonlinear-v0"])
@pytest.mark.parametrize("name", ENV_NUMBERS)
@pytest.mark.parametrize("value", [v for v in WRONG if v is not None] + [-1.0])
def test_env_numbers_of_the_wrong_type_or_range_are_named(env_id, name, value):
    refused(lambda: gym.make(env_id, **{name: value}), name)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"reference": {"a": 1}}, "reference"),
        ({"disturbance": {"a": 1}}, "disturbance"),
        ({"disturbance": True}, "disturbance"),
        ({"disturbance": "x"}, "disturbance"),
        ({"terminate_on_violation": "yes"}, "terminate_on_violation"),
        ({"measurement_noise": {"contraction": "x"}}, "measurement_noise"),
        ({"limits": {"contraction": "x"}}, "contraction"),
        ({"duration": 1e9}, "duration"),
    ],
)
def test_env_arguments_of_the_wrong_kind_are_named(kwargs, name):
    refused(lambda: gym.make("PAM-v0", **kwargs), name)


@pytest.mark.parametrize("options", ["not a dict", {"x0": "a"}, {"x0": [math.nan] * 3}, {"reference": {"a": 1}}])
def test_reset_options_are_named(options):
    env = gym.make("PAM-v0")
    name = "options" if isinstance(options, str) else next(iter(options))
    refused(lambda: env.reset(seed=0, options=options), name)


@pytest.mark.parametrize("cls", [LQRPolicy, MPCPolicy, PIDPolicy])
@pytest.mark.parametrize("observation", ["a", [[1.0, 2.0]], np.zeros((0, 5)), np.full(5, np.nan), np.zeros(6)])
def test_controllers_name_a_bad_observation(cls, observation):
    env = gym.make("PAM-v0")
    policy = cls.from_env(env)
    refused(lambda: policy.predict(observation), "observation")


@pytest.mark.parametrize(
    ("field", "value"),
    [("q", "x"), ("r", [1.0, 2.0]), ("r_delta", math.nan), ("horizon", 0), ("solver", "x"), ("backoff", -1.0)],
)
def test_mpc_settings_name_the_field(field, value):
    env = gym.make("PAM-v0")
    refused(lambda: MPCPolicy.from_env(env, settings=MPCSettings(**{field: value})), field)


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_unknown_solver_settings_are_refused(solver):
    env = gym.make("PAM-v0")
    settings = MPCSettings(solver=solver, solver_settings={"bogus": 1})
    refused(lambda: MPCPolicy.from_env(env, settings=settings).predict(env.reset(seed=0)[0]), "bogus")


@pytest.mark.parametrize(
    ("make", "name"),
    [
        (lambda v: Step(level=v), "level"),
        (lambda v: Step(initial=v), "initial"),
        (lambda v: Step(time=v), "time"),
        (lambda v: Steps(levels=v), "levels"),
        (lambda v: Steps(interval=v), "interval"),
        (lambda v: Steps(start_time=v), "start_time"),
        (lambda v: Steps(n_levels=v), "n_levels"),
        (lambda v: Steps(phase=v), "phase"),
        (lambda v: Steps(jitter=v), "jitter"),
        (lambda v: Sine(frequency=v), "frequency"),
        (lambda v: Sine(amplitude=v), "amplitude"),
        (lambda v: Sine(offset=v), "offset"),
        (lambda v: Sine(phase=v), "phase"),
        (lambda v: RandomReference(bandwidth=v), "bandwidth"),
        (lambda v: RandomReference(max_rate=v), "max_rate"),
        (lambda v: RandomReference(fill=v), "fill"),
        (lambda v: EMGProcessing(band=v), "band"),
        (lambda v: EMGProcessing(band_order=v), "band_order"),
        (lambda v: EMGProcessing(notch=v), "notch"),
        (lambda v: EMGProcessing(notch_quality=v), "notch_quality"),
        (lambda v: EMGProcessing(envelope_cutoff=v), "envelope_cutoff"),
        (lambda v: EMGProcessing(delay=v), "delay"),
        (lambda v: EMGProcessing(mvc=v), "mvc"),
        (lambda v: EMGReference(warmup=v), "warmup"),
    ],
)
@pytest.mark.parametrize("value", ["x", {"a": 1}, math.nan])
def test_reference_and_emg_settings_name_the_field(make, name, value):
    refused(lambda: make(value), name)


@pytest.mark.parametrize(
    ("make", "name"), [(lambda: Step(level=[1, 2, 3]), "level"), (lambda: EMGProcessing(mvc=(1, 2, 3)), "mvc")]
)
def test_a_value_per_channel_of_the_wrong_count_is_named(make, name):
    generator = make()
    reference = EMGReference(processing=generator) if isinstance(generator, EMGProcessing) else generator
    refused(lambda: gym.make("PAM-v0", reference=reference).reset(seed=0), name)
