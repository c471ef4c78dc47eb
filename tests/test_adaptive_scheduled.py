import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from controllers.mpc import AdaptiveMPCPolicy, MPCPolicy, MPCSettings, ScheduledMPCPolicy
from pam_envs import Step
from pam_envs.evaluation import rollout


def relinearized(plant):
    """``linearize`` of a linear plant, written the way the muscle's is: same matrices, operating point moved to
    the local model's equilibrium with ``u_op`` the given input (``x_op = x0 - A^-1 f0``)."""

    def linearize(x, u):
        drift = plant.a @ (x - plant.x_op) + plant.b @ (u - plant.u_op)
        return dataclasses.replace(plant, x_op=x - np.linalg.solve(plant.a, drift), u_op=np.asarray(u, dtype=np.float64))

    return linearize


def actions_of(policy, env, seed=0, steps=300):
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        action, _ = policy.predict(obs)
        out.append(action)
        obs, *_ = env.step(action)
    return np.array(out)


@pytest.mark.parametrize("solver, atol", [("daqp", 1e-7), ("osqp", 1e-4)])
def test_adaptive_mpc_is_plain_mpc_on_a_linear_plant(solver, atol):
    env = gym.make("PAM-v0", reference="random")
    plant = env.unwrapped.plant
    plain = MPCPolicy.from_env(env, solver=solver)
    adaptive = AdaptiveMPCPolicy.from_env(env, solver=solver, linearize=relinearized(plant))
    np.testing.assert_allclose(actions_of(adaptive, gym.make("PAM-v0", reference="random")), actions_of(plain, env), atol=atol)
    assert adaptive.skipped == 0


def test_adaptive_mpc_updates_osqp_matrices_in_place():
    env = gym.make("PAMNonlinear-v0", duration=2.0)
    policy = AdaptiveMPCPolicy.from_env(env, solver="osqp")
    rollout(env, policy, seed=0)
    solver = policy._solvers[0]
    workspace = solver._osqp
    assert solver.source is policy._designs[0].observation_qp and solver.source is not policy.nominal.observation_qp, (
        "the local model was loaded"
    )
    assert solver.resetups == 0 and solver._osqp is workspace


def test_fast_recondensed_qp_equals_the_generic_build():
    env = gym.make("PAMNonlinear-v0", limits={"voltage_rate": 300.0}, reference_preview=3)
    policy = AdaptiveMPCPolicy.from_env(env)
    rng = np.random.default_rng(0)
    checked = 0
    while checked < 10:
        state = [rng.uniform(0.005, 0.06), rng.uniform(-0.1, 0.1), rng.uniform(1.0, 6.0)]
        plant = env.unwrapped.params.linearize(state, [rng.uniform(0, 10)])
        try:
            generic = MPCPolicy.design(policy, plant).observation_qp
        except ValueError:  # a slack muscle: no steady state to track
            continue
        fast = policy.design(plant).observation_qp
        np.testing.assert_allclose(
            fast.hessian.toarray(), generic.hessian.toarray(), rtol=1e-12, atol=1e-12 * abs(generic.hessian).max()
        )
        np.testing.assert_array_equal(fast.constraint_matrix.toarray(), generic.constraint_matrix.toarray())
        for name in ("linear0", "linear_map", "lower0", "lower_map", "upper0", "upper_map"):
            np.testing.assert_allclose(getattr(fast, name), getattr(generic, name), rtol=1e-10, atol=1e-10, err_msg=name)
        checked += 1


def hold(env_id, policy, level, seconds=4.0):
    env = gym.make(env_id, reference=Step(level=level, time=0.0), duration=seconds)
    episode = rollout(env, policy(env), seed=0)
    return episode.output[-1, 0] - level


def test_adaptive_and_scheduled_hold_a_low_contraction_that_the_3_bar_model_misses():
    level = 0.010  # about 1.3 bar, where the muscle's gain is 1.7 times the 3 bar model's
    linear = hold("PAMNonlinear-v0", MPCPolicy.from_env, level)
    adaptive = hold("PAMNonlinear-v0", AdaptiveMPCPolicy.from_env, level)
    assert abs(linear) > 1e-3, f"the 3 bar model's targets are off by {linear} m"
    assert abs(adaptive) < 5e-5, "at an equilibrium the local model's target is the plant's"
    scheduled = hold("PAMNonlinear-v0", ScheduledMPCPolicy.from_env, level)
    assert abs(scheduled) < 0.3 * abs(linear)


def test_adaptive_mpc_keeps_its_last_model_where_the_muscle_is_slack():
    env = gym.make("PAMNonlinear-v0")
    policy = AdaptiveMPCPolicy.from_env(env)
    obs, _ = env.reset(seed=0, options={"x0": [0.04, 0.0, 0.1]})  # 0.1 bar at 40 mm: no muscle force, no gain
    action, _ = policy.predict(obs)
    assert policy.skipped == 1 and np.isfinite(action).all()


def test_blend_weights_are_continuous_and_sum_to_one():
    policy = ScheduledMPCPolicy.from_env(gym.make("PAMNonlinear-v0"))
    values = np.linspace(policy.points[0] - 0.01, policy.points[-1] + 0.01, 2001)
    blends = np.array([[dict(policy.weights(v)).get(i, 0.0) for i in range(len(policy.points))] for v in values])
    np.testing.assert_allclose(blends.sum(axis=1), 1.0)
    assert np.abs(np.diff(blends, axis=0)).max() < 0.01, "no jump in the blend"
    for i, point in enumerate(policy.points):
        assert dict(policy.weights(point))[i] == pytest.approx(1.0)


def test_scheduled_action_has_no_bump_between_designs():
    env = gym.make("PAMNonlinear-v0")
    policy = ScheduledMPCPolicy.from_env(env, solver="daqp")
    obs, _ = env.reset(seed=0)
    middle = 0.5 * (policy.points[1] + policy.points[2])
    actions = []
    for contraction in middle + np.linspace(-1e-3, 1e-3, 41):
        probe = obs.astype(np.float64).copy()
        probe[0] = contraction
        actions.append(policy.predict(probe)[0][0])
    assert np.abs(np.diff(actions)).max() < 0.05


def test_scheduled_mpc_with_one_model_everywhere_is_plain_mpc():
    env = gym.make("PAM-v0", reference="random")
    plant = env.unwrapped.plant
    shifted = relinearized(plant)(plant.x_op, plant.u_op + 1.0)  # the same model about the 6 V equilibrium
    assert shifted.x_op[0] > plant.x_op[0]
    settings = dataclasses.replace(MPCSettings.from_tuning(env.unwrapped.params.tuning), solver="daqp")
    scheduled = ScheduledMPCPolicy(
        [plant, shifted], env.unwrapped.limits, env.unwrapped.observation_layout, settings, schedule="contraction"
    )
    plain = MPCPolicy.from_env(env, solver="daqp")
    np.testing.assert_allclose(actions_of(scheduled, gym.make("PAM-v0", reference="random")), actions_of(plain, env), atol=1e-7)


def test_bad_scheduling_input_raises():
    env = gym.make("PAMNonlinear-v0")
    plant, limits, layout = env.unwrapped.plant, env.unwrapped.limits, env.unwrapped.observation_layout
    with pytest.raises(ValueError, match="at least two plants, got 1"):
        ScheduledMPCPolicy([plant], limits, layout, schedule="contraction")
    with pytest.raises(
        ValueError, match=r"unknown scheduling state 'angle'; valid names are \['contraction', 'velocity', 'pressure'\]"
    ):
        ScheduledMPCPolicy([plant, plant], limits, layout, schedule="angle")
    with pytest.raises(ValueError, match="must differ in 'contraction'"):
        ScheduledMPCPolicy([plant, plant], limits, layout, schedule="contraction")
    for cls in (ScheduledMPCPolicy, AdaptiveMPCPolicy):
        with pytest.raises(TypeError, match="PAMNonlinear-v0"):
            cls.from_env(gym.make("PAM-v0"))
    with pytest.raises(ValueError, match=r"unknown disturbance model 'wind'; valid models are \['output', 'input', 'load'\]"):
        AdaptiveMPCPolicy.from_env(env, offset_free="wind")


def test_adaptive_mpc_falls_back_to_its_soft_retry_when_the_bounds_cannot_hold():
    env = gym.make("PAMNonlinear-v0", limits={"contraction": (0.0, 0.03)}, duration=1.0)
    policy = AdaptiveMPCPolicy.from_env(env)
    obs, _ = env.reset(seed=0, options={"x0": [0.05, 0.0, 4.5]})  # 20 mm above the bound: no move brings it back in one step
    action, _ = policy.predict(obs)
    assert policy.diagnostics[0]["fallback"] == "soft" and np.isfinite(action).all()
    episode = rollout(env, policy, seed=0, options={"x0": [0.05, 0.0, 4.5]})
    assert episode.state[-1, 0] < 0.03, "back within the bound by the end"


def test_more_bad_options_raise():
    env = gym.make("PAMNonlinear-v0")
    with pytest.raises(ValueError, match=r"`min_gain_ratio` must be in \[0, 1\), got 1.5"):
        AdaptiveMPCPolicy.from_env(env, min_gain_ratio=1.5)
    with pytest.raises(TypeError, match=r"`linearize` must be a callable \(x, u\) -> LinearPlant, got str"):
        AdaptiveMPCPolicy.from_env(env, linearize="no")
    outputs = gym.make("PAMNonlinear-v0", observe="output")
    with pytest.raises(ValueError, match="linearizes at the measured state: make the env with observe='state'"):
        AdaptiveMPCPolicy.from_env(outputs)
    with pytest.raises(ValueError, match="blends on a measured state: make the env with observe='state'"):
        ScheduledMPCPolicy.from_env(outputs)
