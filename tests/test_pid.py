import gymnasium as gym
import numpy as np
import pytest

from controllers import PIDPolicy, simc_gains


def test_simc_gains_follow_the_rules_on_the_dc_motor():
    plant = gym.make("DCMotor-v0").unwrapped.plant
    slow, fast = sorted(1 / np.abs(np.linalg.eigvals(plant.a)), reverse=True)
    gain = -(plant.c @ np.linalg.solve(plant.a, plant.b))[0, 0]
    delay = plant.dt / 2
    tau_c = max(delay, fast)
    kp, ki, kd = simc_gains(plant)
    assert kp == pytest.approx(slow / (gain * (tau_c + delay)))
    assert kp / ki == pytest.approx(min(slow, 4 * (tau_c + delay)))
    assert kd / kp == pytest.approx(fast)
    # DC gain of the report's motor: c / (R b + c^2) rad/s per volt.
    assert gain == pytest.approx(3.9 / (0.705 * 0.0963 + 3.9**2))


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_integral_action_removes_the_offset_of_a_constant_disturbance(env_id):
    level = 40.0 if env_id == "DCMotor-v0" else 0.045
    disturbance = 100.0 if env_id == "DCMotor-v0" else 30.0
    env = gym.make(
        env_id, reference=np.full(20000, level), disturbance=disturbance, duration=3.0 if env_id == "DCMotor-v0" else 8.0
    )
    pid = PIDPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(pid.predict(obs)[0])
        done = terminated or truncated
    assert info["output"][0] == pytest.approx(level, rel=1e-4), info["output"]


def test_anti_windup_leaves_saturation_quickly_after_an_unreachable_reference():
    # 55 mm needs 7.95 V; capped at 7 V the error persists for 5 s while the actuator saturates.
    reference = np.concatenate([np.full(500, 0.055), np.full(500, 0.0351)])
    env = gym.make("PAM-v0", reference=reference, limits={"voltage": (0.0, 7.0)})
    pid = PIDPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    inputs = []
    for _ in range(env.unwrapped.episode_steps):
        obs, _, _, _, info = env.step(pid.predict(obs)[0])
        inputs.append(info["input"][0])
    inputs = np.array(inputs)
    assert np.all(inputs[300:499] == pytest.approx(7.0)), "saturated while the reference is unreachable"
    released = np.argmax(inputs[499:] < 7.0 - 1e-9)
    assert released * env.unwrapped.dt <= 0.05, f"left saturation after {released} steps"
    assert info["output"][0] == pytest.approx(0.0351, abs=1e-4)


def test_episode_start_resets_the_integrator():
    env = gym.make("PAM-v0", reference=np.full(2000, 0.05))
    pid = PIDPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    first = pid.predict(obs)[0]
    for _ in range(50):
        obs, *_ = env.step(pid.predict(obs)[0])
    fresh, _ = env.reset(seed=0)
    np.testing.assert_array_equal(pid.predict(fresh, episode_start=np.array([True]))[0], first)
    assert not np.array_equal(PIDPolicy.from_env(env).predict(obs)[0], pid.predict(obs)[0])


def test_rate_bound_limits_each_move():
    env = gym.make("PAM-v0", reference=np.full(2000, 0.055), limits={"voltage_rate": 20.0})
    pid = PIDPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    for _ in range(20):
        obs, _, _, _, info = env.step(pid.predict(obs)[0])
        # float32 actions quantize the input to ~3e-7 V, i.e. 3e-5 V/s at dt = 10 ms.
        assert info["violations"]["voltage_rate"] <= 1e-4, info["violations"]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(kp=float("nan")), r"`kp` must be finite, got nan"),
        (dict(kp=0.0, ki=1.0), r"`kp` must be nonzero when `ki` or `kd` is"),
        (dict(derivative_filter=0.0), r"`derivative_filter` must be a positive number, got 0.0"),
    ],
)
def test_bad_gains_raise_naming_them(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PIDPolicy.from_env(gym.make("PAM-v0"), **kwargs)
