"""The envs and controllers with the tools RL researchers already use: Gymnasium's wrappers, SB3's VecEnvs, fresh processes."""

import dataclasses
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec
from gymnasium.wrappers import TimeAwareObservation, TimeLimit
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from controllers import LQRPolicy, MPCPolicy
from pam_envs.emg import EMGProcessing, EMGReference
from pam_envs.pam import PAMParams
from pam_envs.pam_nonlinear import PAMNonlinearParams
from pam_envs.references import Sine, Steps

ENV_IDS = ["DCMotor-v0", "PAM-v0", "PAMNonlinear-v0"]


def wrappers(env):
    found = []
    while isinstance(env, gym.Wrapper):
        found.append(type(env))
        env = env.env
    return found


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_the_spec_carries_the_episode_length_and_no_time_limit_is_added(env_id):
    default = gym.make(env_id)
    assert (
        default.spec.max_episode_steps
        == default.unwrapped.episode_steps
        == round(default.unwrapped.duration / default.unwrapped.dt)
    )
    assert TimeLimit not in wrappers(default)
    short = gym.make(env_id, duration=50 * default.unwrapped.dt)
    assert short.spec.max_episode_steps == 50
    # Re-made from its own spec (as SB3 and the zoo do), it ends at the same step.
    again = gym.make(short.spec)
    assert again.unwrapped.episode_steps == 50


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_time_aware_observation_sees_the_real_episode_length(env_id):
    dt = gym.make(env_id).unwrapped.dt
    env = TimeAwareObservation(gym.make(env_id, duration=120 * dt))
    assert env.max_timesteps == 120
    obs, _ = env.reset(seed=0)
    steps, done = 0, False
    while not done:
        obs, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        steps += 1
        done = terminated or truncated
        assert obs[-1] <= env.max_timesteps
    assert steps == 120 and truncated and obs[-1] == 120


def test_a_fresh_process_makes_subprocess_envs_with_the_module_qualified_id():
    # Nothing imports pam_envs in this script: "pam_envs:PAM-v0" imports it, in the parent and in each forkserver worker.
    script = (
        "from stable_baselines3.common.env_util import make_vec_env\n"
        "from stable_baselines3.common.vec_env import SubprocVecEnv\n"
        "venv = make_vec_env('pam_envs:PAM-v0', n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)\n"
        "obs = venv.reset()\n"
        "print(obs.shape, venv.get_attr('episode_steps'))\n"
        "venv.close()\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "(2, 5) [1000, 1000]"
    # The bare id needs the import, which is why the README and train.py use the qualified one.
    bare = "import gymnasium as gym\ngym.make('PAM-v0')\n"
    failed = subprocess.run([sys.executable, "-c", bare], capture_output=True, text=True, timeout=120, check=False)
    assert failed.returncode != 0 and "NameNotFound" in failed.stderr


def test_mpc_from_a_subprocess_vec_env_scores_as_on_a_dummy_one():
    sub = make_vec_env("pam_envs:DCMotor-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        dummy = make_vec_env("pam_envs:DCMotor-v0", n_envs=2, seed=0, vec_env_cls=DummyVecEnv)
        remote, local = MPCPolicy.from_env(sub), MPCPolicy.from_env(dummy)
        np.testing.assert_array_equal(remote.plant.ad, local.plant.ad)
        rewards_sub, lengths_sub = evaluate_policy(remote, sub, n_eval_episodes=2, return_episode_rewards=True)
        rewards_dummy, lengths_dummy = evaluate_policy(local, dummy, n_eval_episodes=2, return_episode_rewards=True)
    finally:
        sub.close()
    assert lengths_sub == lengths_dummy == [2000, 2000]
    np.testing.assert_allclose(rewards_sub, rewards_dummy, rtol=1e-12)


def test_normalized_observations_are_refused_with_the_fix():
    normalized = VecNormalize(make_vec_env("PAM-v0", n_envs=1, seed=0))
    with pytest.raises(ValueError, match=r"VecNormalize normalizes this env's observations.*`vec_normalize.venv`"):
        MPCPolicy.from_env(normalized)
    # Built from the raw env and handed normalized observations: the applied input leaves its range.
    lqr = LQRPolicy.from_env(normalized.venv)
    with pytest.raises(ValueError, match=r"u_prev .* lies outside the input range .* look normalized"):
        evaluate_policy(lqr, normalized, n_eval_episodes=1)
    # Without observation normalization the controller is fine.
    assert isinstance(MPCPolicy.from_env(VecNormalize(make_vec_env("PAM-v0", n_envs=1), norm_obs=False)), MPCPolicy)


SAVED = [
    ("PAM-v0", lambda: {"params": dataclasses.replace(PAMParams(), mass=35.0), "reference": Sine(amplitude=0.01, frequency=0.5)}),
    ("PAMNonlinear-v0", lambda: {"params": PAMNonlinearParams(), "reference": Steps(levels=(0.01, 0.02), interval=1.0)}),
    ("DCMotor-v0", lambda: {"params": "report", "reference": EMGReference(processing=EMGProcessing(), warmup=1.0)}),
]


@pytest.mark.parametrize(("env_id", "kwargs"), SAVED, ids=[e for e, _ in SAVED])
def test_an_env_made_with_objects_is_made_again_from_its_saved_spec(env_id, kwargs):
    env = gym.make(env_id, **kwargs())
    again = gym.make(EnvSpec.from_json(env.spec.to_json()))  # the JSON holds the objects' fields as plain dicts
    assert again.unwrapped.params == env.unwrapped.params
    first, _ = env.reset(seed=7)
    second, _ = again.reset(seed=7)
    np.testing.assert_array_equal(first, second)
    action = env.action_space.sample()
    for _ in range(20):
        np.testing.assert_array_equal(env.step(action)[0], again.step(action)[0])


def test_a_dict_that_is_no_generators_fields_is_refused_naming_the_generators():
    with pytest.raises(
        TypeError, match=r"got a dict \{'amplitude': 1.0, 'speed': 2\}.*fields of one of \['Step', 'Steps', 'Sine'"
    ):
        gym.make("PAM-v0", reference={"amplitude": 1.0, "speed": 2})
    with pytest.raises(TypeError, match="PAMParams has no field 'weight'; its fields are"):
        gym.make("PAM-v0", params={"weight": 1.0})
