"""A step's reward and violations, one function on floats (the single env) and on rows (the batched env)."""

import gymnasium as gym
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pam_envs._arithmetic import ARRAYS
from pam_envs.costs import INFO_KEYS, StepCost

finite = st.floats(-1e3, 1e3, allow_nan=False)


def cost_of(env_id):
    return gym.make(env_id).unwrapped.step_cost


def test_the_reward_is_the_documented_formula_by_hand():
    cost = StepCost([2.0], [10.0], [("current", 1, -5.0, 5.0, 20.0)], [("voltage_rate", 0, 100.0)], 0.01, 0.5, 3.0)
    # y - r = 0.5 over a span of 2; du = 4 V of 10; current 7 A is 2 past 5 (scale 20); the rate is 400 V/s, 300 past 100.
    reward, penalty, violations = cost.score([0.0, 7.0], [1.5], [1.0], [4.0], [0.0])
    assert violations == {"current": 2.0, "voltage_rate": 300.0}
    assert penalty == 2.0 / 20.0 + 300.0 / 100.0
    assert reward == -((0.5 / 2.0) ** 2 + 0.5 * (4.0 / 10.0) ** 2 + 3.0 * penalty)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["DCMotor-v0", "PAM-v0", "PAMNonlinear-v0"]), st.data())
def test_rows_of_a_batch_score_as_the_single_env_bit_for_bit(env_id, data):
    cost = cost_of(env_id)
    env = gym.make(env_id).unwrapped
    nx, ny, nu, n = env.plant.n_states, env.plant.n_outputs, env.plant.n_inputs, 5
    draw = lambda rows: np.array(data.draw(st.lists(st.lists(finite, min_size=n, max_size=n), min_size=rows, max_size=rows)))  # noqa: E731
    x, y, r, u, u_prev = draw(nx), draw(ny), draw(ny), draw(nu), draw(nu)
    rewards, penalties, violations = cost.score(x, y, r, u, u_prev, ARRAYS)
    for i in range(n):
        reward, penalty, single = cost.score(*(v[:, i].tolist() for v in (x, y, r, u, u_prev)))
        assert rewards[i] == reward and np.broadcast_to(penalties, (n,))[i] == penalty
        assert {name: v[i] for name, v in violations.items()} == single


def test_both_envs_give_infos_with_the_same_keys():
    env = gym.make("PAM-v0")
    env.reset(seed=0)
    single = env.step(env.action_space.sample())[4]
    vector = gym.make_vec("PAM-v0", num_envs=2, vectorization_mode="vector_entry_point")
    vector.reset(seed=0)
    batched = vector.step(np.zeros((2, 1), dtype=np.float32))[4]
    assert tuple(single) == INFO_KEYS
    assert set(INFO_KEYS) <= set(batched)
