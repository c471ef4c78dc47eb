import warnings

import gymnasium as gym
import numpy as np
import pytest
from conftest import ALL_ENV_IDS
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from pam_envs import PAMEnv, Steps


def test_gymnasium_and_sb3_check_env_pass_without_warnings(env_id_preset):
    env_id, preset = env_id_preset
    env = gym.make(env_id, params=preset)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)
        sb3_check_env(env)


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_check_env_passes_with_every_option_on(env_id):
    env = gym.make(
        env_id,
        render_mode="rgb_array",
        reference="random",
        reference_preview=5,
        disturbance="random",
        parameter_spread=0.2,
        measurement_noise={gym.make(env_id).unwrapped.plant.state_names[0]: 1e-3},
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)
        sb3_check_env(env)


def rollout(env, seed, n=None, action_seed=0):
    rng = np.random.default_rng(action_seed)
    obs, info = env.reset(seed=seed)
    record = [(obs, None, info)]
    for _ in range(n or env.unwrapped.episode_steps):
        action = rng.uniform(-1.1, 1.1, env.action_space.shape).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        record.append((obs, reward, info))
        if terminated or truncated:
            break
    return record


def assert_same(a, b):
    for (obs_a, rew_a, info_a), (obs_b, rew_b, info_b) in zip(a, b, strict=True):
        np.testing.assert_array_equal(obs_a, obs_b)
        assert rew_a == rew_b
        assert info_a.keys() == info_b.keys()
        for key in info_a:
            if key == "violations":
                assert info_a[key] == info_b[key]
            else:
                np.testing.assert_array_equal(info_a[key], info_b[key], err_msg=key)


OPTIONS = dict(reference="random", disturbance="random", parameter_spread=0.1)


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_same_seed_same_episode_on_two_instances(env_id):
    noise = {gym.make(env_id).unwrapped.plant.state_names[-1]: 0.01}
    first = rollout(gym.make(env_id, measurement_noise=noise, **OPTIONS), seed=7, n=300)
    second = rollout(gym.make(env_id, measurement_noise=noise, **OPTIONS), seed=7, n=300)
    assert_same(first, second)


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_different_seeds_give_different_episodes(env_id):
    env = gym.make(env_id, **OPTIONS)
    a = rollout(env, seed=1, n=100)
    b = rollout(env, seed=2, n=100)
    references_a = np.array([info["reference"] for _, _, info in a])
    references_b = np.array([info["reference"] for _, _, info in b])
    assert not np.allclose(references_a, references_b)
    assert not np.allclose(a[-1][2]["disturbance"], b[-1][2]["disturbance"])
    assert not np.allclose(env.unwrapped.simulated_params.plant().a, gym.make(env_id).unwrapped.plant.a)


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_raises_naming_it(env_id, bad):
    env = gym.make(env_id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"action must be finite, got \[{bad}\]"):
        env.step(np.array([bad], dtype=np.float32))


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
@pytest.mark.parametrize("shape", [(2,), (1, 1), (0,)])
def test_wrongly_shaped_action_raises_naming_the_shape(env_id, shape):
    env = gym.make(env_id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"action must have shape \(1,\), got \({', '.join(map(str, shape))},?\)"):
        env.unwrapped.step(np.zeros(shape, dtype=np.float32))


def test_scalar_action_is_accepted_for_a_single_input():
    env = gym.make("PAM-v0")
    env.reset(seed=0)
    _, _, _, _, info = env.unwrapped.step(0.0)
    assert info["input"][0] == pytest.approx(5.0)


@pytest.mark.parametrize("action, applied", [(1.5, 400.0), (-3.0, -400.0), (0.5, 200.0)])
def test_out_of_range_action_saturates_and_is_flagged(action, applied):
    env = gym.make("DCMotor-v0")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([action], dtype=np.float32))
    assert info["input"][0] == pytest.approx(applied)
    assert info["input_requested"][0] == pytest.approx(400.0 * action, rel=1e-6)
    assert info["saturated"] is (abs(action) > 1)


def test_state_past_a_bound_reports_the_violation_magnitude():
    env = gym.make("DCMotor-v0")
    plant = env.unwrapped.plant
    x0 = np.array([0.0, 130.0])  # 30 rad/s over the 100 rad/s bound
    env.reset(seed=0, options={"x0": x0})
    _, _, _, _, info = env.step(np.array([0.25], dtype=np.float32))
    x1 = plant.ad @ x0 + plant.bd @ [100.0]
    np.testing.assert_allclose(info["state"], x1)
    assert info["violations"]["speed"] == pytest.approx(x1[1] - 100.0, rel=1e-12)
    assert info["violations"]["speed"] > 25.0
    assert info["violations"]["current"] == pytest.approx(max(0.0, abs(x1[0]) - 96.0))


def test_pam_lower_bound_violation_and_rate_violation():
    env = gym.make("PAM-v0", limits={"voltage_rate": 100.0})
    env.reset(seed=0, options={"x0": [-0.01, 0.0, 3.0]})
    _, _, _, _, info = env.step(np.array([1.0], dtype=np.float32))  # 5 V -> 10 V in 10 ms
    assert info["violations"]["contraction"] == pytest.approx(-info["state"][0], rel=1e-12)
    assert info["violations"]["voltage_rate"] == pytest.approx(5.0 / 0.01 - 100.0)
    assert info["violations"]["pressure"] == 0.0


def test_limits_override_is_monitored_and_rendered_in_violations():
    env = gym.make("DCMotor-v0", params="report", limits={"current": 1000})
    assert env.unwrapped.limits.state_upper[0] == 1000
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1.0], dtype=np.float32))  # 1e4 V on a motor at rest
    assert info["violations"]["current"] == pytest.approx(info["state"][0] - 1000.0)


def test_terminate_on_violation_ends_the_episode():
    env = gym.make("DCMotor-v0", params="report", limits={"current": 10}, terminate_on_violation=True)
    env.reset(seed=0)
    _, _, terminated, truncated, _ = env.step(np.array([1.0], dtype=np.float32))
    assert terminated is True and truncated is False


def test_reward_is_the_documented_quadratic_cost():
    env = gym.make("PAM-v0", limits={"voltage_rate": 100.0})
    env.reset(seed=0, options={"x0": [0.07, 0.0, 3.0]})
    _, reward, _, _, info = env.step(np.array([1.0], dtype=np.float32))
    u = env.unwrapped
    error = (info["output"][0] - info["reference"][0]) / 0.05
    rate = 5.0 / 10.0
    low, high = u.observation_space.low[0], u.observation_space.high[0]
    violation = info["violations"]["contraction"] / (float(high) - float(low)) + info["violations"]["voltage_rate"] / 100.0
    assert reward == pytest.approx(-(error**2 + 0.01 * rate**2 + violation), rel=1e-5)


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_observation_layout_and_preview(env_id):
    preview = 4
    env = gym.make(env_id, reference_preview=preview, reference="random")
    u = env.unwrapped
    layout = u.observation_layout
    nx, ny = u.plant.n_states, u.plant.n_outputs
    assert layout["state"] == slice(0, nx) and layout["u_prev"] == slice(nx, nx + 1)
    assert layout["reference"] == slice(nx + 1, nx + 1 + preview * ny)
    assert env.observation_space.shape == (nx + 1 + preview * ny,)
    obs, _ = env.reset(seed=3)
    window = obs[layout["reference"]]
    for _ in range(preview):
        obs, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
        np.testing.assert_allclose(info["reference"][0], window[0], rtol=1e-6)
        np.testing.assert_allclose(obs[layout["state"]], info["state"], rtol=1e-6)
        np.testing.assert_allclose(obs[layout["u_prev"]], info["input"], rtol=1e-6)
        np.testing.assert_allclose(obs[layout["reference"]][:-1], window[1:], rtol=1e-6)
        window = obs[layout["reference"]]


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_episode_truncates_after_duration_and_observations_stay_in_the_space(env_id):
    env = gym.make(env_id, duration=0.5, reference="random", disturbance="random", parameter_spread=0.3)
    record = rollout(env, seed=0)
    assert len(record) - 1 == env.unwrapped.episode_steps == round(0.5 / env.unwrapped.dt)
    assert all(obs in env.observation_space for obs, _, _ in record)
    assert record[-1][2]["time"] == pytest.approx(0.5)


def test_mismatch_changes_the_simulated_plant_but_not_the_nominal_one():
    env = gym.make("PAM-v0", parameter_spread=0.2)
    nominal = env.unwrapped.plant.a.copy()
    env.reset(seed=0)
    simulated = env.unwrapped.simulated_params.plant()
    np.testing.assert_array_equal(env.unwrapped.plant.a, nominal)
    ratio = simulated.a[1, 0] / nominal[1, 0]  # k/m with k and m each within 20 %
    assert ratio != 1.0 and 0.8 / 1.2 <= ratio <= 1.2 / 0.8


def test_measurement_noise_perturbs_the_observation_only():
    std = 0.002
    env = gym.make("PAM-v0", measurement_noise={"contraction": std})
    env.reset(seed=0)
    errors = []
    for _ in range(2000):
        obs, _, _, truncated, info = env.step(np.zeros(1, dtype=np.float32))
        errors.append(obs[0] - info["state"][0])
        assert obs[2] == pytest.approx(info["state"][2], rel=1e-6), "noise only on contraction"
        if truncated:
            env.reset()
    assert np.std(errors) == pytest.approx(std, rel=0.1)


def test_given_steps_reference_is_followed_exactly():
    env = gym.make("PAM-v0", params="report", reference=Steps(levels=[1, 0.25, 0.7], interval=0.14, start_time=1.0))
    env.reset(seed=0)
    refs = [env.step(np.zeros(1, dtype=np.float32))[4]["reference"][0] for _ in range(70)]
    times = np.arange(1, 71) * 0.02
    expected = np.select([times < 1.0 - 1e-9, times < 1.14 - 1e-9, times < 1.28 - 1e-9], [0.0, 1.0, 0.25], 0.7)
    np.testing.assert_allclose(refs, expected)


def test_reset_reference_option_overrides_for_one_episode():
    env = gym.make("DCMotor-v0", reference="steps")
    env.reset(seed=0, options={"reference": np.full(3000, 42.0)})
    assert env.step(np.zeros(1, dtype=np.float32))[4]["reference"][0] == 42.0
    env.reset(seed=0)
    assert env.step(np.zeros(1, dtype=np.float32))[4]["reference"][0] != 42.0


def test_unknown_reference_name_lists_the_valid_ones():
    with pytest.raises(
        ValueError,
        match=r"unknown reference 'emgg'; valid names are \['emg', 'emg-file', 'emg-fresh', 'joint-file', 'random', 'sine', 'step', 'steps'\]",
    ):
        gym.make("PAM-v0", reference="emgg")


def test_reference_outside_the_range_raises_with_the_value():
    env = gym.make("PAM-v0", reference=[0.035, 0.2])
    with pytest.raises(ValueError, match=r"reference value 0.2 at t=0.01 s lies outside the range \[0.005, 0.055\]"):
        env.reset(seed=0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(reference_preview=0), r"`reference_preview` must be an integer >= 1, got 0"),
        (dict(reference_preview=2.5), r"`reference_preview` must be an integer >= 1, got 2.5"),
        (dict(duration=0.0), r"`duration` must be at least one sample time \(0.01 s\), got 0.0"),
        (dict(parameter_spread=1.5), r"`parameter_spread` must be in \[0, 1\), got 1.5"),
        (
            dict(measurement_noise={"angle": 0.1}),
            r"unknown state 'angle' in `measurement_noise`; valid names are \['contraction', 'velocity', 'pressure'\]",
        ),
        (
            dict(measurement_noise={"pressure": -0.1}),
            r"`measurement_noise\['pressure'\]` must be a standard deviation >= 0, got -0.1",
        ),
        (dict(limits={"current": 10}), r"unknown limit name 'current'"),
        (dict(rate_weight=-1.0), r"`rate_weight` must be a finite number >= 0, got -1.0"),
    ],
)
def test_bad_env_options_raise_naming_them(kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make("PAM-v0", **kwargs)


def test_unsupported_render_mode_raises():
    with pytest.raises(ValueError, match=r"`render_mode` must be None or one of \['rgb_array', 'human'\], got 'ansi'"):
        PAMEnv(render_mode="ansi")


def test_bad_reset_options_raise():
    env = gym.make("DCMotor-v0")
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) \['x_0'\]; valid options are \['reference', 'x0'\]"):
        env.reset(options={"x_0": [0, 0]})
    with pytest.raises(ValueError, match=r"option `x0` must be a finite array of shape \(2,\) \(current, speed\), got \[1.0\]"):
        env.reset(options={"x0": [1.0]})
    with pytest.raises(ValueError, match=r"option `x0` = \[0.0, 1000000.0\] lies outside the observation bounds"):
        env.reset(options={"x0": [0.0, 1e6]})


def test_step_after_the_end_raises():
    env = gym.make("PAM-v0", duration=0.02)
    env.reset(seed=0)
    env.step(np.zeros(1, dtype=np.float32))
    _, _, _, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
    assert truncated
    with pytest.raises(RuntimeError, match=r"call reset\(\) first"):
        env.unwrapped.step(np.zeros(1, dtype=np.float32))


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_render_draws_an_rgb_picture_of_the_episode(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(50):
        env.step(np.full(1, 0.3, dtype=np.float32))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape == first.shape and not np.array_equal(frame, first), "the traces must have been drawn"


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_render_updates_in_place_give_the_picture_drawn_fresh(env_id):
    # The env keeps one figure and redraws only its traces; a new figure of the same history must look the same,
    # including after a trace left the first y-range (here: a reference step far beyond it widens the axes).
    from pam_envs._render import EpisodeView

    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    core = env.unwrapped
    for k in range(120):
        env.step(np.full(1, 0.9 if k < 60 else -0.9, dtype=np.float32))
        if k % 40 == 0:
            env.render()
    core.history["output"][-1] = core.history["output"][-1] + 10 * (core.reference_range[1] - core.reference_range[0])
    frame = env.render()
    layout = core.observation_layout["state"]
    fresh = EpisodeView(
        core.plant, core.limits, duration=core.duration, output_range=core.reference_range,
        state_range=(core.observation_space.low[layout], core.observation_space.high[layout]),
    ).update(core.history, title=f"{type(core).__name__}  t = {core.history['time'][-1]:.3f} s")  # fmt: skip
    np.testing.assert_array_equal(frame, fresh)


def test_human_mode_draws_a_window_without_new_dependencies(monkeypatch):
    import matplotlib
    import matplotlib.pyplot as plt

    matplotlib.use("Agg")  # no screen here: the window is drawn but not shown
    env = gym.make("DCMotor-v0", render_mode="human", duration=0.2)
    assert not isinstance(env, gym.wrappers.HumanRendering), "human mode must not need pygame's wrapper"
    before = set(plt.get_fignums())
    env.reset(seed=0)
    frames = []
    monkeypatch.setattr(env.unwrapped, "_frame", lambda real=env.unwrapped._frame: frames.append(1) or real())
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        done = terminated or truncated
    assert env.render() is None
    # After reset: one frame per 1/30 s of simulated time (6 in 0.2 s, the last at the final step), and render()'s.
    assert len(frames) == 7
    assert len(set(plt.get_fignums()) - before) == 1
    env.close()
    assert set(plt.get_fignums()) == before


def test_disturbance_on_a_plant_without_one_is_rejected():
    with pytest.raises(ValueError, match="no disturbance input"):
        import dataclasses

        from pam_envs.plant import Limits, LinearPlant
        from pam_envs.tracking import TrackingEnv

        @dataclasses.dataclass(frozen=True)
        class Tiny:
            uncertain_fields = ()
            duration: float = 1.0
            reference_range: tuple = (-1.0, 1.0)
            reference_max_rate: float = 1.0
            disturbance_range: tuple = (-1.0, 1.0)

            def plant(self):
                return LinearPlant([[-1.0]], [[1.0]], [[1.0]], [[0.0]], 0.1, ["x"], ["u"], ["x"], ["-"], ["-"], ["-"])

            def limits(self):
                return Limits(["u"], [-1.0], [1.0], ["x"], [-2.0], [2.0])

        TrackingEnv(Tiny(), disturbance=1.0)


def test_simulated_params_set_the_true_plant_and_must_match_the_plant_type():
    from pam_envs import DCMotorParams, PAMParams

    stiffer = PAMParams(stiffness=20000.0)
    env = gym.make("PAM-v0", simulated_params=stiffer)
    assert env.unwrapped.simulated_params.plant().a[1, 0] == pytest.approx(-20000.0 / 40.0)
    assert env.unwrapped.plant.a[1, 0] == pytest.approx(-16461.0 / 40.0), "controllers keep the nominal model"
    with pytest.raises(TypeError, match=r"`simulated_params` must be a PAMParams like `params`, got DCMotorParams"):
        gym.make("PAM-v0", simulated_params=DCMotorParams())


def test_a_disturbance_generator_is_used_as_given():
    from pam_envs import Step as StepSignal

    env = gym.make("DCMotor-v0", disturbance=StepSignal(level=50.0, time=0.1, initial=0.0), duration=0.2)
    env.reset(seed=0)
    loads = [env.step(np.zeros(1, dtype=np.float32))[4]["disturbance"][0] for _ in range(200)]
    assert loads[0] == 0.0 and loads[-1] == 50.0


def test_nonlinear_env_with_hysteresis_passes_both_check_envs_without_warnings():
    import dataclasses

    from pam_envs import PAMNonlinearParams

    env = gym.make(
        "PAMNonlinear-v0", params=dataclasses.replace(PAMNonlinearParams(), hysteresis_force=30.0), parameter_spread=0.2
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)
        sb3_check_env(env)


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_an_env_pickles_and_deep_copies_mid_episode(env_id):
    import copy
    import pickle

    env = gym.make(env_id, reference="random", disturbance="random", parameter_spread=0.1)
    env.reset(seed=3)
    action = np.array([0.2], dtype=np.float32)
    env.step(action)
    twins = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    expected = env.step(action)[0]
    for twin in twins:
        assert twin.unwrapped.observation_layout == env.unwrapped.observation_layout
        np.testing.assert_array_equal(twin.step(action)[0], expected)
    with pytest.raises(AttributeError, match="read-only"):
        env.unwrapped.observation_layout.state = slice(0, 1)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"measurement_noise": 0.01},
            r"`measurement_noise` must be a mapping of name to value, e.g. \{'contraction': 2e-4\}; got float 0.01",
        ),
        ({"limits": [0.0, 0.06]}, r"`limits` must be a mapping of name to value, e.g. \{'current': 60.0\}; got list"),
    ],
)
def test_env_options_of_the_wrong_type_raise_a_type_error_naming_them(kwargs, message):
    with pytest.raises(TypeError, match=message):
        gym.make("PAM-v0", **kwargs)


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
@pytest.mark.parametrize("name", ["emg", "emg-file", "stress"])
def test_an_episode_of_a_seed_is_the_same_episode_for_every_preview(env_id, name):
    """The information settings differ in what a controller sees, not in what it tracks: same reference, same rewards."""
    from pam_envs.evaluation import scenario

    rewards, references = [], []
    for preview in (1, 7):
        env = scenario(name).make_env(env_id, reference_preview=preview, disturbance="random")
        env.reset(seed=3)
        core = env.unwrapped
        data = core.episode_data()
        references.append((data.reference, data.disturbance))
        steps = core.episode_steps
        actions = np.random.default_rng(0).uniform(-1, 1, (steps, env.action_space.shape[0])).astype(np.float32)
        rewards.append([env.step(a)[1] for a in actions])
    (r1, d1), (r7, d7) = references
    steps = r1.shape[0] - 2
    np.testing.assert_array_equal(r7[: steps + 2], r1)
    np.testing.assert_array_equal(d7[: steps + 2], d1)
    # Past the episode's end the longer preview sees the last sample held.
    np.testing.assert_array_equal(r7[steps + 2 :], np.repeat(r1[-1:], 6, axis=0))
    np.testing.assert_array_equal(rewards[0], rewards[1])
