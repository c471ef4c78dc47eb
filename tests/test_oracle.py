"""The full-information optimum of an episode: its QP is the env's own cost, an independent solver agrees, and no
controller's episode cost is below it."""

import csv

import cvxpy as cp
import gymnasium as gym
import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from controllers.mpc.oracle import episode_optimum, episode_qp, replay
from controllers.registry import make_policy
from pam_envs.evaluation import rollout, scenario

# Short episodes, with the constraint-stress scenario among them: its bounds bind, so the violation terms count.
CASES = [
    ("DCMotor-v0", "emg", 0.3),
    ("DCMotor-v0", "stress", 0.3),
    ("PAM-v0", "emg", 2.0),
    ("PAM-v0", "stress", 2.0),
]


def maker(env_id, name, duration):
    return lambda: scenario(name).make_env(env_id, duration=duration)


def episode_cost(env_id, name, duration, spec, seed):
    env = maker(env_id, name, duration)()
    episode = rollout(env, make_policy(spec, env), seed)
    return -float(np.sum(episode.reward)), episode


@pytest.mark.parametrize(("env_id", "name", "duration"), CASES)
def test_the_qp_is_the_envs_own_episode_cost_at_a_controllers_trajectory(env_id, name, duration):
    # z = [u, x, v, t] of LQR's episode as the env recorded it: the QP's cost there is the env's J, and z is feasible.
    j_env, episode = episode_cost(env_id, name, duration, "lqr", seed=3)
    env = maker(env_id, name, duration)()
    qp = episode_qp(env, seed=3)
    checks = env.unwrapped.step_cost
    v = [episode.violations[state] for state, *_ in checks.state_checks]
    t = [episode.violations[rate] for rate, *_ in checks.rate_checks]
    assert any(np.any(a > 0) for a in v + t) or name != "stress"  # stress episodes put the violation terms to work
    z = np.concatenate([episode.input.ravel(), episode.state.ravel(), *(np.column_stack(a).ravel() for a in (v, t) if a)])
    assert z.size == qp.p.shape[0]
    assert qp.cost(z) == pytest.approx(j_env, rel=1e-9)
    residual = qp.a @ z
    assert np.all(residual >= qp.lower - 1e-7 * (1 + np.abs(qp.lower))) and np.all(
        residual <= qp.upper + 1e-7 * (1 + np.abs(qp.upper))
    )


@pytest.mark.parametrize(("env_id", "name", "duration"), CASES)
def test_two_other_solvers_find_the_same_optimum_and_the_replay_gives_it(env_id, name, duration):
    result = episode_optimum(maker(env_id, name, duration), seed=1)
    qp = episode_qp(maker(env_id, name, duration)(), seed=1)
    # cvxpy's own formulation of the same problem (solved by Clarabel through cvxpy).
    z = cp.Variable(qp.p.shape[0])
    finite_low, finite_high = np.isfinite(qp.lower), np.isfinite(qp.upper)
    problem = cp.Problem(
        cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(qp.p)) + qp.q @ z + qp.constant),
        [qp.a[finite_low] @ z >= qp.lower[finite_low], qp.a[finite_high] @ z <= qp.upper[finite_high]],
    )
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-13, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert problem.status == "optimal"
    assert result.qp_cost == pytest.approx(problem.value, rel=1e-6)
    # OSQP (ADMM, another algorithm) on the problem rescaled by the optimum's magnitudes, which it needs here.
    scale = np.maximum(np.abs(z.value), 1e-3)
    s = sp.diags(scale)
    solver = osqp.OSQP()
    solver.setup((s @ qp.p @ s).tocsc(), scale * qp.q, (qp.a @ s).tocsc(), np.clip(qp.lower, -1e30, 1e30),
                 np.clip(qp.upper, -1e30, 1e30), eps_abs=1e-10, eps_rel=1e-10, max_iter=400_000, polishing=True, verbose=False)  # fmt: skip
    admm = solver.solve(raise_error=False)
    assert admm.info.status == "solved"
    assert qp.cost(scale * admm.x) == pytest.approx(result.qp_cost, rel=2e-5)
    assert result.cost == pytest.approx(result.qp_cost, rel=1e-7)  # the env's own J of the optimal inputs


@pytest.mark.parametrize(("env_id", "name", "duration"), CASES)
def test_no_controller_beats_the_oracle(env_id, name, duration):
    rng = np.random.default_rng(0)
    for seed in (0, 1, 2):
        oracle = episode_optimum(maker(env_id, name, duration), seed).cost
        for spec in ("lqr", "mpc", "pid", "mpc-of"):
            j, _ = episode_cost(env_id, name, duration, spec, seed)
            assert oracle <= j * (1 + 1e-7), (spec, seed, oracle, j)
        env = maker(env_id, name, duration)()
        steps = env.unwrapped.episode_steps
        base = env.unwrapped
        random_inputs = base.limits.input_lower + rng.random((steps, base.plant.n_inputs)) * (
            base.limits.input_upper - base.limits.input_lower
        )
        assert oracle <= replay(maker(env_id, name, duration), seed, random_inputs)


def test_the_nonlinear_muscle_needs_a_nonlinear_program():
    with pytest.raises(TypeError, match="the episode QP needs a linear plant; PAMNonlinear-v0 simulates MuscleSimulator"):
        episode_qp(gym.make("PAMNonlinear-v0"), seed=0)


def test_the_oracle_row_plays_the_optimum_in_a_rollout_and_in_the_evaluator(tmp_path):
    make = maker("PAM-v0", "emg", 2.0)
    env = make()
    played = -float(np.sum(rollout(env, make_policy("oracle", env), seed=4).reward))
    again = -float(np.sum(rollout(env, make_policy("oracle", env), seed=5).reward))  # a second episode, solved afresh
    assert played == pytest.approx(episode_optimum(make, 4).cost, rel=1e-9)
    assert again == pytest.approx(episode_optimum(make, 5).cost, rel=1e-9)
    import evaluate

    arguments = ["--envs", "PAM-v0", "--scenarios", "emg", "--controllers", "lqr", "oracle", "--seeds", "2",
                 "--duration", "2", "--no-agents", "--no-plots", "--no-progress", "--output", str(tmp_path), "--run", "o"]  # fmt: skip
    assert evaluate.main(arguments) == 0
    with open(tmp_path / "o" / "episodes.csv", newline="") as stream:
        rows = {(r["controller"], r["seed"]): r for r in csv.DictReader(stream)}
    for seed in ("0", "1"):
        assert float(rows[("oracle", seed)]["nrmse_pct"]) < float(rows[("lqr", seed)]["nrmse_pct"])


def test_the_oracle_is_refused_where_it_does_not_apply():
    from controllers.specs import ControllerSpec

    for spec, env_id, message in [
        ("filtered:oracle", "PAM-v0", "not filtered or compiled"),
        ("filtered:oracle", "PAMNonlinear-v0", "not filtered or compiled"),
    ]:
        with pytest.raises(ValueError, match=message):
            ControllerSpec.parse(spec).check(env_id)


def test_the_symbolic_muscle_step_is_the_envs_own_step():
    from pam_envs.muscle import symbolic_step

    env = gym.make("PAMNonlinear-v0", parameter_spread=0.2)
    env.reset(seed=4)
    simulator = env.unwrapped.episode_data().simulator
    step = symbolic_step(simulator.coefficients())
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = [rng.uniform(-0.01, 0.07), rng.uniform(-0.3, 0.3), rng.uniform(0, 6)]  # the end stops included
        u, w = rng.uniform(0, 10), rng.uniform(-80, 80)
        np.testing.assert_allclose(
            step(x, u, w).full().ravel(), simulator.step(np.array([*x, u, w, 1.0]))[:3], rtol=1e-12, atol=1e-14
        )


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["PAMNonlinear-v0", "PAMExo-v0"])
@pytest.mark.parametrize("name", ["emg", "stress"])
def test_the_nonlinear_oracle_improves_on_its_warm_start_and_its_cost_is_the_envs(env_id, name):
    from controllers.mpc.oracle import OraclePolicy, episode_nlp, warm_start

    make = lambda: scenario(name).make_env(env_id, duration=2.0, reference_preview=7)  # noqa: E731
    env = make()
    observation, _ = env.reset(seed=20000)
    warm, _ = warm_start(env, observation)
    inputs, cost, status = episode_nlp(env, warm)
    assert inputs.shape == (200, env.action_space.shape[0]) and status != "warm start"
    assert replay(make, 20000, inputs) == pytest.approx(cost, rel=1e-6)  # the program's model is the env's plant
    # Measured on the muscle: emg 0.0442 (plain adaptive MPC's episode) to 0.0420, 4.8 % lower; stress 12.35
    # (scheduled MPC) to 9.43. On the elbow (two valves, the interaction torque's bound among the penalties): emg
    # 0.00347 (offset-free reward-matched MPC's episode) to 0.00242; stress 46.6 to 20.2.
    assert cost < 0.97 * replay(make, 20000, warm)
    # As a policy, on the env it was built on.
    env = make()
    episode = rollout(env, OraclePolicy.from_env(env), 20000)
    assert -float(np.sum(episode.reward)) == pytest.approx(cost, rel=1e-6)
