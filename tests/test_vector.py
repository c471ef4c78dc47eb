"""The native batched env: every sub-env equals the single env with the same seed, bit for bit."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import pam_envs  # noqa: F401
from pam_envs.muscle import SCALAR_BELOW, MuscleStack
from pam_envs.pam_nonlinear import PAMNonlinearParams
from pam_envs.simulation import LinearSimulator
from pam_envs.vector import PAMVectorEnv, TrackingVectorEnv

EVERY_OPTION = {
    "DCMotor-v0": dict(
        duration=0.05,
        reference="emg",
        reference_preview=3,
        measurement_noise={"current": 0.5, "speed": 0.2},
        disturbance="step",
        parameter_spread=0.3,
        limits={"voltage_rate": 1e5, "current": 60.0},
        observe="output",
        rate_weight=0.05,
    ),
    "PAM-v0": dict(
        duration=0.3,
        reference="emg-file",
        reference_preview=2,
        measurement_noise={"contraction": 1e-3, "pressure": 0.01},
        disturbance="random",
        parameter_spread=0.4,
        limits={"voltage_rate": 20.0},
        violation_weight=2.0,
    ),
    "PAMNonlinear-v0": dict(
        duration=0.3,
        reference="steps",
        reference_preview=2,
        measurement_noise={"contraction": 1e-3},
        disturbance="random",
        parameter_spread=0.3,
        limits={"voltage_rate": 30.0},
        observe="output",
    ),
}
INFO_ARRAYS = ("state", "output", "reference", "input", "input_requested", "disturbance", "saturated", "time")


def assert_same_step(batched, single, i):
    obs, reward, terminated, truncated, info = batched
    s_obs, s_reward, s_terminated, s_truncated, s_info = single
    assert np.array_equal(obs[i], s_obs)
    assert obs[i].dtype == s_obs.dtype
    assert reward[i] == s_reward and terminated[i] == s_terminated and truncated[i] == s_truncated
    for key in INFO_ARRAYS:
        assert np.array_equal(info[key][i], s_info[key]), key
        assert info[f"_{key}"][i]
    assert set(info["violations"]) - {k for k in info["violations"] if k.startswith("_")} == set(s_info["violations"])
    for name, value in s_info["violations"].items():
        assert info["violations"][name][i] == value, name


@pytest.mark.parametrize(
    "env_id, n", [(env_id, 3) for env_id in EVERY_OPTION] + [("PAMNonlinear-v0", SCALAR_BELOW)], ids=lambda v: str(v)
)
def test_each_sub_env_is_the_single_env_bit_for_bit_over_two_episodes(env_id, n):
    # PAMNonlinear-v0 at SCALAR_BELOW sub-envs: the batched RK4 (fewer step the muscles one by one).
    kwargs = EVERY_OPTION[env_id] if n < SCALAR_BELOW else {**EVERY_OPTION[env_id], "duration": 0.1}
    vector = gym.make_vec(env_id, n, **kwargs)
    assert isinstance(vector.unwrapped, TrackingVectorEnv)
    singles = [gym.make(env_id, **kwargs).unwrapped for _ in range(n)]
    obs, info = vector.reset(seed=7)
    for i, env in enumerate(singles):
        s_obs, s_info = env.reset(seed=7 + i)
        assert np.array_equal(obs[i], s_obs)
        for key in ("state", "output", "reference", "time"):
            assert np.array_equal(info[key][i], s_info[key])
    rng = np.random.default_rng(0)
    ended = [False] * n
    saturated = 0
    for _ in range(2 * singles[0].episode_steps + 2):
        actions = rng.uniform(-1.4, 1.4, (n, 1)).astype(np.float32)  # beyond [-1, 1] sometimes: saturation
        batched = vector.step(actions)
        for i, env in enumerate(singles):
            if ended[i]:  # NextStep autoreset: this step reset the sub-env
                s_obs, s_info = env.reset()
                assert np.array_equal(batched[0][i], s_obs)
                assert batched[1][i] == 0.0 and not batched[2][i] and not batched[3][i]
                assert np.array_equal(batched[4]["state"][i], s_info["state"])
                ended[i] = False
                continue
            single = env.step(actions[i])
            assert_same_step(batched, single, i)
            saturated += single[4]["saturated"]
            ended[i] = single[2] or single[3]
    assert saturated > 0


def test_same_step_autoreset_returns_the_final_observation_and_the_next_episodes_first():
    kwargs = dict(duration=0.02, reference="steps")
    vector = gym.make_vec("DCMotor-v0", 2, autoreset_mode="SameStep", **kwargs)
    single = gym.make("DCMotor-v0", **kwargs).unwrapped
    vector.reset(seed=3)
    single.reset(seed=3)
    action = np.zeros((2, 1), dtype=np.float32)
    for _ in range(single.episode_steps):
        obs, _, _, truncated, info = vector.step(action)
        s_obs, _, _, s_truncated, _ = single.step(action[0])
    assert truncated[0] and s_truncated
    assert np.array_equal(info["final_obs"][0], s_obs) and info["_final_obs"].all()
    assert np.array_equal(obs[0], single.reset()[0])


def test_a_disabled_autoreset_refuses_to_step_an_ended_sub_env_until_it_is_reset():
    vector = gym.make_vec("DCMotor-v0", 2, autoreset_mode=AutoresetMode.DISABLED, duration=0.002)
    vector.reset(seed=0)
    vector.step(np.zeros((2, 1)))
    _, _, _, truncated, _ = vector.step(np.zeros((2, 1)))
    assert truncated.all()
    with pytest.raises(RuntimeError, match=r"sub-envs \[0, 1\] ended; reset them"):
        vector.step(np.zeros((2, 1)))
    vector.reset(options={"reset_mask": np.array([True, True])})
    vector.step(np.zeros((2, 1)))


def test_lean_infos_keep_observations_and_rewards():
    full = gym.make_vec("PAM-v0", 4, duration=0.2)
    lean = gym.make_vec("PAM-v0", 4, duration=0.2, infos="lean")
    full.reset(seed=1)
    lean.reset(seed=1)
    actions = np.random.default_rng(1).uniform(-1, 1, (4, 1))
    a, b = full.step(actions), lean.step(actions)
    for x, y in zip(a[:4], b[:4]):
        assert np.array_equal(x, y)
    assert b[4] == {} and "state" in a[4]


def test_sync_vectorization_is_still_there_and_agrees():
    native = gym.make_vec("PAM-v0", 2, duration=0.1)
    sync = gym.make_vec("PAM-v0", 2, vectorization_mode="sync", duration=0.1)
    assert isinstance(sync, gym.vector.SyncVectorEnv)
    obs_a, _ = native.reset(seed=5)
    obs_b, _ = sync.reset(seed=5)
    assert np.array_equal(obs_a, obs_b)
    for _ in range(5):
        actions = np.full((2, 1), 0.3, dtype=np.float32)
        assert np.array_equal(native.step(actions)[0], sync.step(actions)[0])


def test_bad_arguments_and_actions_are_named():
    with pytest.raises(ValueError, match=r"`num_envs` must be an integer >= 1, got 0"):
        PAMVectorEnv(0)
    with pytest.raises(ValueError, match=r"`infos` must be one of \['full', 'lean'\], got 'some'"):
        PAMVectorEnv(2, infos="some")
    with pytest.raises(ValueError, match=r"`autoreset_mode` must be one of"):
        PAMVectorEnv(2, autoreset_mode="later")
    with pytest.raises(ValueError, match="does not render"):
        PAMVectorEnv(2, render_mode="rgb_array")
    env = PAMVectorEnv(2)
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros((2, 1)))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 1\), got \(3, 1\)"):
        env.step(np.zeros((3, 1)))
    with pytest.raises(ValueError, match=r"actions must be finite; sub-envs \[1\]"):
        env.step(np.array([[0.0], [np.nan]]))
    with pytest.raises(ValueError, match=r"`seed` must be an int or a list of 2 seeds, got 3"):
        env.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match=r"`reset_mask` must have one bool per sub-env \(2\)"):
        env.reset(options={"reset_mask": [True]})


def test_a_handed_over_env_does_not_step_itself():
    env = gym.make("PAM-v0").unwrapped
    env.reset(seed=0)
    env.hand_over()
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(np.zeros(1, dtype=np.float32))
    env.reset(seed=0)
    env.step(np.zeros(1, dtype=np.float32))
    with pytest.raises(RuntimeError, match="hand_over\\(\\) needs a fresh reset"):
        env.hand_over()


def test_stacked_simulators_equal_their_parts_on_random_inputs():
    rng = np.random.default_rng(2)
    base = PAMNonlinearParams()
    params = [
        base.__class__(
            **{**base.__dict__, "hysteresis_force": 30.0 * (i % 2), "mass": base.mass * (1 + 0.3 * rng.uniform(-1, 1))}
        )
        for i in range(6)
    ]
    muscles = [p.simulator() for p in params]
    stack = MuscleStack(muscles, scalar_below=0)  # the batched RK4, not the scalar loop small stacks use
    z = np.stack(
        [
            rng.uniform(0, 0.07, 6),
            rng.normal(0, 0.05, 6),
            rng.uniform(0, 6, 6),
            rng.uniform(-2, 12, 6),
            rng.normal(0, 80, 6),
            np.ones(6),
        ]
    )
    for _ in range(20):
        out = stack.step(z)  # feature-major: one row per entry of z, one column per muscle
        expected = np.array([m.step(column) for m, column in zip(muscles, z.T)])
        assert np.array_equal(out.T, expected)
        z[:3], z[3] = expected[:, :3].T, rng.uniform(-2, 12, 6)
    assert np.array_equal(stack.hysteresis, [m.hysteresis for m in muscles]) and np.any(stack.hysteresis != 0)
    plants = [gym.make("DCMotor-v0", parameter_spread=0.3).unwrapped for _ in range(3)]
    linear = []
    for i, env in enumerate(plants):
        env.reset(seed=i)
        linear.append(LinearSimulator(env.simulated_params.plant()))
    lstack = LinearSimulator.stack(linear)
    z = rng.normal(size=(linear[0].transition.shape[1], 3))
    assert np.array_equal(lstack.step(z).T, np.array([s.step(column) for s, column in zip(linear, z.T)]))
    x, u = rng.normal(size=(2, 3)), rng.normal(size=(1, 3))
    assert np.array_equal(lstack.output(x, u).T, np.array([s.output(a, b) for s, a, b in zip(linear, x.T, u.T)]))


def test_linear_simulator_still_equals_the_matrix_product():
    # Summed term by term instead of by BLAS: the same maths to rounding.
    env = gym.make("PAM-v0").unwrapped
    simulator = LinearSimulator(env.plant)
    z = np.random.default_rng(3).normal(size=simulator.transition.shape[1])
    np.testing.assert_allclose(simulator.step(z), simulator.transition @ z, rtol=1e-14, atol=1e-15)


def test_the_batched_env_passes_gymnasiums_vector_conventions():
    env = gym.make_vec("PAMNonlinear-v0", 3, duration=0.05)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        for _ in range(8):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
            assert reward.shape == terminated.shape == truncated.shape == (3,)
    env.close()


def test_the_sb3_adapter_equals_dummy_vec_env_of_single_envs_and_trains_ppo():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from pam_envs.sb3_vec import SB3VecEnv

    kwargs = dict(duration=0.05, reference="emg", measurement_noise={"contraction": 1e-3})
    adapter = SB3VecEnv("PAM-v0", 3, **kwargs)
    dummy = DummyVecEnv([lambda: gym.make("PAM-v0", **kwargs) for _ in range(3)])
    adapter.seed(11)
    dummy.seed(11)
    assert np.array_equal(adapter.reset(), dummy.reset())
    rng = np.random.default_rng(4)
    ended = 0
    for _ in range(12):
        actions = rng.uniform(-1, 1, (3, 1)).astype(np.float32)
        a, b = adapter.step(actions), dummy.step(actions)
        for x, y in zip(a[:3], b[:3]):
            assert np.array_equal(x, y)
        for info_a, info_b in zip(a[3], b[3]):
            assert ("terminal_observation" in info_a) == ("terminal_observation" in info_b)
            if "terminal_observation" in info_b:
                ended += 1
                assert np.array_equal(info_a["terminal_observation"], info_b["terminal_observation"])
                assert info_a["TimeLimit.truncated"] == info_b["TimeLimit.truncated"]
    assert ended == 6  # two episodes of 5 steps each ended per env within 12 steps
    assert adapter.get_attr("plant")[0] is adapter.envs[0].plant
    model = PPO("MlpPolicy", adapter, n_steps=16, batch_size=48, n_epochs=1, seed=0)
    model.learn(96)
    assert model.num_timesteps >= 96
