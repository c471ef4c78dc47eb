"""The predictive safety filter against an independent QP (cvxpy + Clarabel), its terminal set by simulation, its feasibility in closed loop."""

import cvxpy as cp
import gymnasium as gym
import numpy as np
import pytest

from controllers import LQRPolicy, NonlinearSafetyFilter, PIDPolicy, SafetyFilter, make_policy
from controllers.estimation import DisturbanceEstimator
from controllers.safety import FilterSettings, build_filter_qp, held_input_set
from pam_envs.evaluation import rollout, score


class RandomPolicy:
    """Uniform actions over the action space: the worst a policy can do."""

    def __init__(self, space, seed):
        self.space, self.rng = space, np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        shape = (np.asarray(observation).shape[0], *self.space.shape) if np.ndim(observation) == 2 else self.space.shape
        return self.rng.uniform(-1.0, 1.0, shape).astype(np.float32), state


class FixedPolicy:
    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return self.action, state


STRESS = {"contraction": (0.003, 0.057), "pressure": (0.0, 5.0)}
"""The stress scenario's muscle limits: the regulator can then exceed the pressure bound (6 bar > 5 bar)."""


def make(env_id, **kwargs):
    return gym.make(env_id, **({"limits": STRESS} if env_id.startswith("PAM") else {}), **kwargs)


def bounded_box(env):
    plant, limits = env.unwrapped.plant, env.unwrapped.limits
    bounded = np.flatnonzero(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper))
    return plant, limits, bounded, (limits.state_lower - plant.x_op)[bounded], (limits.state_upper - plant.x_op)[bounded]


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_holding_an_input_from_the_terminal_set_keeps_the_bounds(env_id):
    plant, _, bounded, lower, upper = bounded_box(make(env_id))
    f_matrix, f_vector = held_input_set(plant.ad, bounded, lower, upper, 0.01)
    nx = plant.n_states
    rng = np.random.default_rng(0)
    # Equilibria of random inputs, errors up to a third of each bounded state's span (and 1 elsewhere).
    du = rng.uniform(-1.0, 1.0, (4000, plant.n_inputs)) * 0.5 * np.abs(plant.u_op + 1.0)
    xs = du @ (np.linalg.inv(np.eye(nx) - plant.ad) @ plant.bd).T
    scale = np.ones(nx)
    scale[bounded] = upper - lower
    e = rng.uniform(-1.0, 1.0, (4000, nx)) * scale / 3
    inside = np.all(np.hstack([e, xs]) @ f_matrix.T <= f_vector, axis=1)
    assert inside.sum() >= 50, f"only {inside.sum()} samples fell in the set"
    assert (~inside).sum() >= 50, "the set should not hold every sample"
    xs, e = xs[inside], e[inside]
    for _ in range(3000):  # longer than the slowest mode's settling
        x = (xs + e)[:, bounded]
        assert np.all(x <= upper + 1e-9) and np.all(x >= lower - 1e-9)
        e = e @ plant.ad.T


_PROBLEMS = {}
"""cvxpy problems by (env, horizon, fix_first): built once with the state, proposal and offsets as parameters (DPP)."""


def cvxpy_filter(env, policy_action, x, u_prev, horizon, fix_first=False, offsets=None):
    """The filter's problem written directly (physical deviations), solved by Clarabel: the first move, or None if infeasible.

    ``offsets`` (shape (horizon, nx)): a known term added to each step's prediction, the last one held after the horizon.
    The problem is built once per env, horizon and ``fix_first`` with its data as cvxpy parameters, then solved again.
    """
    plant, limits, bounded, lower, upper = bounded_box(env)
    nx, nu = plant.n_states, plant.n_inputs
    half = 0.5 * (limits.input_upper - limits.input_lower)
    key = (id(env), horizon, fix_first)
    if key not in _PROBLEMS:
        f_matrix, f_vector = held_input_set(plant.ad, bounded, lower, upper, 0.01)
        v = cp.Variable((horizon, nu))  # normalized moves (u - u_op) / half
        state0, proposal, offset = cp.Parameter(nx), cp.Parameter(nu), cp.Parameter((horizon, nx))
        du = cp.multiply(v, np.tile(half, (horizon, 1)))
        constraints = [
            v >= np.tile((limits.input_lower - plant.u_op) / half, (horizon, 1)),
            v <= np.tile((limits.input_upper - plant.u_op) / half, (horizon, 1)),
        ]
        state = state0
        for i in range(horizon):
            state = plant.ad @ state + plant.bd @ du[i] + offset[i]
            constraints += [state[bounded] <= upper, state[bounded] >= lower]
        xs = np.linalg.inv(np.eye(nx) - plant.ad) @ (plant.bd @ du[horizon - 1] + offset[horizon - 1])
        constraints.append(f_matrix @ cp.hstack([state - xs, xs]) <= f_vector)
        if fix_first:
            constraints.append(v[0] == proposal)
        cost = cp.sum_squares(v[0] - proposal) + 1e-9 * cp.sum_squares(v[1:] - v[:-1])
        _PROBLEMS[key] = (cp.Problem(cp.Minimize(cost), constraints), v, state0, proposal, offset, env)
    problem, v, state0, proposal, offset, _ = _PROBLEMS[key]
    state0.value = x - plant.x_op
    proposal.value = np.asarray(policy_action, dtype=np.float64) - ((plant.u_op - limits.input_lower) / half - 1.0)
    offset.value = np.zeros((horizon, nx)) if offsets is None else offsets
    problem.solve(solver=cp.CLARABEL)
    if problem.status not in ("optimal", "optimal_inaccurate"):
        return None
    return v.value[0] + (plant.u_op - limits.input_lower) / half - 1.0


@pytest.mark.parametrize(("env_id", "horizon", "samples"), [("DCMotor-v0", 10, 80), ("PAM-v0", 2, 200)])
def test_safe_actions_pass_and_unsafe_ones_become_the_qp_solution(env_id, horizon, samples):
    # The muscle's valve moves the pressure slowly: over 10 steps later moves undo almost any first one, so a
    # short horizon is where its unsafe actions are.
    env = make(env_id)
    plant, limits, bounded, lower, upper = bounded_box(env)
    layout = env.unwrapped.observation_layout
    rng = np.random.default_rng(1)
    passed = changed = 0
    for _ in range(samples):
        x = plant.x_op.copy()
        x[bounded] += rng.beta(0.3, 0.3, bounded.size) * (upper - lower) + lower  # often near a bound
        u_prev = rng.uniform(limits.input_lower, limits.input_upper)
        action = rng.choice([-1.0, 1.0], plant.n_inputs) * rng.uniform(0.5, 1.0, plant.n_inputs)  # strong actions
        observation = np.zeros(env.observation_space.shape)
        observation[layout["state"]], observation[layout["u_prev"]] = x, u_prev
        feasible = cvxpy_filter(env, action, x, u_prev, horizon)
        if feasible is None:
            continue  # a state the filter cannot make safe at all: not what this test is about
        safe_filter = SafetyFilter.from_env(env, FixedPolicy(action), horizon=horizon, disturbance_step=0.0)
        filtered = safe_filter.predict(observation.astype(np.float32))[0]
        # The filter saw the float32 observation: the reference solution uses it too.
        seen = observation.astype(np.float32).astype(np.float64)
        x32, u32 = seen[layout["state"]], seen[layout["u_prev"]]
        if cvxpy_filter(env, action, x32, u32, horizon, fix_first=True) is not None:
            np.testing.assert_allclose(filtered, action.astype(np.float32), atol=2e-6)  # 1e-6 of the range (2 units)
            assert not safe_filter.diagnostics[0]["intervened"]
            passed += 1
        else:
            expected = cvxpy_filter(env, action, x32, u32, horizon)
            np.testing.assert_allclose(filtered, expected, atol=2e-4)
            assert safe_filter.diagnostics[0]["intervened"]
            changed += 1
    assert passed >= 5 and changed >= 5, (passed, changed)


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_random_actions_behind_the_filter_never_leave_the_qp_feasible_set(env_id):
    # 10 episodes of 1000 steps of uniform random actions, nominal plant, no disturbance: the QP must solve every step.
    env = make(env_id, reference="random", duration=1000 * gym.make(env_id).unwrapped.dt)
    steps = violations = 0
    for seed in range(10):
        safe_filter = SafetyFilter.from_env(env, RandomPolicy(env.action_space, seed))
        episode = rollout(env, safe_filter, seed=seed)
        steps += safe_filter.steps
        assert not any(safe_filter.fallback_counts.values()), (seed, safe_filter.fallback_counts)
        metrics = score(episode)
        violations += sum(int(metrics[f"{name}.violating_steps"]) for name in episode.violations)
    assert steps == 10_000 and violations == 0


def test_filtered_specs_keep_the_motor_current_bound_where_the_bare_policy_breaks_it():
    env = gym.make("DCMotor-v0", reference="steps", disturbance="steps")
    bare, filtered = (score(rollout(env, make_policy(spec, env), seed=0)) for spec in ("pid", "filtered:pid"))
    assert bare["current.violating_steps"] > 100
    assert filtered["current.violating_steps"] == 0


def test_bad_filter_settings_and_specs_say_what_is_wrong():
    with pytest.raises(ValueError, match=r"`margin` must be in \(0, 0.5\)"):
        FilterSettings(margin=0.0)
    with pytest.raises(ValueError, match=r"`horizon` must be an integer >= 1, got 0"):
        FilterSettings(horizon=0)
    with pytest.raises(ValueError, match=r"`solver` must be one of \['daqp', 'osqp'\], got 'gurobi'"):
        FilterSettings(solver="gurobi")
    from controllers.registry import controllers_for

    with pytest.raises(ValueError, match=r"filtered: wraps one controller spec"):
        controllers_for("DCMotor-v0", ["filtered:"], agents=False)
    with pytest.raises(ValueError, match=r"unknown controller 'bogus'"):
        controllers_for("DCMotor-v0", ["filtered:bogus"], agents=False)
    env = gym.make("PAM-v0")
    assert isinstance(SafetyFilter.from_env(env, PIDPolicy.from_env(env)).policy, PIDPolicy)


def test_the_bounds_are_tightened_by_a_disturbance_steps_one_step_effect():
    env = gym.make("DCMotor-v0")
    plant, limits = env.unwrapped.plant, env.unwrapped.limits
    safe_filter = SafetyFilter.from_env(env, FixedPolicy([0.0]))
    span = env.unwrapped.params.disturbance_range[1] - env.unwrapped.params.disturbance_range[0]
    effect = np.abs(plant.ed[:, 0]) * span
    np.testing.assert_allclose(safe_filter.constraint_limits.state_upper, limits.state_upper - effect)
    np.testing.assert_allclose(safe_filter.constraint_limits.state_lower, limits.state_lower + effect)
    assert SafetyFilter.from_env(env, FixedPolicy([0.0]), disturbance_step=0.0).constraint_limits is limits
    with pytest.raises(ValueError, match=r"`disturbance_step` must be a finite fraction >= 0"):
        FilterSettings(disturbance_step=-1.0)
    with pytest.raises(ValueError, match=r"a disturbance step of \[.*\] per sample closes the bounds of \['current', 'speed'\]"):
        SafetyFilter.from_env(env, FixedPolicy([0.0]), disturbance_step=1e6)


def test_the_adaptive_filter_runs_on_the_nonlinear_muscle_and_says_when_it_falls_back():
    from controllers.safety import AdaptiveSafetyFilter

    env = gym.make("PAMNonlinear-v0", reference="steps", duration=2.0, limits=STRESS)
    safe_filter = AdaptiveSafetyFilter.from_env(env, RandomPolicy(env.action_space, 0), offset_free=True)
    episode = rollout(env, safe_filter, seed=0)
    assert safe_filter.steps == episode.time.size == 200
    assert safe_filter.terminal_steps == int(
        np.ceil(np.log(1e-3) / np.log(np.abs(np.linalg.eigvals(env.unwrapped.plant.ad)).max()))
    )
    assert episode.fallbacks == sum(safe_filter.fallback_counts.values())
    with pytest.raises(TypeError, match=r"needs an env with a nonlinear model"):
        AdaptiveSafetyFilter.from_env(gym.make("PAM-v0"), RandomPolicy(env.action_space, 0))


def test_offsets_that_are_a_constant_load_give_the_qp_with_that_load():
    # build_filter_qp(offsets=True) with c_i = Ed d at every step is the QP with the load d entering through G = Ed.
    env = make("PAM-v0")
    plant, limits = env.unwrapped.plant, env.unwrapped.limits
    settings = FilterSettings()
    with_load = build_filter_qp(plant, limits, settings, plant.ed)
    with_offsets = build_filter_qp(plant, limits, settings, offsets=True)
    rng = np.random.default_rng(3)
    nx, nu = plant.n_states, plant.n_inputs
    for _ in range(20):
        head = np.concatenate([rng.normal(0, 0.01, nx), rng.uniform(-1, 1, nu), rng.uniform(-1, 1, nu)])
        load = rng.uniform(-100, 100, 1)
        theta_load = np.concatenate([head, load])
        theta_offsets = np.concatenate([head, np.tile(plant.ed @ load, settings.horizon)])
        for part in ("lower", "upper", "linear"):
            a = getattr(with_load, f"{part}0") + getattr(with_load, f"{part}_map") @ theta_load
            b = getattr(with_offsets, f"{part}0") + getattr(with_offsets, f"{part}_map") @ theta_offsets
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    assert (with_load.constraint_matrix != with_offsets.constraint_matrix).nnz == 0
    assert (with_load.hessian != with_offsets.hessian).nnz == 0


def test_on_a_linear_env_the_nonlinear_filter_is_the_linear_one():
    # On PAM-v0 the env's simulator is the nominal model, so its offsets are the load's effect alone: same actions.
    from pam_envs.evaluation import SCENARIOS

    env = SCENARIOS["stress"].make_env("PAM-v0")
    nominal = SafetyFilter.from_env(env, LQRPolicy.from_env(env), offset_free=True)
    corrected = NonlinearSafetyFilter.from_env(env, LQRPolicy.from_env(env), offset_free=True)
    first, second = rollout(env, nominal, seed=0), rollout(env, corrected, seed=0)
    assert nominal.interventions > 20
    np.testing.assert_allclose(second.input, first.input, atol=1e-6 * 10)  # 1e-6 of the 0-10 V range
    assert corrected.interventions == nominal.interventions


def test_nonlinear_filter_passes_safe_actions_and_solves_its_qp_about_the_guess():
    # On the nonlinear muscle: the filter's answer is cvxpy + Clarabel's on the linear model plus the offsets the
    # muscle's simulator gives along the guess (the held previous input, on a first step).
    env = make("PAMNonlinear-v0")
    plant, limits, bounded, lower, upper = bounded_box(env)
    layout = env.unwrapped.observation_layout
    rng = np.random.default_rng(2)
    horizon, passed, changed = 2, 0, 0
    for _ in range(150):
        x = plant.x_op.copy()
        x[bounded] += rng.beta(0.3, 0.3, bounded.size) * (upper - lower) + lower
        u_prev = rng.uniform(limits.input_lower, limits.input_upper)
        action = rng.choice([-1.0, 1.0], plant.n_inputs) * rng.uniform(0.5, 1.0, plant.n_inputs)
        observation = np.zeros(env.observation_space.shape)
        observation[layout["state"]], observation[layout["u_prev"]] = x, u_prev
        seen = observation.astype(np.float32).astype(np.float64)
        x32, u32 = seen[layout["state"]], seen[layout["u_prev"]]
        safe_filter = NonlinearSafetyFilter.from_env(env, FixedPolicy(action), horizon=horizon, disturbance_step=0.0)
        offsets = safe_filter.offsets(x32, np.repeat(u32[None], horizon, axis=0), np.zeros(1)).reshape(horizon, -1)
        if cvxpy_filter(env, action, x32, u32, horizon, offsets=offsets) is None:
            continue
        filtered = safe_filter.predict(observation.astype(np.float32))[0]
        if cvxpy_filter(env, action, x32, u32, horizon, fix_first=True, offsets=offsets) is not None:
            np.testing.assert_allclose(filtered, action.astype(np.float32), atol=2e-6)
            assert not safe_filter.diagnostics[0]["intervened"]
            passed += 1
        else:
            np.testing.assert_allclose(filtered, cvxpy_filter(env, action, x32, u32, horizon, offsets=offsets), atol=2e-4)
            assert safe_filter.diagnostics[0]["intervened"]
            changed += 1
    assert passed >= 5 and changed >= 5, (passed, changed)


@pytest.mark.parametrize("spec", ["filtered:lqr", "filtered:pid"])
def test_filtered_specs_keep_the_nonlinear_muscles_stress_bounds(spec):
    # The stress scenario on PAMNonlinear-v0, three seeds: the nominal filter left LQR and PID outside the range of motion.
    from pam_envs.evaluation import SCENARIOS

    env = SCENARIOS["stress"].make_env("PAMNonlinear-v0")
    bare_policy, safe_filter = make_policy(spec.removeprefix("filtered:"), env), make_policy(spec, env)
    assert isinstance(safe_filter, NonlinearSafetyFilter) and safe_filter.iterations == 2
    for seed in range(3):
        bare, filtered = score(rollout(env, bare_policy, seed=seed)), score(rollout(env, safe_filter, seed=seed))
        assert bare["contraction.violating_steps"] + bare["pressure.violating_steps"] > 50
        assert filtered["contraction.violating_steps"] == filtered["pressure.violating_steps"] == 0, seed
    assert safe_filter.fallback_counts["shifted"] == safe_filter.fallback_counts["policy"] == 0


def test_bad_nonlinear_filter_arguments_say_what_is_wrong():
    env = gym.make("PAMNonlinear-v0")
    plant, limits, layout = env.unwrapped.plant, env.unwrapped.limits, env.unwrapped.observation_layout
    with pytest.raises(TypeError, match=r"`step` must be a callable \(x, u, d\) -> x\+, got int"):
        NonlinearSafetyFilter(FixedPolicy([0.0]), plant, limits, layout, step=3)
    with pytest.raises(ValueError, match=r"`iterations` must be an integer >= 1, got 0"):
        NonlinearSafetyFilter.from_env(env, FixedPolicy([0.0]), iterations=0)
    with pytest.raises(ValueError, match=r"must use the 'load' model, not 'output'"):
        NonlinearSafetyFilter.from_env(env, FixedPolicy([0.0]), offset_free=DisturbanceEstimator(plant, "output"))
