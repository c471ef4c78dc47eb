import dataclasses
import re

import gymnasium as gym
import hypothesis
import numpy as np
import pytest
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from pam_envs import PAMNonlinearParams, PAMParams
from pam_envs.muscle import RK4_STABLE

DESIGN_EQUILIBRIA_MM = {1: 5.3, 2: 22.3, 3: 35.1, 4: 45.1, 5: 53.3, 6: 60.0}


def run(env_id, voltages, seconds, **kwargs):
    """Contraction over ``seconds`` with the voltage held at each value in turn from the 3 bar equilibrium."""
    env = gym.make(env_id, reference="step", **kwargs)
    env.reset(seed=0)
    u = env.unwrapped
    low, high = u.limits.input_lower[0], u.limits.input_upper[0]
    out = []
    for voltage in voltages:
        action = np.array([2 * (voltage - low) / (high - low) - 1], dtype=np.float32)
        for _ in range(round(seconds / u.dt)):
            out.append(env.step(action)[4]["state"])
    return np.array(out)


def test_linearization_at_3_bar_reproduces_pam_v0():
    nonlinear, linear = PAMNonlinearParams().plant(), PAMParams().plant()
    for name in ("a", "b", "e", "ad", "bd", "ed"):
        np.testing.assert_allclose(getattr(nonlinear, name), getattr(linear, name), rtol=0.01, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(nonlinear.x_op, linear.x_op, rtol=0.01)
    np.testing.assert_allclose(nonlinear.u_op, linear.u_op, rtol=0.01)


def test_design_md_muscle_numbers_at_3_bar():
    params = PAMNonlinearParams()
    x, _ = params.equilibrium(3.0)
    h = 1e-7
    stiffness = -(params.muscle_force(x[0] + h, 3.0) - params.muscle_force(x[0] - h, 3.0)) / (2 * h)
    force_gain = (params.muscle_force(x[0], 3.0 + 1e-6) - params.muscle_force(x[0], 3.0 - 1e-6)) / 2e-6
    assert stiffness == pytest.approx(14461, rel=1e-3)
    assert force_gain == pytest.approx(184.8, rel=1e-3)


@pytest.mark.parametrize("pressure, expected_mm", DESIGN_EQUILIBRIA_MM.items())
def test_static_equilibria_match_design_md_and_the_simulation_settles_there(pressure, expected_mm):
    params = PAMNonlinearParams()
    x, u = params.equilibrium(pressure)
    assert 1000 * x[0] == pytest.approx(expected_mm, abs=2.0)
    settled = run("PAMNonlinear-v0", [u[0]], 3.0)[-1]
    assert 1000 * settled[0] == pytest.approx(1000 * x[0], abs=0.01)
    assert settled[2] == pytest.approx(pressure, abs=1e-3)


def test_rk4_control_step_matches_an_adaptive_reference_integrator():
    """Each 10 ms step of RK4 (1 ms substeps) against scipy's DOP853 at rtol 1e-10, inputs random, stops untouched."""
    env = gym.make("PAMNonlinear-v0", reference="step", disturbance="random")
    u = env.unwrapped
    params = u.params
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(100):
        x = u._x
        action = rng.uniform(-0.6, 0.6, 1).astype(np.float32)
        _, _, _, _, info = env.step(action)
        force = info["disturbance"][0]
        exact = solve_ivp(
            lambda t, s, v=info["input"], f=force: params.derivative(s, v, f),
            (0, u.dt),
            x,
            method="DOP853",
            rtol=1e-10,
            atol=1e-13,
        ).y[:, -1]
        worst = max(worst, abs(exact[0] - info["state"][0]))
    assert worst < 1e-7, f"largest contraction error {worst} m"


def test_the_hand_unrolled_integrator_is_rk4_on_the_pure_model():
    """MuscleSimulator.step against RK4 written here on PAMNonlinearParams.derivative (the pressure exact at each stage, as the loop does)."""
    params = PAMNonlinearParams()
    simulator = params.simulator()
    rng = np.random.default_rng(4)
    h = params.substep
    for _ in range(50):
        x = np.array([rng.uniform(0.005, 0.06), rng.uniform(-0.1, 0.1), rng.uniform(0.5, 5.5)])
        u, force = rng.uniform(0.0, 10.0), rng.uniform(-50, 50)
        stepped = simulator.step(np.array([*x, u, force, 1.0]))
        s, v, p = x
        target, decay = params.regulator_gain * u, np.exp(-0.5 * h / params.time_constant)
        for _ in range(round(params.dt / h)):
            p_mid = target + (p - target) * decay
            p_end = target + (p_mid - target) * decay

            def acceleration(s_, v_, p_, u=u, force=force):
                return params.derivative([s_, v_, p_], [u], force)[1]

            a1 = acceleration(s, v, p)
            a2 = acceleration(s + h / 2 * v, v + h / 2 * a1, p_mid)
            a3 = acceleration(s + h / 2 * (v + h / 2 * a1), v + h / 2 * a2, p_mid)
            a4 = acceleration(s + h * (v + h / 2 * a2), v + h * a3, p_end)
            s, v, p = (
                s + h / 6 * (v + 2 * (v + h / 2 * a1) + 2 * (v + h / 2 * a2) + (v + h * a3)),
                v + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4),
                p_end,
            )
        np.testing.assert_allclose(stepped[:3], [s, v, p], rtol=1e-11, atol=1e-13)
        assert stepped[3] == stepped[0], "the output is the contraction"


def test_small_step_matches_the_linear_model_within_5_percent():
    nonlinear = run("PAMNonlinear-v0", [5.3], 2.0)[:, 0]
    linear = run("PAM-v0", [5.3], 2.0)[:, 0]
    x_op = PAMNonlinearParams().equilibrium(3.0)[0][0]
    rise_nl, rise_lin = nonlinear - x_op, linear - PAMParams().operating_contraction
    step = abs(rise_lin[-1])
    assert abs(rise_nl[-1] - rise_lin[-1]) <= 0.05 * step, "steady-state gain"
    assert np.sqrt(np.mean((rise_nl - rise_lin) ** 2)) <= 0.05 * step, "the whole response, RMS"
    # The rise itself runs against 1500 N s/m (contracting) where the linear model has the
    # mean 1150, so the transient differs by up to 10 % of the step.
    assert np.max(np.abs(rise_nl - rise_lin)) <= 0.12 * step


def test_plus_minus_2_volt_steps_are_asymmetric_on_the_muscle_and_not_on_the_linear_model():
    ratios = {}
    for env_id, x_op in [
        ("PAMNonlinear-v0", PAMNonlinearParams().equilibrium(3.0)[0][0]),
        ("PAM-v0", PAMParams().operating_contraction),
    ]:
        up = run(env_id, [7.0], 3.0)[-1, 0] - x_op
        down = run(env_id, [3.0], 3.0)[-1, 0] - x_op
        ratios[env_id] = -down / up
    assert ratios["PAM-v0"] == pytest.approx(1.0, rel=1e-6)
    assert ratios["PAMNonlinear-v0"] > 1.2, "the gain falls with pressure: -2 V moves further than +2 V"


def test_analytic_and_finite_difference_jacobians_agree():
    params = PAMNonlinearParams()
    for state, u in [((0.035, 0.0, 3.0), 5.0), ((0.01, 0.05, 1.2), 2.0), ((0.055, -0.08, 5.5), 9.0), ((0.03, 0.001, 2.5), 4.0)]:
        a, b = params.jacobians(state, [u])
        a_fd, b_fd = params.jacobians(state, [u], method="fd")
        np.testing.assert_allclose(a, a_fd, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b, b_fd, rtol=1e-8)


def test_linearization_off_equilibrium_keeps_the_drift():
    params = PAMNonlinearParams()
    state, u = np.array([0.02, 0.04, 2.2]), np.array([6.0])
    plant = params.linearize(state, u)
    np.testing.assert_allclose(
        plant.a @ (state - plant.x_op) + plant.b @ (u - plant.u_op), params.derivative(state, u), rtol=1e-10, atol=1e-12
    )


@pytest.mark.parametrize(
    "state, u, message",
    [
        ((0.09, 0.0, 3.0), 5.0, r"contraction 0.09 m outside the end stops \[0.0, 0.075\] m"),
        ((0.03, 0.0, 7.0), 5.0, r"pressure 7.0 bar outside \[0, 6.0\] bar"),
        ((0.03, 0.0, 3.0), 12.0, r"input 12.0 V outside the voltage bounds \[0.0, 10.0\] V"),
        ((0.03, np.nan, 3.0), 5.0, r"finite state"),
    ],
)
def test_linearization_outside_the_model_range_raises(state, u, message):
    with pytest.raises(ValueError, match=message):
        gym.make("PAMNonlinear-v0").unwrapped.params.linearize(state, [u])


def test_end_stops_hold_the_contraction():
    at_rest = run("PAMNonlinear-v0", [0.0], 3.0)
    assert at_rest[:, 0].min() == 0.0 and at_rest[-1, 1] == 0.0, "no pressure: resting on the lower stop"
    short = dataclasses.replace(
        PAMNonlinearParams(), stroke=(0.0, 0.05), contraction_bounds=(0.0, 0.05), reference_range=(0.005, 0.045)
    )
    full = run("PAMNonlinear-v0", [10.0], 3.0, params=short)
    assert full[:, 0].max() == 0.05 and full[-1, 1] == 0.0


def test_hysteresis_opens_a_loop_between_inflation_and_deflation():
    def loop_gap(params):
        env = gym.make("PAMNonlinear-v0", params=params, reference="step", duration=40.0)
        env.reset(seed=0)
        voltages = np.concatenate([np.linspace(5, 9, 1000), np.linspace(9, 1, 2000), np.linspace(1, 5, 1000)])
        states = np.array([env.step(np.array([v / 5 - 1], dtype=np.float32))[4]["state"] for v in voltages])
        rising = np.interp(5.0, states[:1000, 2], states[:1000, 0])
        falling = np.interp(5.0, states[1000:3000, 2][::-1], states[1000:3000, 0][::-1])
        return falling - rising

    without = loop_gap(PAMNonlinearParams())
    with_hysteresis = loop_gap(dataclasses.replace(PAMNonlinearParams(), hysteresis_force=30.0))
    assert abs(without) < 5e-4, "only the damping's lag at this slow sweep"
    # F_h = 30 N against the load's ~16 kN/m: up to ~2 mm each way once h saturates.
    assert with_hysteresis > 1e-3 + abs(without), "deflating passes 5 bar at a larger contraction than inflating"


def test_parameter_spread_randomizes_the_simulated_muscle_only():
    env = gym.make("PAMNonlinear-v0", parameter_spread=0.2)
    env.reset(seed=0)
    u = env.unwrapped
    assert u.simulated_params != u.params and u.params == PAMNonlinearParams()
    assert u.simulated_params.mass != u.params.mass


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(braid_angle=95.0), r"braid_angle must be in \(0, 90\) degrees, got 95.0"),
        (dict(substep=0.003), r"dt \(0.01\) must be a whole number of substeps \(0.003\)"),
        (dict(mass=-1.0), r"mass"),
        (dict(operating_pressure=8.0), r"operating_pressure must be in \(0, 6.0\] bar, got 8.0"),
    ],
)
def test_bad_params_raise_naming_them(change, message):
    with pytest.raises(ValueError, match=message):
        PAMNonlinearParams(**change)


def test_other_bad_inputs_raise_naming_them():
    params = PAMNonlinearParams()
    with pytest.raises(ValueError, match=r"PAMNonlinearParams.force_offset must be a finite number >= 0, got -1.0"):
        PAMNonlinearParams(force_offset=-1.0)
    with pytest.raises(ValueError, match=r"pressure 6.5 bar lies outside the regulator's range \[0, 6.0\] bar"):
        params.equilibrium(6.5)
    with pytest.raises(ValueError, match=r"`method` must be 'analytic' or 'fd', got 'complex'"):
        params.jacobians([0.035, 0.0, 3.0], [5.0], method="complex")


@pytest.mark.parametrize("spread", [0.55, 0.8, 0.99])
def test_every_seed_of_a_large_parameter_spread_resets_and_integrates(spread):
    # Random plants over the documented range ([0, 1) spread of every uncertain parameter): at 0.55 and more,
    # 8.5-23 % of seeds failed at reset (an unreachable operating point), which killed mismatch runs midway.
    env = gym.make("PAMNonlinear-v0", parameter_spread=spread, duration=1.0).unwrapped
    for seed in range(40):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for _ in range(100):
            info = env.step(rng.uniform(-1, 1, 1).astype(np.float32))[4]
            assert np.isfinite(info["state"]).all() and abs(info["state"][1]) < 5.0, (seed, info["state"])
        assert env.simulated_params.stiffest_rate * env.simulated_params.substep <= RK4_STABLE


def test_a_valid_spread_draw_is_what_it_was_before_redraws_existed():
    env = gym.make("PAMNonlinear-v0", parameter_spread=0.2).unwrapped
    env.reset(seed=3)
    first = env.simulated_params
    rng = np.random.default_rng(np.random.default_rng(3).integers(0, 2**63 - 1, size=4)[2])
    expected = {f: getattr(PAMNonlinearParams(), f) * (1 + rng.uniform(-0.2, 0.2)) for f in PAMNonlinearParams.uncertain_fields}
    assert all(getattr(first, f) == v for f, v in expected.items())


def test_a_load_too_light_for_the_rk4_substep_is_refused_and_the_lightest_accepted_one_integrates():
    base = PAMNonlinearParams()
    with pytest.raises(ValueError, match=r"mass 0.5 kg .* too fast for the RK4 substep of 0.001 s .*use a smaller `substep`"):
        dataclasses.replace(base, mass=0.5)
    light = dataclasses.replace(base, mass=0.65)  # |lambda h| = 2.37, inside the bound
    fine = dataclasses.replace(light, substep=1e-4)
    coarse_env = gym.make("PAMNonlinear-v0", params=light, reference="steps").unwrapped
    fine_env = gym.make("PAMNonlinear-v0", params=fine, reference="steps").unwrapped
    coarse_env.reset(seed=0)
    fine_env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(300):
        action = rng.uniform(-1, 1, 1).astype(np.float32)
        a, b = coarse_env.step(action)[4]["state"], fine_env.step(action)[4]["state"]
        assert abs(a[0] - b[0]) < 1e-5  # metres: the 1 ms RK4 agrees with a ten times finer one


# Every uncertain parameter over the range `parameter_spread` in [0, 1) documents: a factor in (0, 2) of its nominal value.
FACTORS = st.fixed_dictionaries({name: st.floats(0.01, 1.99) for name in PAMNonlinearParams.uncertain_fields})


@hypothesis.settings(max_examples=60, deadline=None, derandomize=True)
@hypothesis.given(factors=FACTORS, seed=st.integers(0, 2**32 - 1))
def test_any_plant_of_the_documented_range_is_refused_with_a_reason_or_integrates_accurately(factors, seed):
    base = PAMNonlinearParams()
    try:
        params = dataclasses.replace(base, **{name: getattr(base, name) * f for name, f in factors.items()})
    except ValueError as refusal:
        # Refused plants say why: an unreachable operating point or a load the RK4 substep cannot integrate.
        assert re.search(r"operating_pressure|too fast for the RK4 substep|must be", str(refusal)), str(refusal)
        return
    assert params.stiffest_rate * params.substep <= RK4_STABLE
    coarse = gym.make("PAMNonlinear-v0", params=params, reference="steps").unwrapped
    fine = gym.make(
        "PAMNonlinear-v0", params=dataclasses.replace(params, substep=params.substep / 10), reference="steps"
    ).unwrapped
    coarse.reset(seed=seed % 1000)
    fine.reset(seed=seed % 1000)
    rng = np.random.default_rng(seed)
    for _ in range(60):
        action = rng.uniform(-1, 1, 1).astype(np.float32)
        a, b = coarse.step(action)[4]["state"], fine.step(action)[4]["state"]
        assert np.isfinite(a).all() and abs(a[1]) < 5.0, a
        assert abs(a[0] - b[0]) < 1e-4, (a, b)  # metres: the 1 ms RK4 agrees with a ten times finer one


@hypothesis.settings(max_examples=60, deadline=None, derandomize=True)
@hypothesis.given(spread=st.floats(0.0, 0.99), seed=st.integers(0, 2**32 - 1))
def test_any_spread_and_seed_resets_and_integrates(spread, seed):
    env = gym.make("PAMNonlinear-v0", parameter_spread=spread, duration=0.5).unwrapped
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(50):
        state = env.step(rng.uniform(-1, 1, 1).astype(np.float32))[4]["state"]
        assert np.isfinite(state).all() and abs(state[1]) < 5.0, state
