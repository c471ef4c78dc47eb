import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from pam_envs import PAMEnv, PAMParams


def test_registered_ids_build_the_pam_env():
    assert isinstance(gym.make("PAM-v0").unwrapped, PAMEnv)
    assert isinstance(gym.make("pam_envs:PAM-v0").unwrapped, PAMEnv)


def test_operating_point_with_operating_input_stays_there():
    p = PAMParams()
    env = gym.make("PAM-v0")
    _, info = env.reset(seed=0)
    np.testing.assert_allclose(info["state"], [0.0351, 0.0, 3.0])
    action = np.array([2 * p.operating_voltage / 10.0 - 1.0], dtype=np.float32)  # 5 V on [0, 10] V
    for _ in range(200):
        _, _, _, _, info = env.step(action)
    assert info["input"][0] == pytest.approx(p.operating_voltage)
    np.testing.assert_allclose(info["state"], [0.0351, 0.0, 3.0], atol=1e-12)


@pytest.mark.parametrize("voltage", [2.0, 7.5])
def test_constant_input_reaches_the_dc_gain(voltage):
    p = PAMParams()
    env = gym.make("PAM-v0", duration=5.0)
    env.reset(seed=0)
    action = np.array([voltage / 5.0 - 1.0], dtype=np.float32)
    for _ in range(env.unwrapped.episode_steps):
        _, _, _, _, info = env.step(action)
    du = info["input"][0] - p.operating_voltage
    expected = p.force_gain * p.regulator_gain * du / p.stiffness
    assert info["state"][0] - p.operating_contraction == pytest.approx(expected, rel=1e-6)
    assert info["state"][2] == pytest.approx(p.regulator_gain * info["input"][0], rel=1e-9)
    assert info["state"][1] == pytest.approx(0.0, abs=1e-9)


def test_report_preset_has_the_report_values():
    p = PAMParams.report()
    assert (p.mass, p.damping, p.stiffness, p.regulator_gain, p.time_constant) == (0.03, 0.5, 0.04, 0.6, 0.05)
    assert p.force_gain == pytest.approx(2000 * 3.14e-4)
    env = gym.make("PAM-v0", params="report")
    lim = env.unwrapped.limits
    np.testing.assert_array_equal(lim.state_upper, [1, 1000, 1000])
    np.testing.assert_array_equal([lim.input_lower[0], lim.input_upper[0]], [-6000, 6000])
    assert lim.input_rate[0] * p.dt == pytest.approx(200.0), "the report bounds |du| by 200 per step"
    assert env.unwrapped.episode_steps == 250


@pytest.mark.parametrize("field", ["mass", "time_constant", "dt", "stiffness"])
def test_non_positive_parameters_raise_naming_field_and_value(field):
    with pytest.raises(ValueError, match=rf"PAMParams\.{field} must be a positive finite number, got -2.0"):
        dataclasses.replace(PAMParams(), **{field: -2.0})


@pytest.mark.parametrize("field", ["voltage_bounds", "pressure_bounds", "contraction_bounds"])
def test_inverted_bounds_raise_naming_field(field):
    with pytest.raises(ValueError, match=rf"PAMParams\.{field} must be finite with low < high, got \(6.0, 0.0\)"):
        dataclasses.replace(PAMParams(), **{field: (6.0, 0.0)})


def test_unknown_preset_lists_the_valid_ones():
    with pytest.raises(ValueError, match=r"valid presets are \['default', 'report'\]"):
        gym.make("PAM-v0", params="festo")
