import time
import warnings

import gymnasium as gym
import numpy as np
import pytest

from controllers import LQRPolicy, MPCPolicy, MPCSolveError
from controllers.lqr import dlqr
from pam_envs import Step

COMBINATIONS = [("osqp", "condensed"), ("osqp", "sparse"), ("daqp", "condensed"), ("daqp", "sparse")]


def sample_observations(env, n, seed, scale=1.0):
    """Random observations inside the env's observation space (states shrunk by `scale` about the operating point)."""
    rng = np.random.default_rng(seed)
    core = env.unwrapped
    low, high = core.observation_space.low.astype(float), core.observation_space.high.astype(float)
    centre = np.concatenate([core.plant.x_op, np.zeros(low.size - core.plant.n_states)])
    layout = core.observation_layout
    out = []
    for _ in range(n):
        obs = rng.uniform(low, high)
        obs[layout["state"]] = centre[layout["state"]] + scale * (obs[layout["state"]] - centre[layout["state"]])
        ref_low, ref_high = core.reference_range
        obs[layout["reference"]] = rng.uniform(
            np.tile(ref_low, core.reference_preview), np.tile(ref_high, core.reference_preview)
        )
        out.append(obs.astype(np.float32))
    return out


@pytest.mark.parametrize("horizon", [1, 5, 30])
@pytest.mark.parametrize("solver, formulation", COMBINATIONS)
def test_unconstrained_mpc_with_lqr_terminal_cost_equals_lqr(horizon, solver, formulation):
    env = gym.make("DCMotor-v0", params="report")  # |u| <= 1e4 V: inactive on these states
    mpc = MPCPolicy.from_env(
        env,
        horizon=horizon,
        control_horizon=horizon,
        terminal_cost="lqr",
        state_constraints="none",
        solver=solver,
        formulation=formulation,
    )
    lqr = LQRPolicy.from_env(env)
    for obs in sample_observations(env, n=20, seed=0, scale=0.002):
        lqr_action = lqr.predict(obs)[0]
        assert np.all(np.abs(lqr_action) < 0.99), "the test needs the input bound inactive"
        np.testing.assert_allclose(mpc.predict(obs)[0], lqr_action, atol=1e-5)


_PROBLEMS = {}
"""cvxpy problems by (env, policy, soft): built once with the state, previous input and references as parameters (DPP)."""


def cvxpy_first_move(env, mpc, obs, soft=False):
    """The MPC problem of docs/design.md written directly in cvxpy (physical deviations) and solved by Clarabel.

    Built once per env, policy and ``soft`` with the observation's parts as cvxpy parameters, then solved again.
    """
    cp = pytest.importorskip("cvxpy")
    core = env.unwrapped
    plant, limits = core.plant, core.limits
    nx, nu, ny = plant.n_states, plant.n_inputs, plant.n_outputs
    p, m = mpc.horizon, mpc.control_horizon
    layout = core.observation_layout
    bounded = np.flatnonzero(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper))
    low = limits.state_lower[bounded] - plant.x_op[bounded]
    high = limits.state_upper[bounded] - plant.x_op[bounded]
    key = (id(env), id(mpc), soft)
    if key not in _PROBLEMS:
        x0, u_prev, refs = cp.Parameter(nx), cp.Parameter(nu), cp.Parameter((core.reference_preview, ny))
        # The equilibrium of r_{k+i} (the last previewed sample held) is linear in it: [xs; us] = E^-1 [0; r].
        targets = np.linalg.inv(np.block([[plant.ad - np.eye(nx), plant.bd], [plant.c, plant.d]]))[:, nx:]

        def target(i):
            r = refs[min(i, core.reference_preview) - 1]
            return targets[:nx] @ r, targets[nx:] @ r

        terminal = dlqr(plant.ad, plant.bd, mpc.q, mpc.r)[1] if mpc.terminal_cost == "lqr" else mpc.q
        x = cp.Variable((p + 1, nx))
        u = cp.Variable((p, nu))
        constraints = [x[0] == x0]
        cost = 0
        for i in range(p):
            constraints.append(x[i + 1] == plant.ad @ x[i] + plant.bd @ u[i])
            if i >= m:
                constraints.append(u[i] == u[m - 1])
        # The errors as variables of their own (their definitions parameter-affine): the problem stays DPP.
        state_error, input_error, move = cp.Variable((p, nx)), cp.Variable((m, nu)), cp.Variable((m, nu))
        for i in range(1, p + 1):
            xs, _ = target(i)
            constraints.append(state_error[i - 1] == x[i] - xs)
            cost += cp.quad_form(state_error[i - 1], terminal if i == p else mpc.q)
        for j in range(m):
            _, us = target(j + 1)
            previous = u_prev if j == 0 else u[j - 1]
            constraints += [input_error[j] == u[j] - us, move[j] == u[j] - previous]
            cost += cp.quad_form(input_error[j], mpc.r) + cp.quad_form(move[j], mpc.r_delta)
            constraints += [u[j] >= limits.input_lower - plant.u_op, u[j] <= limits.input_upper - plant.u_op]
            step = limits.input_rate * plant.dt
            finite = np.isfinite(step)
            if finite.any():
                constraints.append(cp.abs(u[j] - previous)[finite] <= step[finite])
        if soft:
            eps = cp.Variable(bounded.size, nonneg=True)
            span = high - low
            rho1, rho2 = mpc.soft_penalty
            cost += rho2 * cp.sum_squares(eps) + rho1 * cp.sum(eps)
            for i in range(1, p + 1):
                constraints += [x[i][bounded] <= high + cp.multiply(span, eps), x[i][bounded] >= low - cp.multiply(span, eps)]
        else:
            for i in range(1, p + 1):
                constraints += [x[i][bounded] <= high, x[i][bounded] >= low]
        _PROBLEMS[key] = (cp.Problem(cp.Minimize(cost), constraints), x, u, x0, u_prev, refs, env, mpc)
    problem, x, u, x0, u_prev, refs, _, _ = _PROBLEMS[key]
    obs = obs.astype(float)
    x0.value = obs[layout["state"]] - plant.x_op
    u_prev.value = obs[layout["u_prev"]] - plant.u_op
    refs.value = obs[layout["reference"]].reshape(core.reference_preview, -1) - plant.y_op
    problem.solve(solver=cp.CLARABEL)
    if problem.status != cp.OPTIMAL:
        return None, problem.status
    u0 = u.value[0] + plant.u_op
    active = bool(
        np.any(np.abs(u.value[:m] + plant.u_op - limits.input_lower) < 1e-6 * (limits.input_upper - limits.input_lower))
        or np.any(np.abs(u.value[:m] + plant.u_op - limits.input_upper) < 1e-6 * (limits.input_upper - limits.input_lower))
        or np.any(np.abs(x.value[1:, bounded] - high) < 1e-6 * span_of(low, high))
        or np.any(np.abs(x.value[1:, bounded] - low) < 1e-6 * span_of(low, high))
    )
    return u0, active


def span_of(low, high):
    return np.where(np.isfinite(high - low), high - low, 1.0)


def constrained_env():
    # 200 V per 1 ms step and 96 A: both bind on random states.
    return gym.make("DCMotor-v0", limits={"voltage_rate": 2e5}, reference_preview=3)


@pytest.mark.parametrize("solver, formulation", COMBINATIONS)
def test_first_move_matches_cvxpy_with_clarabel_on_active_constraints(solver, formulation):
    env = constrained_env()
    mpc = MPCPolicy.from_env(env, r_delta=1e-6, solver=solver, formulation=formulation)
    span = env.unwrapped.limits.input_upper - env.unwrapped.limits.input_lower
    compared = active = 0
    for obs in sample_observations(env, n=40, seed=1, scale=0.04):
        expected, is_active = cvxpy_first_move(env, mpc, obs)
        if expected is None:
            continue
        action = mpc.predict(obs)[0]
        u = env.unwrapped.limits.input_lower + (action.astype(float) + 1) / 2 * span
        assert abs(u[0] - expected[0]) <= 1e-4 * span[0], f"MPC {u[0]} V, cvxpy {expected[0]} V"
        compared += 1
        active += is_active
    assert compared >= 20 and active >= 10, f"{compared} feasible samples, {active} with active constraints"


def test_soft_constraints_match_cvxpy_and_equal_hard_when_feasible():
    env = constrained_env()
    soft = MPCPolicy.from_env(env, state_constraints="soft", solver="daqp")
    hard = MPCPolicy.from_env(env, state_constraints="hard", solver="daqp")
    span = 800.0
    checked = 0
    for obs in sample_observations(env, n=30, seed=2, scale=0.04):
        expected, _ = cvxpy_first_move(env, soft, obs, soft=True)
        action = soft.predict(obs)[0]
        assert soft.diagnostics[0]["fallback"] is None, soft.diagnostics
        u = -400.0 + (float(action[0]) + 1) / 2 * span
        assert abs(u - expected[0]) <= 1e-4 * span, f"soft MPC {u} V, cvxpy {expected[0]} V"
        hard_action = hard.predict(obs)[0]
        if hard.diagnostics[0]["fallback"] is None:
            assert abs(float(hard_action[0]) - float(action[0])) * span / 2 <= 1e-4 * span, "exact penalty: soft == hard"
            checked += 1
    assert checked >= 10


def test_soft_constraints_on_osqp_warn():
    with pytest.warns(UserWarning, match=r"OSQP converges slowly on soft-constrained MPC QPs"):
        MPCPolicy.from_env(constrained_env(), state_constraints="soft", solver="osqp")


def step_episode(policy_factory, limits=None):
    env = gym.make("DCMotor-v0", params="report", reference=Step(level=91.0, time=0.02), limits=limits)
    policy = policy_factory(env)
    obs, _ = env.reset(seed=0)
    currents, speeds, done = [], [], False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy.predict(obs)[0])
        currents.append(info["state"][0])
        speeds.append(info["state"][1])
        done = terminated or truncated
    return np.array(currents), np.array(speeds), policy


def test_report_figure_3_3_lqr_peaks_near_1960_a():
    currents, speeds, _ = step_episode(LQRPolicy.from_env)
    assert currents.max() == pytest.approx(1960.0, rel=0.01), currents.max()
    assert speeds[-1] == pytest.approx(91.0, abs=0.1)


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_report_figure_3_3_mpc_holds_1000_a_and_reaches_91_rad_s(solver):
    currents, speeds, policy = step_episode(lambda env: MPCPolicy.from_env(env, solver=solver), limits={"current": 1000})
    # The solvers' tolerance (1e-6 relative) is the only excess allowed: 1 mA.
    assert currents.max() <= 1000.0 + 1e-3, currents.max()
    assert currents.max() >= 999.0, "the limit must be active"
    assert speeds[-1] == pytest.approx(91.0, abs=0.1)
    assert policy.fallback_counts == {"soft": 0, "shifted": 0, "lqr": 0}


def test_report_figure_3_5_mpc_holds_both_limits():
    currents, speeds, _ = step_episode(MPCPolicy.from_env, limits={"current": 1000, "speed": 50})
    assert currents.max() <= 1000.0 + 1e-3 and speeds.max() <= 50.0 + 1e-4
    assert speeds[-1] == pytest.approx(50.0, abs=0.1)


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_infeasible_start_runs_the_episode_through_the_soft_fallback(solver):
    env = gym.make("DCMotor-v0", duration=0.2)
    mpc = MPCPolicy.from_env(env, solver=solver)
    obs, _ = env.reset(seed=0, options={"x0": [0.0, 150.0]})  # 50 rad/s over the hard speed bound
    steps, fallbacks = 0, []
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(mpc.predict(obs)[0])
        fallbacks.append(mpc.diagnostics[0]["fallback"])
        steps += 1
        done = terminated or truncated
    assert steps == env.unwrapped.episode_steps
    assert fallbacks[0] == "soft" and mpc.fallback_counts["soft"] > 0
    assert info["state"][1] < 100.0, "the soft MPC brings the speed back inside its bound"


def test_failed_solves_fall_back_to_the_shifted_plan_then_lqr():
    env = gym.make("PAM-v0")
    # No soft retry (straight to the plan), and adaptive rho: no rescue workspace either.
    mpc = MPCPolicy.from_env(env, state_constraints="none", solver="osqp", solver_settings={"adaptive_rho": True})
    lqr = LQRPolicy.from_env(env, q=mpc.q, r=mpc.r)
    obs, _ = env.reset(seed=0)
    first = mpc.predict(obs)[0]
    plan = mpc._plans[0].copy()
    # Cripple the solver (one ADMM iteration cannot converge from a stale warm start);
    # reaching into it is the only way to make a later solve fail.
    mpc._solvers[0]._osqp.update_settings(max_iter=1)
    moved = obs.copy()
    moved[0] += 0.01  # 10 mm further: the warm start is no longer optimal
    second = mpc.predict(moved)[0]
    assert mpc.diagnostics[0]["fallback"] == "shifted", mpc.diagnostics
    assert mpc.diagnostics[0]["status"] == "maximum iterations reached"
    np.testing.assert_allclose(second, np.clip(first - plan[0] + plan[1], -1, 1), atol=1e-6)
    for k in range(mpc.control_horizon):
        moved[0] += 0.001 * (-1) ** k
        action = mpc.predict(moved)[0]
    assert mpc.diagnostics[0]["fallback"] == "lqr"
    np.testing.assert_allclose(action, lqr.predict(moved)[0], atol=1e-6)
    assert mpc.fallback_counts["shifted"] == mpc.control_horizon - 1 and mpc.fallback_counts["lqr"] >= 1


def test_a_failed_fixed_rho_solve_is_rescued_by_adaptive_rho():
    env = gym.make("PAM-v0")
    mpc = MPCPolicy.from_env(env, state_constraints="none", solver="osqp")
    exact = MPCPolicy.from_env(env, state_constraints="none", solver="daqp")
    obs, _ = env.reset(seed=0)
    mpc.predict(obs)
    solver = mpc._solvers[0]
    solver._osqp.update_settings(max_iter=1)  # the fixed-rho workspace cannot converge any more
    moved = obs.copy()
    moved[0] += 0.01
    action = mpc.predict(moved)[0]
    assert mpc.diagnostics[0]["fallback"] is None and solver.rescues == 1, mpc.diagnostics
    np.testing.assert_allclose(action, exact.predict(moved)[0], atol=1e-5)


@pytest.mark.parametrize("solver, status", [("osqp", "primal infeasible"), ("daqp", "infeasible")])
def test_strict_mode_raises_instead_of_falling_back(solver, status):
    env = gym.make("DCMotor-v0")
    mpc = MPCPolicy.from_env(env, strict=True, solver=solver)
    obs, _ = env.reset(seed=0, options={"x0": [0.0, 150.0]})
    with pytest.raises(MPCSolveError, match=rf"MPC solve failed \({status}\) at x = \[0.0, 150.0\]"):
        mpc.predict(obs)


def test_batch_predict_equals_one_controller_per_env():
    env = gym.make("DCMotor-v0", limits={"voltage_rate": 2e5})
    observations = np.stack(sample_observations(env, n=3, seed=4, scale=0.04))
    batch = MPCPolicy.from_env(env)
    singles = [MPCPolicy.from_env(env) for _ in observations]
    for _ in range(3):
        actions, _ = batch.predict(observations)
        assert actions.shape == (3, 1) and actions.dtype == np.float32 and len(batch.diagnostics) == 3
        for i, obs in enumerate(observations):
            np.testing.assert_allclose(actions[i], singles[i].predict(obs)[0], atol=1e-6)
        observations = observations + 0.5


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
@pytest.mark.parametrize("name", ["mpc", "lqr", "pid"])
def test_sb3_evaluate_policy_runs_our_controllers_on_four_envs(env_id, name):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from controllers import PIDPolicy

    vec_env = DummyVecEnv([lambda: Monitor(gym.make(env_id, duration=0.3 if env_id == "DCMotor-v0" else 3.0)) for _ in range(4)])
    policy = {"mpc": MPCPolicy, "lqr": LQRPolicy, "pid": PIDPolicy}[name].from_env(vec_env)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rewards, _ = evaluate_policy(policy, vec_env, n_eval_episodes=4, return_episode_rewards=True)
    assert len(rewards) == 4 and all(np.isfinite(rewards)) and all(r < 0 for r in rewards)
    assert len(policy.diagnostics) == 4


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(horizon=0), r"`horizon` must be an integer >= 1, got 0"),
        (dict(horizon=5, control_horizon=6), r"`control_horizon` must be <= `horizon` \(5\), got 6"),
        (dict(q=[[1.0, 0.0], [0.0, -2.0]]), r"`q` must be positive semidefinite"),
        (dict(r=[1.0, 1.0]), r"`r` must be a scalar, a diagonal of length 1 or a \(1, 1\) matrix, got shape \(2,\)"),
        (dict(r_delta=-1.0), r"`r_delta` must be positive semidefinite"),
        (dict(solver="gurobi"), r"`solver` must be one of \['osqp', 'daqp'\], got 'gurobi'"),
        (dict(formulation="dense"), r"`formulation` must be one of \['condensed', 'sparse'\], got 'dense'"),
        (dict(terminal_cost="riccati"), r"`terminal_cost` must be one of \['none', 'lqr'\]"),
        (dict(state_constraints="soft", solver="daqp", soft_penalty=(1.0, -1.0)), r"`soft_penalty` must be two positive numbers"),
    ],
)
def test_bad_options_raise_naming_them(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MPCPolicy.from_env(gym.make("DCMotor-v0"), **kwargs)


def test_observation_of_the_wrong_size_or_non_finite_raises():
    env = gym.make("DCMotor-v0")
    mpc = MPCPolicy.from_env(env)
    with pytest.raises(ValueError, match=r"observation must have shape \(4,\) or \(n_envs, 4\), got \(5,\)"):
        mpc.predict(np.zeros(5))
    with pytest.raises(ValueError, match=r"observation must be finite"):
        mpc.predict(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match=r"episode_start must have one entry per env \(2\), got 3"):
        mpc.predict(np.zeros((2, 4)), episode_start=[True, False, True])


def test_ctrl_c_during_an_osqp_solve_is_an_interrupt_not_a_fallback():
    # OSQP catches SIGINT inside its C solve and returns "interrupted": that was a fallback, and the run went on.
    import os
    import signal
    import threading

    env = gym.make("DCMotor-v0")
    mpc = MPCPolicy.from_env(
        env,
        solver="osqp",
        horizon=200,
        control_horizon=200,
        formulation="sparse",
        solver_settings={"eps_abs": 1e-15, "eps_rel": 1e-15, "max_iter": 10},
    )
    obs, _ = env.reset(seed=0)
    mpc.predict(obs)  # sets the workspace up (10 iterations cannot converge at 1e-15: a fallback)
    mpc._solvers[0]._osqp.update_settings(max_iter=10**9)  # now the solve runs until interrupted
    timer = threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt, match="OSQP's solve was interrupted"):
            mpc.predict(obs)
    finally:
        timer.cancel()


def test_ctrl_c_at_the_end_of_an_osqp_solve_is_not_swallowed(monkeypatch):
    # OSQP's handler only sets a flag that its next iteration reads: a SIGINT after the last check (its final
    # iteration, unscaling) was lost, the solve finished "solved" and the run went on (once in a CI run). Here the
    # signal reaches OSQP's handler right after a real solve, as it would then: OSQP's flag is set, Python saw nothing.
    import ctypes
    import os
    import signal

    from osqp import ext_builtin

    library = ctypes.CDLL(ext_builtin.__file__)
    env = gym.make("DCMotor-v0")
    mpc = MPCPolicy.from_env(env, solver="osqp")
    obs, _ = env.reset(seed=0)
    mpc.predict(obs)
    solver = mpc._solvers[0]
    assert solver._ext is not None, "the fast path in use"
    real = solver._ext.solve

    def solve_then_interrupted():
        real()
        library.osqp_start_interrupt_listener()  # OSQP's handler is in place, as during its last iteration
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + 5
        while not library.osqp_is_interrupted() and time.monotonic() < deadline:
            time.sleep(0.001)
        library.osqp_end_interrupt_listener()  # Python's handler back: it never saw the signal

    monkeypatch.setattr(solver, "_ext", _Wrapped(solver._ext, solve_then_interrupted))
    with pytest.raises(KeyboardInterrupt, match="OSQP's solve was interrupted"):
        mpc.predict(obs)


class _Wrapped:
    """An OSQP extension object with another ``solve``."""

    def __init__(self, inner, solve):
        self._inner, self.solve = inner, solve

    def __getattr__(self, name):
        return getattr(self._inner, name)


def test_daqp_settings_reach_the_solver():
    # DAQP's settings getter returns a copy: they must be applied through its setter, and read back changed.
    from controllers.mpc.solvers import DAQPSolver

    env = gym.make("PAM-v0")
    policy = MPCPolicy.from_env(env, solver="daqp", solver_settings={"iter_limit": 3, "primal_tol": 1e-7})
    solver = DAQPSolver(policy.nominal.observation_qp, policy.settings.solver_settings, policy.setup_observation)
    assert solver.settings["iter_limit"] == 3 and solver.settings["primal_tol"] == 1e-7


def test_an_osqp_answer_short_of_its_accuracy_is_not_taken():
    import osqp
    from scipy import sparse

    from controllers.mpc.solvers import OSQP_CONDENSED_SETTINGS, OSQP_SETTINGS, make_solver
    from pam_envs.evaluation import scenario

    # Step 597 of the muscle's stress episode of seed 3: a QP its bounds barely allow.
    env = scenario("stress").make_env("PAM-v0")
    exact = MPCPolicy.from_env(env, solver="daqp")
    obs, _ = env.reset(seed=3)
    for k in range(597):
        obs, *_ = env.step(exact.predict(obs, episode_start=[k == 0])[0])
    # The premise: OSQP with the condensed settings calls its answer solved, 2e-5 outside a bound.
    qp = exact.nominal.observation_qp
    q, low, high = qp.vectors(obs.astype(float))
    solver = osqp.OSQP()
    settings = {**OSQP_SETTINGS, **OSQP_CONDENSED_SETTINGS}
    solver.setup(P=sparse.triu(qp.hessian, format="csc"), q=q, A=qp.constraint_matrix, l=low, u=high, **settings)
    raw = solver.solve(raise_error=False)
    outside = np.max(np.maximum(low - qp.constraint_matrix @ raw.x, qp.constraint_matrix @ raw.x - high))
    assert raw.info.status in ("solved", "solved inaccurate") and outside > 1e-5, (raw.info.status, outside)
    # OSQPSolver does not take it: the policy's action is the minimizer's, as DAQP's and Clarabel's.
    policy = MPCPolicy.from_env(env, solver="osqp")
    action = policy.predict(obs)[0]
    span = env.unwrapped.limits.input_upper - env.unwrapped.limits.input_lower
    expected, _ = cvxpy_first_move(env, policy, obs)
    u = env.unwrapped.limits.input_lower + (action.astype(float) + 1) / 2 * span
    assert abs(u[0] - expected[0]) <= 1e-4 * span[0], f"OSQP's MPC {u[0]} V, Clarabel {expected[0]} V"
    np.testing.assert_allclose(action, exact.predict(obs)[0], atol=1e-5)
    # The answer not taken was far from it: 0.8 of the normalized range's 2 in its first move.
    minimizer, _, _ = make_solver("daqp", qp, {}, exact._setup_observation).solve(obs.astype(float))
    assert abs(raw.x[qp.input_index] - minimizer[qp.input_index]) > 0.5


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_offset_free_mpc_runs_its_whole_fallback_chain_at_every_iteration_cap(env_id):
    # DAQP capped at 1, 2, ... iterations: every answer the chain has (soft, shifted plan, offset-free LQR) is needed
    # somewhere, on the estimate's [x, u, r, d], and no episode ends before its last step.
    from pam_envs.evaluation import SCENARIOS, rollout

    env = SCENARIOS["stress"].make_env(env_id)
    steps = env.spec.max_episode_steps
    answered = set()
    for iter_limit in range(1, 13):
        policy = MPCPolicy.from_env(env, offset_free=True, solver_settings={"iter_limit": iter_limit})
        episode = rollout(env, policy, seed=9000)
        assert episode.time.size == steps and np.all(np.isfinite(episode.input)), (iter_limit, episode.time.size)
        answered |= {name for name, count in policy.fallback_counts.items() if count}
        if iter_limit == 1:
            assert policy.fallback_counts["lqr"] == steps, policy.fallback_counts
    assert answered == {"soft", "shifted", "lqr"}, answered


def test_the_offset_free_lqr_fallback_moves_its_target_with_the_estimated_load():
    # The last fallback of mpc-of is LQR on the same estimate: its steady-state target takes the disturbance,
    # so under a constant load the iteration-capped MPC (LQR on every step) still ends on the reference.
    env = gym.make("DCMotor-v0", reference=Step(0.5), disturbance=150.0, duration=3.0)
    policy = MPCPolicy.from_env(env, offset_free=True, solver_settings={"iter_limit": 1})
    obs, _ = env.reset(seed=0)
    done = False
    while not done:
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    assert policy.fallback_counts["lqr"] > 0
    error = abs(info["output"][0] - info["reference"][0]) / (
        env.unwrapped.reference_range[1][0] - env.unwrapped.reference_range[0][0]
    )
    assert error < 1e-3, error
