import dataclasses

import cvxpy as cp
import gymnasium as gym
import numpy as np
import pytest

from controllers.identification import KoopmanModel, delay_windows, edmdc
from controllers.mpc import KoopmanMPCPolicy, MPCPolicy
from fit_koopman import random_input_trajectories
from pam_envs import PAMParams
from pam_envs.evaluation import rollout, score


def simulate(step, x0, inputs):
    xs = [np.asarray(x0, dtype=np.float64)]
    for u in inputs:
        xs.append(step(xs[-1], u))
    return np.array(xs)


def test_edmdc_recovers_a_linear_system_exactly():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4))
    a *= 0.9 / np.abs(np.linalg.eigvals(a)).max()
    b = rng.normal(size=(4, 2))
    inputs = rng.normal(size=(200, 2))
    x = simulate(lambda x, u: a @ x + b @ u, rng.normal(size=4), inputs)
    a_fit, b_fit = edmdc(x[:-1], inputs, x[1:])
    np.testing.assert_allclose(a_fit, a, atol=1e-10)
    np.testing.assert_allclose(b_fit, b, atol=1e-10)


def test_edmdc_recovers_a_system_with_a_finite_koopman_invariant_subspace():
    """x1+ = l x1, x2+ = m x2 + c x1^2 + u: psi = (x1, x2, x1^2) is invariant, psi+ = A psi + B u exactly."""
    lam, mu, c = 0.9, 0.5, 0.7
    rng = np.random.default_rng(1)
    inputs = rng.uniform(-1, 1, size=(300, 1))
    trajectories = [
        simulate(lambda x, u: np.array([lam * x[0], mu * x[1] + c * x[0] ** 2 + u[0]]), rng.uniform(-2, 2, 2), inputs[k::3])
        for k in range(3)
    ]

    def lift(x):
        return np.column_stack([x[:, 0], x[:, 1], x[:, 0] ** 2])

    z = np.vstack([lift(t[:-1]) for t in trajectories])
    z_next = np.vstack([lift(t[1:]) for t in trajectories])
    u = np.vstack([inputs[k::3] for k in range(3)])
    a, b = edmdc(z, u, z_next)
    np.testing.assert_allclose(a, [[lam, 0, 0], [0, mu, c], [0, 0, lam**2]], atol=1e-12)
    np.testing.assert_allclose(b, [[0], [1], [0]], atol=1e-12)
    # and predicts 50 steps of a fresh trajectory to numerical precision
    fresh_inputs = rng.uniform(-1, 1, size=(50, 1))
    truth = simulate(lambda x, u: np.array([lam * x[0], mu * x[1] + c * x[0] ** 2 + u[0]]), [1.5, -1.0], fresh_inputs)
    zk = lift(truth[:1])[0]
    for k, uk in enumerate(fresh_inputs):
        zk = a @ zk + b @ uk
        np.testing.assert_allclose(zk[:2], truth[k + 1], rtol=1e-9, atol=1e-12)


def test_fitted_model_of_a_linear_env_is_exact_with_or_without_rbf_centers():
    env = gym.make("PAM-v0", reference="step")
    plant = env.unwrapped.plant
    data = random_input_trajectories(env, 3, seed=0)
    for centers in (0, 10):
        model = KoopmanModel.fit(data, plant.dt, n_centers=centers)
        states, inputs = random_input_trajectories(env, 1, seed=5)[0]
        predicted = model.predict(states[100], inputs[100:200])
        np.testing.assert_allclose(predicted, states[101:201], rtol=1e-7, atol=1e-9 * np.abs(states).max())


def test_fit_rejects_too_little_and_rank_deficient_data():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(6, 3))
    with pytest.raises(ValueError, match=r"too little data for EDMDc: 3 samples for 4 unknowns"):
        edmdc(x[:3], rng.normal(size=(3, 1)), x[1:4])
    steady = np.tile([0.035, 0.0, 3.0], (50, 1))
    with pytest.raises(ValueError, match=r"rank-deficient EDMDc data: \[lifted, inputs\] has rank 1 < 4"):
        edmdc(steady[:-1], np.full((49, 1), 5.0), steady[1:])
    a, _ = edmdc(steady[:-1], np.full((49, 1), 5.0), steady[1:], ridge=1e-6)
    assert np.all(np.isfinite(a)), "ridge makes it solvable"
    with pytest.raises(ValueError, match=r"too little data for EDMDc: 9 samples for 40 centers"):
        KoopmanModel.fit([(rng.normal(size=(10, 3)), rng.normal(size=(9, 1)))], 0.01, n_centers=40)
    with pytest.raises(ValueError, match=r"must be finite"):
        edmdc(np.full((10, 2), np.nan), np.zeros((10, 1)), np.zeros((10, 2)))


def test_save_and_load_round_trip(tmp_path):
    env = gym.make("PAMNonlinear-v0", reference="step", duration=3.0)
    model = KoopmanModel.fit(random_input_trajectories(env, 2, seed=0), 0.01, n_centers=8, delays=1, ridge=1e-9)
    loaded = KoopmanModel.load(model.save(tmp_path / "k.npz"))
    window = model.lifting.shift
    np.testing.assert_array_equal(loaded.predict(window, np.full((20, 1), 6.0)), model.predict(window, np.full((20, 1), 6.0)))
    with pytest.raises(FileNotFoundError, match=r"fit one with `python fit_koopman.py --output"):
        KoopmanModel.load(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_text("not a model")
    with pytest.raises(ValueError, match="cannot read"):
        KoopmanModel.load(tmp_path / "bad.npz")


def test_policy_delay_window_matches_delay_windows():
    env = gym.make("PAMNonlinear-v0", reference="step", duration=3.0)
    model = KoopmanModel.fit(random_input_trajectories(env, 2, seed=0), 0.01, n_centers=8, delays=2, ridge=1e-9)
    policy = KoopmanMPCPolicy.from_env(env, model)
    rng = np.random.default_rng(0)
    states, inputs = rng.normal(size=(6, 3)), rng.normal(size=(6, 1))
    windows = [policy.window(0, states[k], inputs[k]) for k in range(6)]  # inputs[k] is the u_prev seen with states[k]
    np.testing.assert_array_equal(windows[-1], delay_windows(states, np.vstack([inputs[1:], [[0.0]]]), 2)[-1])


def test_koopman_mpc_first_move_matches_cvxpy_on_the_stated_problem():
    """The lifted model of PAM-v0 (exact, no centers): the condensed QP's first move vs cvxpy + Clarabel on z_{i+1} = A z_i + B u_i."""
    env = gym.make("PAM-v0", reference="random", limits={"contraction": (0.0, 0.04), "voltage_rate": 200.0})
    core = env.unwrapped
    model = KoopmanModel.fit(random_input_trajectories(gym.make("PAM-v0", reference="step"), 3, seed=0), core.dt, n_centers=0)
    p, m = 10, 3
    policy = KoopmanMPCPolicy.from_env(env, model, horizon=p, control_horizon=m, solver="osqp")
    lim = core.limits
    rng = np.random.default_rng(3)
    obs, _ = env.reset(seed=0)
    checked = active = 0
    for trial in range(30):
        obs = obs.astype(np.float64).copy()
        obs[:3] = [rng.uniform(0.01, 0.045), rng.uniform(-0.05, 0.05), rng.uniform(1.0, 5.0)]
        obs[3] = rng.uniform(0, 10)
        obs[4] = rng.uniform(0.01, 0.05)
        action, _ = policy.predict(obs, episode_start=[True])
        z0 = model.lift(obs[:3])
        u = cp.Variable((m, 1))
        z = z0
        cost = 0
        constraints = [u >= lim.input_lower[0], u <= lim.input_upper[0]]
        previous = obs[3]
        for j in range(m):
            cost += policy.r_delta[0, 0] * cp.square(u[j, 0] - previous)
            constraints.append(cp.abs(u[j, 0] - previous) <= 200.0 * core.dt)
            previous = u[j, 0]
        for i in range(p):
            z = model.a @ z + model.b[:, 0] * u[min(i, m - 1), 0]
            cost += policy.q[0, 0] * cp.square(z[0] - obs[4])
            constraints += [z[0] >= 0.0, z[0] <= 0.04, z[2] >= 0.0, z[2] <= 6.0]
        problem = cp.Problem(cp.Minimize(cost), constraints)
        problem.solve(solver=cp.CLARABEL)
        if problem.status != "optimal":
            continue
        expected = 2 * (u.value[0, 0] - lim.input_lower[0]) / (lim.input_upper[0] - lim.input_lower[0]) - 1
        assert policy.diagnostics[0]["fallback"] is None
        assert action[0] == pytest.approx(expected, abs=1e-4), f"trial {trial}"
        checked += 1
        active += sum(c.dual_value is not None and np.any(np.abs(c.dual_value) > 1e-6) for c in constraints)
    assert checked >= 20 and active >= 10


def test_koopman_mpc_falls_back_instead_of_crashing():
    env = gym.make("PAMNonlinear-v0", limits={"contraction": (0.0, 0.02)})
    model = KoopmanModel.load("models/PAMNonlinear-v0/koopman.npz")
    policy = KoopmanMPCPolicy.from_env(env, model)
    obs, _ = env.reset(seed=0)  # 35 mm: far above the 20 mm bound, which one step cannot reach
    action, _ = policy.predict(obs)
    assert policy.diagnostics[0]["fallback"] == "relaxed" and np.isfinite(action).all()


def test_shipped_koopman_model_beats_the_single_linear_mpc_on_the_muscle():
    model = KoopmanModel.load("models/PAMNonlinear-v0/koopman.npz")
    env = gym.make("PAMNonlinear-v0", duration=5.0)
    koopman = score(rollout(env, KoopmanMPCPolicy.from_env(env, model), seed=0))["nrmse_pct"]
    linear = score(rollout(env, MPCPolicy.from_env(env), seed=0))["nrmse_pct"]
    assert koopman < 0.8 * linear


def test_bad_policy_options_raise():
    env = gym.make("PAMNonlinear-v0")
    model = KoopmanModel.load("models/PAMNonlinear-v0/koopman.npz")
    with pytest.raises(ValueError, match=r"`control_horizon` must be <= `horizon` \(5\), got 6"):
        KoopmanMPCPolicy.from_env(env, model, horizon=5, control_horizon=6)
    with pytest.raises(ValueError, match=r"fitted at dt = 0.01 s, the env steps at 0.001 s"):
        KoopmanMPCPolicy.from_env(gym.make("PAM-v0", params=dataclasses.replace(PAMParams(), dt=0.001)), model)
    with pytest.raises(ValueError, match=r"the Koopman model has 3 states and 1 inputs, the env's plant 2 and 1"):
        KoopmanMPCPolicy.from_env(gym.make("DCMotor-v0"), model)


def test_more_bad_koopman_inputs_raise(tmp_path):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"must be \(samples, n\) with one row per sample"):
        edmdc(rng.normal(size=(10, 2)), rng.normal(size=(9, 1)), rng.normal(size=(10, 2)))
    with pytest.raises(ValueError, match=r"`ridge` must be a finite number >= 0, got -1"):
        edmdc(rng.normal(size=(10, 2)), rng.normal(size=(10, 1)), rng.normal(size=(10, 2)), ridge=-1)
    with pytest.raises(ValueError, match=r"`delays` must be an integer >= 0, got -1"):
        KoopmanModel.fit([], 0.01, delays=-1)
    with pytest.raises(ValueError, match=r"`n_centers` must be an integer >= 0, got 2.5"):
        KoopmanModel.fit([], 0.01, n_centers=2.5)
    with pytest.raises(ValueError, match=r"a trajectory needs one more state than inputs, got 5 states and 5 inputs"):
        KoopmanModel.fit([(rng.normal(size=(5, 3)), rng.normal(size=(5, 1)))], 0.01)
    with pytest.raises(ValueError, match=r"no trajectory is longer than the 3 delays"):
        KoopmanModel.fit([(rng.normal(size=(4, 3)), rng.normal(size=(3, 1)))], 0.01, delays=3)
    np.savez(tmp_path / "partial.npz", a=np.eye(2))
    with pytest.raises(ValueError, match=r"lacks \['b', 'centers', 'delays', 'dt', 'n_states', 'scale', 'shift'\]"):
        KoopmanModel.load(tmp_path / "partial.npz")
    with pytest.raises(ValueError, match=r"`episodes` must be an integer >= 1, got 0"):
        random_input_trajectories(gym.make("PAMNonlinear-v0"), 0)
    model = KoopmanModel.load("models/PAMNonlinear-v0/koopman.npz")
    with pytest.raises(ValueError, match=r"`solver` must be one of \['osqp', 'daqp'\], got 'cvx'"):
        KoopmanMPCPolicy.from_env(gym.make("PAMNonlinear-v0"), model, solver="cvx")
    with pytest.raises(ValueError, match="lifts the measured state: make the env with observe='state'"):
        KoopmanMPCPolicy.from_env(gym.make("PAMNonlinear-v0", observe="output"), model)


def test_a_model_file_with_nan_is_refused_at_load(tmp_path):
    # It loaded, then failed inside OSQP (`OSQPException: '4'`) at the first solve.
    with np.load("models/PAMNonlinear-v0/koopman.npz") as data:
        fields = {k: data[k] for k in data.files}
    fields["a"] = fields["a"].copy()
    fields["a"][0, 0] = np.nan
    np.savez(tmp_path / "nan.npz", **fields)
    with pytest.raises(ValueError, match=r"nan.npz holds NaN or inf in \['a'\]; refit it"):
        KoopmanModel.load(tmp_path / "nan.npz")
