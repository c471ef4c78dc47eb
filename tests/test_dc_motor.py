import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from pam_envs import DCMotorEnv, DCMotorParams


def test_registered_id_builds_the_dc_motor_env():
    env = gym.make("DCMotor-v0")
    assert isinstance(env.unwrapped, DCMotorEnv)
    assert env.unwrapped.plant.state_names == ("current", "speed")
    assert env.unwrapped.episode_steps == 2000


def test_constant_voltage_reaches_the_analytic_steady_state():
    p = DCMotorParams()
    env = gym.make("DCMotor-v0", duration=3.0)
    env.reset(seed=0)
    voltage = 100.0
    action = np.array([voltage / p.voltage_limit], dtype=np.float32)  # range is symmetric
    for _ in range(env.unwrapped.episode_steps):
        _, _, _, _, info = env.step(action)
    current, speed = info["state"]
    assert info["input"][0] == pytest.approx(voltage, rel=1e-6)
    assert current == pytest.approx(p.friction * speed / p.machine_constant, rel=1e-6)
    assert voltage == pytest.approx(p.resistance * current + p.machine_constant * speed, rel=1e-6)
    assert speed == pytest.approx(p.machine_constant * voltage / (p.resistance * p.friction + p.machine_constant**2), rel=1e-6)


def test_load_torque_lowers_the_steady_speed_as_the_model_says():
    p = DCMotorParams()
    torque = 100.0
    env = gym.make("DCMotor-v0", duration=3.0, disturbance=torque)
    env.reset(seed=0)
    for _ in range(env.unwrapped.episode_steps):
        _, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
    # u = 0: c i = b w + T and R i + c w = 0  =>  w = -R T / (R b + c^2).
    expected = -p.resistance * torque / (p.resistance * p.friction + p.machine_constant**2)
    assert info["state"][1] == pytest.approx(expected, rel=1e-6)
    assert info["disturbance"][0] == torque


def test_rest_with_zero_voltage_stays_at_rest():
    env = gym.make("DCMotor-v0")
    env.reset(seed=0)
    for _ in range(100):
        _, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
    np.testing.assert_array_equal(info["state"], [0.0, 0.0])


def test_report_preset_has_the_report_values():
    p = DCMotorParams.report()
    assert (p.resistance, p.inductance, p.machine_constant, p.inertia, p.friction) == (0.705, 0.00905, 3.9, 2.0, 0.0963)
    assert (p.dt, p.voltage_limit, p.current_limit) == (0.004, 1e4, 1e4)
    env = gym.make("DCMotor-v0", params="report")
    assert env.unwrapped.episode_steps == 50


@pytest.mark.parametrize("field", ["resistance", "inductance", "inertia", "dt", "duration", "current_limit"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_non_positive_parameters_raise_naming_field_and_value(field, value):
    with pytest.raises(ValueError, match=rf"DCMotorParams\.{field} must be a positive finite number, got {value}"):
        dataclasses.replace(DCMotorParams(), **{field: value})


def test_inverted_reference_range_raises():
    with pytest.raises(ValueError, match=r"DCMotorParams\.reference_range must be finite with low < high, got \(10.0, -10.0\)"):
        DCMotorParams(reference_range=(10.0, -10.0))


def test_unknown_preset_lists_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown preset 'seed' for DCMotorParams; valid presets are \['default', 'report'\]"):
        gym.make("DCMotor-v0", params="seed")
    with pytest.raises(TypeError, match=r"`params` must be a DCMotorParams or a preset name"):
        gym.make("DCMotor-v0", params=3)
