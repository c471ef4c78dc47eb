import gymnasium as gym
import numpy as np
import pytest
from conftest import ENV_IDS, PRESETS

from controllers import LQRPolicy, dlqr


def model(env_id, preset):
    env = gym.make(env_id, params=preset)
    return env, env.unwrapped.plant


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("preset", PRESETS)
def test_riccati_residual_is_zero_and_closed_loop_is_stable(env_id, preset):
    env, plant = model(env_id, preset)
    policy = LQRPolicy.from_env(env)
    a, b, q, r, p = plant.ad, plant.bd, policy.q, policy.r, policy.riccati
    residual = a.T @ p @ a - a.T @ p @ b @ np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a) + q - p
    assert np.abs(residual).max() <= 1e-8 * np.abs(p).max(), np.abs(residual).max()
    radius = np.max(np.abs(np.linalg.eigvals(a - b @ policy.gain)))
    assert radius < 1.0, radius


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_dlqr_matches_python_control(env_id):
    control = pytest.importorskip("control")
    _, plant = model(env_id, "default")
    q, r = np.diag(np.arange(1.0, plant.n_states + 1)), np.eye(1) * 0.1
    k, p = dlqr(plant.ad, plant.bd, q, r)
    k_ref, p_ref, _ = control.dlqr(plant.ad, plant.bd, q, r)
    np.testing.assert_allclose(k, k_ref, rtol=1e-8)
    np.testing.assert_allclose(p, p_ref, rtol=1e-8)


def test_tracking_law_equals_the_reports_pregain():
    env, plant = model("DCMotor-v0", "report")
    policy = LQRPolicy.from_env(env)
    closed = plant.ad - plant.bd @ policy.gain
    dc_gain = plant.c @ np.linalg.solve(np.eye(2) - closed, plant.bd)
    np.testing.assert_allclose(policy.reference_gain, 1.0 / dc_gain, rtol=1e-10)


def test_lqr_reaches_a_constant_reference_without_offset():
    env = gym.make("PAM-v0", reference=np.full(2000, 0.045), duration=5.0)
    policy = LQRPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    for _ in range(env.unwrapped.episode_steps):
        obs, _, _, _, info = env.step(policy.predict(obs)[0])
    assert info["output"][0] == pytest.approx(0.045, abs=1e-7)


def test_seed_preset_weights_are_the_reports():
    env = gym.make("PAM-v0", params="report")
    policy = LQRPolicy.from_env(env)
    np.testing.assert_array_equal(np.diag(policy.q), [1e4, 10, 100])
    np.testing.assert_array_equal(policy.r, [[1.0]])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(q=[1.0, -1.0]), r"`q` must be positive semidefinite, its smallest eigenvalue is -1"),
        (dict(r=0.0), r"`r` must be positive definite"),
        (dict(q=[1.0, 2.0, 3.0]), r"`q` must be a scalar, a diagonal of length 2 or a \(2, 2\) matrix, got shape \(3,\)"),
        (dict(q=[[1.0, 2.0], [0.0, 1.0]]), r"`q` must be symmetric"),
        (dict(r=np.nan), r"`r` must be finite"),
    ],
)
def test_bad_weights_raise_naming_them(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LQRPolicy.from_env(gym.make("DCMotor-v0"), **kwargs)


def test_dlqr_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"`b` must have shape \(2, nu\), got \(3, 1\)"):
        dlqr(np.eye(2), np.ones((3, 1)), np.eye(2), np.eye(1))


def test_from_env_rejects_an_env_without_a_model():
    with pytest.raises(TypeError, match=r"lacks \['plant', 'limits', 'observation_layout'\]"):
        LQRPolicy.from_env(gym.make("CartPole-v1"))
