import hypothesis
import numpy as np
import pytest
from hypothesis import strategies as st
from scipy.signal import cont2discrete

from pam_envs import DCMotorParams, Limits, LinearPlant, PAMParams
from pam_envs.plant import zoh

PARAMS = {
    "dc-default": DCMotorParams(),
    "dc-report": DCMotorParams.report(),
    "pam-default": PAMParams(),
    "pam-report": PAMParams.report(),
}


@pytest.mark.parametrize("name", PARAMS)
def test_zoh_matches_scipy_cont2discrete(name):
    plant = PARAMS[name].plant()
    ad, bd, *_ = cont2discrete((plant.a, plant.b, plant.c, plant.d), plant.dt, method="zoh")
    np.testing.assert_allclose(plant.ad, ad, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(plant.bd, bd, rtol=1e-10, atol=1e-14)
    _, ed, *_ = cont2discrete((plant.a, plant.e, plant.c, np.zeros((1, 1))), plant.dt, method="zoh")
    np.testing.assert_allclose(plant.ed, ed, rtol=1e-10, atol=1e-14)


def test_zoh_of_an_integrator_is_exact():
    ad, bd = zoh([[0.0]], [[2.0]], 0.5)
    assert ad[0, 0] == pytest.approx(1.0) and bd[0, 0] == pytest.approx(1.0)


@pytest.mark.parametrize("name", ["dc-default", "pam-default"])
def test_physical_plants_are_stable(name):
    plant = PARAMS[name].plant()
    radius = np.max(np.abs(np.linalg.eigvals(plant.ad)))
    assert radius < 1.0, f"spectral radius {radius}"


def test_dc_motor_steady_state_matches_closed_form():
    p = DCMotorParams()
    plant = p.plant()
    speed = 50.0
    x_ss, u_ss = plant.steady_state([speed])
    current = p.friction * speed / p.machine_constant
    np.testing.assert_allclose(x_ss, [current, speed], rtol=1e-10)
    np.testing.assert_allclose(u_ss, [p.resistance * current + p.machine_constant * speed], rtol=1e-10)


def test_pam_steady_state_and_dc_gain():
    p = PAMParams()
    plant = p.plant()
    gain = p.force_gain * p.regulator_gain / p.stiffness
    assert gain == pytest.approx(6.74e-3, rel=1e-3), "docs/design.md quotes 6.74 mm/V"
    x_ss, u_ss = plant.steady_state([p.operating_contraction + 0.01])
    np.testing.assert_allclose(u_ss, [p.operating_voltage + 0.01 / gain], rtol=1e-10)
    np.testing.assert_allclose(x_ss[2], p.regulator_gain * u_ss[0], rtol=1e-10)
    np.testing.assert_allclose(plant.y_op, [0.0351])


def test_linear_plant_rejects_bad_shapes_and_dt():
    good = dict(
        a=[[-1.0]],
        b=[[1.0]],
        c=[[1.0]],
        d=[[0.0]],
        dt=0.1,
        state_names=["x"],
        input_names=["u"],
        output_names=["y"],
        state_units=["m"],
        input_units=["V"],
        output_units=["m"],
    )
    LinearPlant(**good)
    with pytest.raises(ValueError, match=r"`a` must be a non-empty square matrix, got shape \(1, 2\)"):
        LinearPlant(**{**good, "a": [[1.0, 2.0]]})
    with pytest.raises(ValueError, match=r"`b` must have shape \(1, nu\)"):
        LinearPlant(**{**good, "b": [[1.0], [2.0]]})
    with pytest.raises(ValueError, match=r"`d` must have shape \(1, 1\), got \(2,\)"):
        LinearPlant(**{**good, "d": [0.0, 0.0]})
    with pytest.raises(ValueError, match=r"`dt` must be a positive finite sample time .* got -0.1"):
        LinearPlant(**{**good, "dt": -0.1})
    with pytest.raises(ValueError, match=r"`state_names` must have 1 entries, got 2"):
        LinearPlant(**{**good, "state_names": ["x", "v"]})
    with pytest.raises(ValueError, match="`a` must be finite"):
        LinearPlant(**{**good, "a": [[np.nan]]})


def test_steady_state_rejects_unreachable_output():
    # Output is a state the input cannot move at equilibrium (a zero at 1).
    plant = LinearPlant(
        a=[[-1.0, 0.0], [0.0, -1.0]],
        b=[[1.0], [0.0]],
        c=[[0.0, 1.0]],
        d=[[0.0]],
        dt=0.1,
        state_names=["x", "z"],
        input_names=["u"],
        output_names=["z"],
        state_units=["-", "-"],
        input_units=["-"],
        output_units=["-"],
    )
    with pytest.raises(ValueError, match=r"no equilibrium for every output \['z'\]"):
        plant.steady_state([1.0])


def test_limits_replace_by_name():
    limits = DCMotorParams().limits()
    assert limits.constraint_names == ("current", "speed")
    new = limits.replace({"current": 1000, "voltage": (-100, 200), "voltage_rate": 5e4, "speed": None})
    np.testing.assert_array_equal(new.state_lower, [-1000, -np.inf])
    np.testing.assert_array_equal(new.state_upper, [1000, np.inf])
    np.testing.assert_array_equal([new.input_lower[0], new.input_upper[0]], [-100, 200])
    assert new.constraint_names == ("current", "voltage_rate")
    np.testing.assert_array_equal(limits.state_upper, [96, 100]), "the original must stay unchanged"


def test_limits_moved_in_shrink_finite_bounds_only_and_refuse_a_margin_that_closes_them():
    limits = DCMotorParams().limits().replace({"speed": (-50.0, np.inf)})
    moved = limits.moved_in([6.0, 10.0], "`margin` (test)")
    np.testing.assert_array_equal(moved.state_lower, [-90.0, -40.0])
    np.testing.assert_array_equal(moved.state_upper, [90.0, np.inf])
    np.testing.assert_array_equal(limits.state_upper, [96.0, np.inf]), "the original must stay unchanged"
    with pytest.raises(ValueError, match=r"`margin` \(test\) closes the bounds of \['current'\] .*use a smaller one"):
        limits.moved_in([96.0, 0.0], "`margin` (test)")
    with pytest.raises(ValueError, match=r"closes the bounds of \['current'\] "):  # speed's upper bound is inf
        limits.moved_in([1e300, 1e300], "`margin` (test)")
    for margin in ([np.nan, 0.0], [np.inf, 0.0], [-1.0, 0.0], [1.0]):
        with pytest.raises(ValueError, match=r"`margin` \(test\) gives the margins .* 2 finite values >= 0, one per state"):
            limits.moved_in(margin, "`margin` (test)")


@hypothesis.settings(max_examples=200, deadline=None, derandomize=True)
@hypothesis.given(margin=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=3))
def test_limits_moved_in_either_refuses_a_margin_or_keeps_every_bound_open_and_inside_the_old(margin):
    # What a broken estimate (a NaN or inf standard deviation, a negative one) or a huge bound would send.
    limits = DCMotorParams().limits().replace({"speed": (-50.0, np.inf)})
    try:
        moved = limits.moved_in(margin, "`margin` (test)")
    except ValueError as error:
        assert "`margin` (test)" in str(error)
        return
    assert np.all(moved.state_lower < moved.state_upper)
    assert np.all(moved.state_lower >= limits.state_lower) and np.all(moved.state_upper <= limits.state_upper)
    assert moved.state_upper[1] == np.inf, "an infinite bound stays infinite"


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"torque": 1.0}, r"unknown limit name 'torque'; valid names are \['current', 'speed', 'voltage', 'voltage_rate'\]"),
        ({"current": (5, -5)}, r"bound `current` must satisfy low < high, got \(5.0, -5.0\)"),
        ({"current": -3}, r"bound `current` given as a magnitude must be positive, got -3"),
        ({"voltage": None}, r"input `voltage` must stay bounded"),
        ({"voltage_rate": -1.0}, r"input-rate bound of `voltage` must be positive"),
        ({"voltage_rate": (0, 1)}, r"rate bound `voltage_rate` must be one positive number"),
    ],
)
def test_limits_replace_rejects_bad_overrides(overrides, message):
    with pytest.raises(ValueError, match=message):
        DCMotorParams().limits().replace(overrides)


def test_limits_reject_inverted_and_infinite_input_bounds():
    with pytest.raises(ValueError, match=r"input bounds of `u` must be finite with low < high, got \(1.0, 0.0\)"):
        Limits(["u"], [1.0], [0.0], ["x"], [-1.0], [1.0])
    with pytest.raises(ValueError, match=r"input bounds of `u` must be finite"):
        Limits(["u"], [-np.inf], [0.0], ["x"], [-1.0], [1.0])
    with pytest.raises(ValueError, match=r"state bounds of `x` must satisfy low < high, got \(1.0, -1.0\)"):
        Limits(["u"], [0.0], [1.0], ["x"], [1.0], [-1.0])
