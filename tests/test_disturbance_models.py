"""Disturbance models of offset-free control: exact on their own augmented model, refused when blind, and what they buy.

The last tests are issue 13's "must show" on the envs themselves: the load
model keeps the motor's current bound under load steps where the output
model does not, and every offset-free MPC ends held levels on the muscle
within 0.5 % of the step under force disturbances and a stiffness off by 30 %.
"""

import dataclasses
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from controllers import MPCPolicy, make_policy
from controllers.estimation import DISTURBANCE_MODELS, DisturbanceEstimator, make_observer
from controllers.mpc import KoopmanMPCPolicy, MPCSettings
from controllers.mpc.linear import tightened
from pam_envs import PAMNonlinearParams, PAMParams
from pam_envs.evaluation import hold_errors, rollout, score
from pam_envs.plant import LinearPlant

CASES = [("DCMotor-v0", "output"), ("DCMotor-v0", "input"), ("DCMotor-v0", "load"), ("PAM-v0", "input"), ("PAM-v0", "load")]


def augmented_truth(plant, g, h, measure, d, steps, rng):
    """Simulate ``x+ = x_op + Ad (x - x_op) + Bd (u - u_op) + G d``, ``y = Cm x + H d`` with random inputs, no noise."""
    x = plant.x_op + 0.1 * np.abs(plant.x_op + 1.0) * rng.standard_normal(plant.n_states)
    states, inputs, measurements = [x], [], []
    for _ in range(steps):
        u = plant.u_op + 0.2 * np.abs(plant.u_op + 1.0) * rng.standard_normal(plant.n_inputs)
        x = plant.x_op + plant.ad @ (x - plant.x_op) + plant.bd @ (u - plant.u_op) + g @ d
        states.append(x), inputs.append(u), measurements.append(measure @ x + h @ d)
    return states, inputs, measurements


@pytest.mark.parametrize(("env_id", "model"), CASES)
def test_a_noise_free_augmented_model_is_tracked_exactly(env_id, model):
    plant = gym.make(env_id).unwrapped.plant
    measured = None if model == "output" else plant.state_names
    estimator = DisturbanceEstimator(plant, model, measured=measured)
    # The truth is built here from the plant's matrices, not from the estimator's.
    g = {"output": np.zeros((plant.n_states, len(plant.output_names))), "input": plant.bd, "load": plant.ed}[model]
    measure = plant.c if model == "output" else np.eye(plant.n_states)
    h = np.eye(measure.shape[0]) if model == "output" else np.zeros((measure.shape[0], g.shape[1]))
    rng = np.random.default_rng(1)
    d = rng.uniform(0.5, 1.5, g.shape[1]) * (
        1.0 / np.maximum(np.abs(measure @ g).max(axis=0), 1e-300) * 1e-2 if model != "output" else 1.0
    )
    states, inputs, measurements = augmented_truth(plant, g, h, measure, d, 3000, rng)

    # Started at the truth, the estimate stays on it at every step.
    estimate = np.concatenate([states[0], d])
    for k, (u, y) in enumerate(zip(inputs, measurements)):
        estimate = estimator.update(estimate, u, y)
        scale = 1.0 + np.abs(states[k + 1])
        assert np.all(np.abs(estimator.state(estimate) - states[k + 1]) <= 1e-9 * scale), k
        np.testing.assert_allclose(estimator.disturbance(estimate), d, rtol=1e-9, atol=1e-12)

    # Started knowing nothing of the disturbance, it converges onto the truth.
    estimate = estimator.initial(states[0])
    for u, y in zip(inputs, measurements):
        estimate = estimator.update(estimate, u, y)
    np.testing.assert_allclose(estimator.disturbance(estimate), d, rtol=1e-9)
    np.testing.assert_allclose(estimator.state(estimate), states[-1], rtol=1e-9, atol=1e-12)


def double_integrator():
    return LinearPlant(
        a=[[0.0, 1.0], [0.0, 0.0]], b=[[0.0], [1.0]], c=[[1.0, 0.0]], d=[[0.0]], dt=0.01,
        state_names=["position", "velocity"], input_names=["force"], output_names=["position"],
        state_units=["m", "m/s"], input_units=["N"], output_units=["m"],
    )  # fmt: skip


def test_a_disturbance_the_measurements_cannot_see_is_named():
    # An integrator's output offset looks exactly like a shifted position: the offset cannot be told apart.
    with pytest.raises(ValueError, match=r"cannot see the disturbance\(s\) \['output disturbance on position'\]"):
        DisturbanceEstimator(double_integrator(), "output")
    # The input model on the same plant is seen: a constant force shows as an acceleration.
    assert DisturbanceEstimator(double_integrator(), "input").n_disturbances == 1


def test_bad_disturbance_settings_raise_naming_the_value_and_the_choices():
    plant = gym.make("DCMotor-v0").unwrapped.plant
    with pytest.raises(ValueError, match=r"unknown disturbance model 'wind'; valid models are \['output', 'input', 'load'\]"):
        DisturbanceEstimator(plant, "wind")
    assert list(DISTURBANCE_MODELS) == ["output", "input", "load"]
    layout = gym.make("DCMotor-v0").unwrapped.observation_layout
    with pytest.raises(ValueError, match=r"unknown disturbance model 'wind'; valid models are"):
        make_observer(plant, layout, "wind")
    with pytest.raises(ValueError, match=r"unknown disturbance model 'wind'"):
        make_policy("mpc-of:wind", gym.make("DCMotor-v0"))
    with pytest.raises(ValueError, match=r"unknown measured state\(s\) \['torque'\]; valid names are \['current', 'speed'\]"):
        DisturbanceEstimator(plant, "load", measured=["current", "torque"])
    with pytest.raises(
        ValueError, match=r"`process_noise` must be a scalar, a diagonal of length 3 or a \(3, 3\) matrix, got shape \(2,\)"
    ):
        DisturbanceEstimator(plant, "load", measured=["current", "speed"], process_noise=[1.0, 1.0])
    with pytest.raises(ValueError, match=r"`process_noise` must be positive semidefinite, its smallest eigenvalue is -1"):
        DisturbanceEstimator(plant, "load", measured=["current", "speed"], process_noise=[1.0, 1.0, -1.0])
    with pytest.raises(
        ValueError, match=r"`measurement_noise` must be a scalar, a diagonal of length 2 or a \(2, 2\) matrix, got shape \(3, 3\)"
    ):
        DisturbanceEstimator(plant, "load", measured=["current", "speed"], measurement_noise=np.eye(3))
    with pytest.raises(ValueError, match=r"`measurement_noise` must be symmetric"):
        DisturbanceEstimator(plant, "load", measured=["current", "speed"], measurement_noise=[[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(
        ValueError, match=r"the 'load' disturbance model needs a plant with a disturbance input \(E\); use 'input' or 'output'"
    ):
        DisturbanceEstimator(double_integrator(), "load")


def test_the_back_off_tightens_the_bounds_by_the_estimate_error():
    env = gym.make("PAM-v0")
    plain = MPCPolicy.from_env(env, offset_free=True)
    backed = MPCPolicy.from_env(env, offset_free=True, backoff=3.0)
    sigma = np.sqrt(np.diag(backed.observer.estimator.posterior_covariance)[: env.unwrapped.plant.n_states])
    limits, tight = plain.constraint_limits, backed.constraint_limits
    assert limits is plain.limits
    finite = np.isfinite(limits.state_upper)
    np.testing.assert_allclose(tight.state_upper[finite], limits.state_upper[finite] - 3.0 * sigma[finite])
    with pytest.raises(
        ValueError, match=r"`backoff` \(3.0\) tightens the state bounds by the estimate's error: it needs an offset-free observer"
    ):
        MPCPolicy.from_env(env, backoff=3.0)
    with pytest.raises(ValueError, match=r"`backoff` must be a finite number of standard deviations >= 0, got -1"):
        MPCSettings(backoff=-1)
    with pytest.raises(ValueError, match=r"closes the bounds of"):
        MPCPolicy.from_env(env, offset_free=True, backoff=1e12)


def test_the_disturbance_bound_tightens_the_bounds_by_its_one_step_effect_and_is_refused_where_it_cannot_act():
    env = gym.make("DCMotor-v0")
    plant = env.unwrapped.plant
    assert plant.ed.shape[1] == 1  # the load torque
    plain, tight = MPCPolicy.from_env(env), MPCPolicy.from_env(env, disturbance_bound=0.01)
    finite = np.isfinite(plain.limits.state_upper)
    margin = 0.01 * np.abs(plant.ed[:, 0])
    np.testing.assert_allclose(tight.constraint_limits.state_upper[finite], plain.limits.state_upper[finite] - margin[finite])
    np.testing.assert_allclose(tight.constraint_limits.state_lower[finite], plain.limits.state_lower[finite] + margin[finite])
    assert plain.constraint_limits is plain.limits
    with pytest.raises(ValueError, match=r"`disturbance_bound` has 2 values; the model has 1 disturbance inputs"):
        MPCPolicy.from_env(env, disturbance_bound=(0.01, 0.02))
    with pytest.raises(ValueError, match=r"`disturbance_bound` \(1000000000000.0\) closes the bounds of \['current', 'speed'\]"):
        MPCPolicy.from_env(env, disturbance_bound=1e12)
    with pytest.raises(ValueError, match=r"and this model has none"):
        tightened(
            plain.limits,
            dataclasses.replace(plant, e=np.zeros((plant.n_states, 0)), disturbance_names=(), disturbance_units=()),
            1.0,
        )
    nonlinear = gym.make("PAMNonlinear-v0")
    koopman = Path(__file__).resolve().parents[1] / "models" / "PAMNonlinear-v0" / "koopman.npz"
    with pytest.raises(ValueError, match=r"KoopmanMPCPolicy cannot honour the settings \['disturbance_bound'\]"):
        KoopmanMPCPolicy.from_env(nonlinear, koopman, MPCSettings(disturbance_bound=1.0))


CURRENT_BOUND = 96.0  # A, DCMotorParams' current limit


def motor_episodes(spec, disturbance, seeds, duration):
    env = gym.make("DCMotor-v0", reference="steps", disturbance=disturbance, duration=duration)
    assert env.unwrapped.limits.state_upper[0] == CURRENT_BOUND
    policy = make_policy(spec, env)
    return [rollout(env, policy, seed=seed) for seed in range(seeds)]


@pytest.mark.parametrize("disturbance", ["steps", "random"])
def test_the_load_model_keeps_the_motor_current_bound_where_the_output_model_breaks_it(disturbance):
    for episode in motor_episodes("mpc-of", disturbance, seeds=10, duration=3.0):
        assert episode.violations["current"].max() <= 0.01 * CURRENT_BOUND
    (episode,) = motor_episodes("mpc-of:output", disturbance, seeds=1, duration=3.0)
    assert episode.violations["current"].max() > 0.2 * CURRENT_BOUND  # the documented row of the README's table


def test_the_load_model_ends_every_held_motor_level_on_the_step():
    # 12 s episodes hold each level 2 s: long enough for the current-limited motor to arrive (at 3 s it cannot).
    offset_free = [hold_errors(e) for e in motor_episodes("mpc-of", "steps", seeds=10, duration=12.0)]
    assert all(h["holds"] >= 4 and h["hold_error_pct"] <= 0.5 for h in offset_free), offset_free
    (plain,) = [hold_errors(e) for e in motor_episodes("mpc", "steps", seeds=1, duration=12.0)]
    assert plain["hold_error_pct"] > 2.0, plain


MUSCLES = {
    "PAM-v0": (PAMParams(), "stiffness", ["mpc-of"]),
    "PAMNonlinear-v0": (PAMNonlinearParams(), "spring", ["mpc-of", "adaptive-mpc-of", "scheduled-mpc-of", "koopman-mpc-of"]),
}


@pytest.mark.parametrize("env_id", list(MUSCLES))
@pytest.mark.parametrize("factor", [0.7, 1.3])
@pytest.mark.parametrize("disturbance", [30.0, "steps"])
def test_every_offset_free_mpc_ends_held_muscle_levels_on_the_step(env_id, factor, disturbance):
    params, stiffness, specs = MUSCLES[env_id]
    simulated = dataclasses.replace(params, **{stiffness: factor * getattr(params, stiffness)})
    env = gym.make(env_id, reference="steps", disturbance=disturbance, duration=20.0, simulated_params=simulated)
    for spec in specs:
        episode = rollout(env, make_policy(spec, env), seed=0)
        holds = hold_errors(episode)
        assert holds["holds"] >= 4 and holds["hold_error_pct"] <= 0.5, (spec, holds)
        for name, excess in episode.violations.items():
            assert excess.max() <= 1e-6 * episode.violation_scale[name], (spec, name, excess.max())


@pytest.mark.parametrize(("name", "factor"), [("inductance", 0.7), ("resistance", 0.7), ("inductance", 1.3)])
def test_the_default_load_estimate_stays_calm_under_an_electrical_model_error(name, factor):
    # Measuring current and speed with one load disturbance leaves current innovations the load cannot explain:
    # with the inductance 30 % off that loop chattered at 1e5 V/s and broke the current bound on 15-28 % of steps.
    from pam_envs import DCMotorParams

    params = DCMotorParams()
    simulated = dataclasses.replace(params, **{name: factor * getattr(params, name)})
    env = gym.make("DCMotor-v0", reference="emg", simulated_params=simulated)
    plain, offset_free = (score(rollout(env, make_policy(spec, env), seed=0)) for spec in ("mpc", "mpc-of"))
    assert offset_free["current.violating_steps"] == 0
    assert offset_free["mean_abs_input_rate"] < 1.5 * plain["mean_abs_input_rate"]
    assert offset_free["nrmse_pct"] < 1.2 * plain["nrmse_pct"]


def test_a_disturbance_no_input_can_cancel_is_refused_with_the_target_equations():
    from controllers.estimation import disturbance_targets

    # Two measured outputs, one input: an offset on each output cannot both be cancelled at steady state.
    plant = LinearPlant(
        a=[[-1.0, 0.0], [0.0, -2.0]], b=[[1.0], [1.0]], c=np.eye(2), d=np.zeros((2, 1)), dt=0.01,
        state_names=["a", "b"], input_names=["u"], output_names=["a", "b"],
        state_units=["-", "-"], input_units=["-"], output_units=["-", "-"],
    )  # fmt: skip
    estimator = DisturbanceEstimator(plant, "output")
    with pytest.raises(ValueError, match=r"no steady state holds the outputs \['a', 'b'\] against this disturbance model"):
        disturbance_targets(plant, estimator.g, estimator.h)
    # An input disturbance on the double integrator is square: its targets exist.
    _, ud = disturbance_targets(double_integrator(), double_integrator().bd, np.zeros((1, 1)))
    np.testing.assert_allclose(ud, [[-1.0]], atol=1e-12)  # an input offset is cancelled by the opposite input
