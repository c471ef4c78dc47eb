import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from controllers import LQRPolicy, MPCPolicy
from controllers.estimation import DisturbanceEstimator
from pam_envs import PAMParams
from pam_envs.evaluation import rollout


def final_error(env, policy):
    episode = rollout(env, policy, seed=0)
    return float(episode.output[-1, 0] - episode.reference[-1, 0])


@pytest.mark.parametrize("cls", [MPCPolicy, LQRPolicy])
def test_offset_free_removes_the_steady_state_error_of_a_constant_load(cls):
    step = 50.0  # rad/s, from rest
    errors = {}
    for offset_free in (False, True):
        env = gym.make("DCMotor-v0", reference=np.full(4000, step), disturbance=100.0, duration=3.0)
        errors[offset_free] = final_error(env, cls.from_env(env, offset_free=offset_free))
    assert abs(errors[False]) > 0.005 * step, errors
    assert abs(errors[True]) < 0.005 * step, errors


@pytest.mark.parametrize("cls", [MPCPolicy, LQRPolicy])
def test_offset_free_removes_the_steady_state_error_of_a_stiffer_muscle(cls):
    step = 0.045 - 0.0351  # m, from the operating point
    stiffer = dataclasses.replace(PAMParams(), stiffness=1.2 * PAMParams().stiffness)
    errors = {}
    for offset_free in (False, True):
        env = gym.make("PAM-v0", reference=np.full(2000, 0.045), duration=5.0, simulated_params=stiffer)
        errors[offset_free] = final_error(env, cls.from_env(env, offset_free=offset_free))
    assert abs(errors[False]) > 0.005 * step, errors
    assert abs(errors[True]) < 0.005 * step, errors


def test_filter_covariance_solves_its_riccati_equation_and_matches_simulation():
    plant = gym.make("PAM-v0").unwrapped.plant
    q = np.diag([1e-8, 1e-6, 1e-4, 1e-8])
    r = np.array([[1e-8]])
    estimator = DisturbanceEstimator(plant, process_noise=q, measurement_noise=r)
    a, c, p = estimator.a, estimator.c, estimator.prior_covariance
    residual = a @ p @ a.T - a @ p @ c.T @ np.linalg.solve(c @ p @ c.T + r, c @ p @ a.T) + q - p
    assert np.abs(residual).max() <= 1e-9 * np.abs(p).max()
    # Simulate the augmented model with exactly these noises; the error covariance after each correction must match.
    rng = np.random.default_rng(0)
    n = 40_000
    truth, estimate, errors = np.zeros(4), np.zeros(4), []
    root_q, root_r = np.sqrt(np.diag(q)), np.sqrt(np.diag(r))
    for _ in range(n):
        truth = a @ truth + root_q * rng.standard_normal(4)
        y = c @ truth + root_r * rng.standard_normal(1)
        prior = a @ estimate
        estimate = prior + estimator.gain @ (y - c @ prior)
        errors.append(truth - estimate)
    sample = np.cov(np.array(errors[1000:]).T)
    np.testing.assert_allclose(np.diag(sample), np.diag(estimator.posterior_covariance), rtol=0.1)


def test_exact_model_and_no_noise_reproduce_the_true_state():
    env = gym.make("DCMotor-v0", duration=0.5)
    estimator = DisturbanceEstimator(env.unwrapped.plant)
    lqr = LQRPolicy.from_env(env)
    obs, info = env.reset(seed=0)
    estimate = estimator.initial(info["state"])
    for _ in range(env.unwrapped.episode_steps):
        obs, _, _, _, info = env.step(lqr.predict(obs)[0])
        estimate = estimator.update(estimate, info["input"], estimator.measurement(info["state"]))
        np.testing.assert_allclose(estimator.state(estimate), info["state"], atol=1e-9)
        assert np.abs(estimator.disturbance(estimate)).max() < 1e-9


def test_bad_estimator_settings_raise_saying_so():
    plant = gym.make("PAM-v0").unwrapped.plant
    with pytest.raises(ValueError, match=r"`process_noise` must be positive semidefinite"):
        DisturbanceEstimator(plant, process_noise=[1.0, -1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"`measurement_noise` must be positive definite"):
        DisturbanceEstimator(plant, measurement_noise=0.0)
    with pytest.raises(
        ValueError,
        match=r"measuring \['pressure'\] cannot see part of the state \(the state \+ disturbance model has rank 2 of 4\)",
    ):
        DisturbanceEstimator(plant, measured=["pressure"])
    with pytest.raises(ValueError, match=r"unknown measured state\(s\) \['angle'\]"):
        DisturbanceEstimator(plant, measured=["angle"])
    with pytest.raises(
        ValueError, match=r"offset-free tracking needs the outputs \['contraction'\] among the measured quantities \['velocity'\]"
    ):
        MPCPolicy.from_env(gym.make("PAM-v0"), offset_free=DisturbanceEstimator(plant, measured=["velocity"]))


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_an_outputs_only_observation_passes_the_checkers(env_id):
    import warnings

    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, observe="output", reference_preview=2)
    layout = env.unwrapped.observation_layout
    assert set(layout) == {"output", "u_prev", "reference"} and env.observation_space.shape == (4,)
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs[layout["output"]], info["output"], rtol=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
        sb3_check_env(env)


@pytest.mark.parametrize("name", ["mpc", "lqr", "pid"])
def test_controllers_track_from_the_outputs_alone(name):
    from controllers import PIDPolicy

    cls = {"mpc": MPCPolicy, "lqr": LQRPolicy, "pid": PIDPolicy}[name]
    stiffer = dataclasses.replace(PAMParams(), stiffness=1.2 * PAMParams().stiffness)
    env = gym.make("PAM-v0", observe="output", reference=np.full(2000, 0.045), duration=5.0, simulated_params=stiffer)
    policy = cls.from_env(env)
    # PID reads the measured output itself; the state-feedback controllers need an estimate of the state.
    assert (policy.observer is None) == (name == "pid"), "an outputs-only observation switches the state observer on"
    assert abs(final_error(env, policy)) < 0.005 * (0.045 - 0.0351)


def test_an_estimator_on_other_quantities_is_refused_for_an_outputs_only_observation():
    env = gym.make("PAM-v0", observe="output")
    estimator = DisturbanceEstimator(env.unwrapped.plant, measured=["contraction", "velocity"])
    with pytest.raises(
        ValueError, match=r"the observation holds only the outputs \['contraction'\]; the estimator must measure exactly those"
    ):
        MPCPolicy.from_env(env, offset_free=estimator)
    with pytest.raises(ValueError, match=r"`observe` must be 'state' or 'output', got 'both'"):
        gym.make("PAM-v0", observe="both")
