"""The reward-matched MPC: its stage cost is the env's reward (constraint terms aside), so both sides optimize one
objective."""

import gymnasium as gym
import numpy as np
import pytest

from controllers import MPCPolicy
from controllers.mpc.settings import reward_matched
from controllers.registry import make_policy
from pam_envs.evaluation import rollout

ENV_IDS = ["DCMotor-v0", "PAM-v0", "PAMNonlinear-v0"]


def mpc_stage_cost(q, r, r_delta, plant, x, u, u_prev, reference):
    """The MPC's cost of one step: deviations from the steady-state target of ``reference`` (C xs + D us = r)."""
    state_gain, input_gain = plant.steady_state_gains()
    xs = plant.x_op + state_gain @ (reference - plant.y_op)
    us = plant.u_op + input_gain @ (reference - plant.y_op)
    dx, du, move = x - xs, u - us, u - u_prev
    return float(dx @ q @ dx + du @ r @ du + move @ r_delta @ move)


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("rate_weight", [0.01, 0.1, 1.0])
def test_the_stage_cost_is_minus_the_reward_at_random_states_and_inputs(env_id, rate_weight):
    env = gym.make(env_id, rate_weight=rate_weight)
    base = env.unwrapped
    plant, limits, cost = base.plant, base.limits, base.step_cost
    q, r, r_delta = reward_matched(env).weights(plant, limits)
    rng = np.random.default_rng(0)
    low, high = base.reference_range
    for _ in range(200):
        x = plant.x_op + rng.normal(size=plant.n_states) * np.maximum(np.abs(plant.x_op), 1.0)
        u, u_prev = (
            limits.input_lower + rng.random(plant.n_inputs) * (limits.input_upper - limits.input_lower) for _ in range(2)
        )
        reference = low + rng.random(plant.n_outputs) * (high - low)
        y = plant.y_op + plant.c @ (x - plant.x_op) + plant.d @ (u - plant.u_op)
        reward, penalty, _ = cost.score(x.tolist(), y.tolist(), reference.tolist(), u.tolist(), u_prev.tolist())
        without_constraints = -(reward + cost.violation_weight * penalty)
        assert mpc_stage_cost(q, r, r_delta, plant, x, u, u_prev, reference) == pytest.approx(without_constraints, rel=1e-9)


def test_the_matched_mpc_is_a_controller_spec_and_keeps_the_bounds():
    env = gym.make("DCMotor-v0", reference="steps")
    for spec in ("mpc-matched", "mpc-matched-of", "mpc-matched-of:load"):
        episode = rollout(env, make_policy(spec, env), seed=0)
        assert np.all(np.abs(episode.state[:, 0]) <= 96.0 + 5e-4), spec  # the current bound, as MPC keeps it


def test_a_reward_without_a_move_weight_is_refused():
    with pytest.raises(ValueError, match=r"needs a move weight in the reward; this env's rate_weight is 0\.0"):
        reward_matched(gym.make("PAM-v0", rate_weight=0.0))


def test_on_the_motor_the_matched_mpc_costs_less_than_the_preset_mpc():
    # The preset's Bryson weights are not the reward's; on the motor's EMG episodes the matched MPC's J is lower.
    # (On the muscle it is not, without preview: docs/mpc-vs-rl.md.)
    env = gym.make("DCMotor-v0", reference="emg")
    for seed in (0, 1):
        preset = -np.sum(rollout(env, MPCPolicy.from_env(env), seed).reward)
        matched = -np.sum(rollout(env, MPCPolicy.from_env(env, reward_matched(env)), seed).reward)
        assert matched < preset
