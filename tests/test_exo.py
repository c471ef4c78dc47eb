"""PAMExo-v0's physics against things nobody here wrote: a hand computation of the static equilibrium, the
co-contraction stiffness of an antagonistic pair, energy conservation, and the checkers of Gymnasium and SB3."""

import math
import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from scipy.integrate import quad
from scipy.optimize import brentq
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from pam_envs import ExoParams, IntentReference, Patient, Step
from pam_envs.exo import PRESETS

DEG = math.pi / 180


# ------------------------------------------------------------------ the hand computation, from the data alone
def festo_force(x, pressure):
    """DMSP-20-300 (r0 10 mm, L0 300 mm, alpha0 24.87 deg, k 0.778, F0 94.7 N, k_el 2477 N): Tondu-Lopez plus elastic."""
    a = 3 / math.tan(math.radians(24.87)) ** 2
    b = 1 / math.sin(math.radians(24.87)) ** 2
    eps = x / 0.300
    force = math.pi * 0.010**2 * pressure * 1e5 * (a * (1 - 0.778 * eps) ** 2 - b) - 94.7 - 2477 * eps
    return max(force, 0.0)


def arm_moment():
    """m l of forearm, hand and cuff for 75 kg, 1.75 m (Winter 2009, Table 4.1 and Figure 4.1) [kg m]."""
    forearm = 0.146 * 1.75
    hand = 0.108 * 1.75
    return 0.016 * 75 * 0.430 * forearm + 0.006 * 75 * (forearm + 0.506 * hand) + 0.3 * 0.15


def hand_torque(theta, p_f, p_e):
    """Every static torque on the elbow [N m]: 22 mm pulley, 30 mm pre-contraction at 70 deg, gravity, 1 N m/rad about 70 deg."""
    shift = 0.022 * (theta - 70 * DEG)
    muscles = 0.022 * (festo_force(0.030 + shift, p_f) - festo_force(0.030 - shift, p_e))
    return muscles - arm_moment() * 9.81 * math.sin(theta) - 1.0 * (theta - 70 * DEG)


def settle(params, pressures, seconds=10.0, x0=None, torque=0.0):
    """The simulated joint after `seconds` with the valves holding `pressures` (and a constant torque)."""
    simulator = params.simulator()
    k = params.regulator_gain
    x = list(x0) if x0 is not None else [params.operating_angle * DEG, 0.0, *pressures]
    for _ in range(round(seconds / params.dt)):
        x = simulator.step(np.array([*x, pressures[0] / k, pressures[1] / k, torque, 1.0]))[:4].tolist()
    return x


@pytest.mark.parametrize("pressures", [(3.0, 3.0), (4.0, 2.5), (2.5, 4.0), (5.0, 5.0), (6.0, 2.0)])
def test_the_simulated_equilibrium_is_the_hand_computed_angle_to_a_tenth_of_a_degree(pressures):
    angle = brentq(lambda t: hand_torque(t, *pressures), 1e-6, 140 * DEG - 1e-6)
    params = ExoParams()
    simulated = settle(params, pressures)
    assert abs(simulated[1]) < 1e-4  # at rest
    assert abs(simulated[0] - angle) / DEG < 0.1
    assert abs(params.equilibrium(*pressures)[0][0] - angle) / DEG < 1e-6


@pytest.mark.parametrize("angle", [40.0, 70.0, 100.0])
def test_the_joint_stiffens_with_co_contraction_and_the_linearization_has_the_simulated_stiffness(angle):
    """Stiffness measured as a torque over the angle it moves the simulated joint, at three co-contractions."""
    params = ExoParams()
    measured = []
    for mean in (2.5, 3.5, 4.5):
        theta = angle * DEG
        pressures = params.pressures_at(theta, mean)
        start = [theta, 0.0, *pressures]
        push = 0.05  # N m
        plus = settle(params, pressures, x0=start, torque=push)[0]
        minus = settle(params, pressures, x0=start, torque=-push)[0]
        stiffness = 2 * push / (plus - minus)
        plant = params.linearize(*params.rest_point(angle, mean))
        linear = -plant.a[1, 0] * params.inertia
        assert abs(linear - stiffness) / stiffness < 0.01
        measured.append(stiffness)
    assert measured[0] < measured[1] < measured[2]


def test_the_linearization_is_the_models_jacobian():
    params = ExoParams(patient=Patient(spasticity=0.5))
    x0, u0 = params.rest_point(55.0, 3.5)
    assert np.allclose(params.derivative(x0, u0), 0.0, atol=1e-9)  # an equilibrium
    plant = params.linearize(x0, u0)
    assert np.mean(plant.u_op) == pytest.approx(params.operating_pressure / params.regulator_gain)  # the nominal co-contraction
    assert np.allclose(plant.a @ (x0 - plant.x_op) + plant.b @ (u0 - plant.u_op), 0.0, atol=1e-9)  # the same affine model
    steps = np.array([1e-6, 1e-6, 1e-6, 1e-6])
    a = np.column_stack(
        [(params.derivative(x0 + h * e, u0) - params.derivative(x0 - h * e, u0)) / (2 * h) for h, e in zip(steps, np.eye(4))]
    )
    b = np.column_stack([(params.derivative(x0, u0 + 1e-5 * e) - params.derivative(x0, u0 - 1e-5 * e)) / 2e-5 for e in np.eye(2)])
    assert np.allclose(plant.a, a, rtol=1e-6, atol=1e-6)
    assert np.allclose(plant.b, b, rtol=1e-6, atol=1e-9)
    # Away from rest, extending fast (the spastic resistance acts): the Jacobian still, and the drift's own equilibrium.
    moving = x0 + np.array([0.1, -1.2, 0.4, -0.3])
    plant = params.linearize(moving, u0)
    a = np.column_stack(
        [
            (params.derivative(moving + h * e, u0) - params.derivative(moving - h * e, u0)) / (2 * h)
            for h, e in zip(steps, np.eye(4))
        ]
    )
    assert np.allclose(plant.a, a, rtol=1e-6, atol=1e-6)
    assert np.allclose(plant.a @ (moving - plant.x_op) + plant.b @ (u0 - plant.u_op), params.derivative(moving, u0))


def energy_drift(substep):
    """Largest |E - E0| over 2 s of a joint with no damping and held pressures, E from the hand computation's potential."""
    params = replace(ExoParams(), passive_damping=0.0, muscle_damping=0.0, substep=substep, patient=Patient(impairment=0.0))
    pressures = (3.0, 3.0)
    inertia = params.inertia
    start = 45 * DEG
    x = [start, 0.0, *pressures]
    simulator = params.simulator()

    def energy(state):
        potential = -quad(lambda t: hand_torque(t, *pressures), start, state[0], epsabs=1e-13, epsrel=1e-13)[0]
        return 0.5 * inertia * state[1] ** 2 + potential

    e0 = energy(x)
    drift, swing = 0.0, 0.0
    for _ in range(200):
        x = simulator.step(np.array([*x, 5.0, 5.0, 0.0, 1.0]))[:4].tolist()
        drift = max(drift, abs(energy(x) - e0))
        swing = max(swing, 0.5 * inertia * x[1] ** 2)
    return drift, swing


def test_with_no_damping_and_held_pressures_energy_is_conserved_to_the_order_of_rk4():
    coarse, swing = energy_drift(0.002)
    fine, _ = energy_drift(0.001)
    assert swing > 0.1  # it swings: 0.1 J of kinetic energy at the bottom
    assert fine < 1e-6 * swing
    assert coarse / fine > 12  # fourth order: 16 for halving the step


@pytest.mark.parametrize("preset", ["default", "spastic"])
def test_the_symbolic_elbow_step_is_the_envs_own_step(preset):
    from pam_envs.exo import ExoSimulator

    simulator = ExoSimulator(PRESETS[preset])
    step = simulator.symbolic_step()
    rng = np.random.default_rng(1)
    low, high = PRESETS[preset].stops
    for _ in range(50):
        # Past the end stops, fast both ways (spasticity active), and the valves outside their range.
        x = [rng.uniform(low - 0.1, high + 0.1), rng.uniform(-8.0, 8.0), rng.uniform(0.0, 6.0), rng.uniform(0.0, 6.0)]
        u, w = rng.uniform(0.0, 10.0, 2), rng.uniform(-6.0, 6.0)
        np.testing.assert_allclose(
            step(x, u, w).full().ravel(), simulator.step(np.array([*x, *u, w, 1.0]))[:4], rtol=1e-12, atol=1e-12
        )


def test_gymnasium_and_sb3_check_env_pass_without_warnings():
    assert set(PRESETS) == {"default", "passive", "healthy", "spastic"}  # they differ in the patient alone
    env = gym.make("PAMExo-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)
        sb3_check_env(env)
    # The spastic patient, a preview, a random external torque and a randomized plant at once.
    env = gym.make("PAMExo-v0", params="spastic", reference_preview=6, disturbance="random", parameter_spread=0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)
        sb3_check_env(env)


def test_the_recorded_joint_angle_is_the_file_its_provenance_names_and_the_elbow_tracks_it_within_its_speed_bound():
    import scipy.io

    from controllers import make_policy
    from pam_envs.evaluation import rollout
    from pam_envs.recordings import RECORDED_JOINT

    data = scipy.io.loadmat(RECORDED_JOINT)
    angle = data["angle_deg"].ravel()
    assert (angle.size, float(data["frequency"].ravel()[0])) == (1875, 100.0)
    assert str(np.squeeze(data["source_sha256"])) in (RECORDED_JOINT.parent / "README.md").read_text()
    # Four flexions from about 5 to about 122 deg, faster than the elbow's 90 deg/s bound.
    assert 3 < angle.min() < 8 and 118 < angle.max() < 126
    assert np.count_nonzero(np.diff((angle > 60).astype(int)) == 1) == 4
    assert np.max(np.abs(np.diff(angle))) * 100 > 120
    # As the elbow's reference: each seed a segment spanning its reference range; the checkers pass.
    env = gym.make("PAMExo-v0", reference="joint-file", reference_preview=7)
    low, high = env.unwrapped.reference_range
    drawn = []
    for seed in (0, 1):
        env.reset(seed=seed)
        drawn.append(env.unwrapped.episode_data().reference[:, 0].copy())
    assert all(low[0] - 1e-12 <= r.min() and r.max() <= high[0] + 1e-12 for r in drawn)
    assert np.ptp(drawn[0]) > 0.9 * (high[0] - low[0]) and not np.allclose(drawn[0], drawn[1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)
        sb3_check_env(env)
    # Offset-free MPC holds the speed bound within 1 % though the recording asks for more (LQR: about 4x the bound).
    speeds = {}
    for name in ("mpc-of", "lqr"):
        env = gym.make("PAMExo-v0", reference="joint-file", reference_preview=7)
        speeds[name] = np.max(np.abs(np.asarray(rollout(env, make_policy(name, env), 1).state)[:, 1])) / DEG
    assert speeds["mpc-of"] < 1.01 * 90 and speeds["lqr"] > 2 * 90, speeds


def episode(**kwargs):
    env = gym.make("PAMExo-v0", **kwargs)
    env.reset(seed=3)
    hold = (env.unwrapped.plant.u_op - 5.0) / 5.0  # the operating point's valves, as actions
    infos = [env.step(hold)[4] for _ in range(300)]
    return env, infos


def test_the_patients_torque_comes_from_the_emg_scales_with_impairment_and_is_unmeasured():
    healthy = np.array([i["patient_torque"] for i in episode(params="healthy")[1]])
    half = np.array([i["patient_torque"] for i in episode(params="default")[1]])
    passive = np.array([i["patient_torque"] for i in episode(params="passive")[1]])
    assert np.ptp(healthy) > 1.0
    assert np.allclose(half, 0.5 * healthy)
    assert np.all(passive == 0.0)
    env, infos = episode(params="healthy")
    assert [i["disturbance"][0] for i in infos] == list(healthy)  # the disturbance channel, not the observation
    assert env.observation_space.shape == (7,)


def test_the_intent_and_the_torque_share_the_episodes_emg():
    """The reference is the chain's, and the torque the same EMG's envelopes: no activity difference, no torque."""
    env, infos = episode(params="healthy")
    reference = env.unwrapped._reference[:, 0]
    generator = IntentReference()
    spec = env.unwrapped.reference_spec(np.array([env.unwrapped.plant.x_op[0]]))
    chain = generator.chain(spec, np.random.default_rng(env.unwrapped.stream_seeds["reference"]))
    assert np.allclose(reference[: spec.n_samples], np.clip(chain.reference[:, 0], *env.unwrapped.params.reference_range))
    times = np.arange(300) * env.unwrapped.dt
    torque = Patient(impairment=1.0).torque(chain, times)
    assert np.allclose([i["disturbance"][0] for i in infos], torque)


def test_spasticity_resists_fast_extension_only():
    patient = Patient(spasticity=0.5, spasticity_threshold=30.0)
    assert patient.spastic_torque(-60 * DEG) == pytest.approx(0.5 * 30 * DEG)
    assert patient.spastic_torque(-20 * DEG) == 0.0
    assert patient.spastic_torque(+200 * DEG) == 0.0


def test_the_end_stops_hold_and_every_constraint_is_counted():
    env = gym.make("PAMExo-v0", reference=Step(), params="passive")
    env.reset(seed=0)
    names = set()
    for _ in range(200):  # the flexor at full pressure, the extensor empty: the arm flexes into its stop
        info = env.step(np.array([1.0, -1.0]))[4]
        names |= {n for n, v in info["violations"].items() if v > 0}
        assert 0.0 <= info["state"][0] <= 140 * DEG
    assert info["state"][0] == pytest.approx(140 * DEG)
    assert {"angle", "speed", "interaction_torque"} <= names
    # The valves have no rate bound by default (the muscle's voltage_rate_limit is None).
    assert set(info["violations"]) == {"angle", "speed", "flexor_pressure", "extensor_pressure", "interaction_torque"}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"pretension": 0.01}, "outside its stroke"),
        ({"angle_bounds": (-5.0, 135.0)}, "inside the range of motion"),
        ({"body_mass": -70.0}, "ExoParams.body_mass must be a positive"),
        ({"patient": {"impairment": 0.3, "spasticity": -1.0}}, "Patient.spasticity"),
    ],
)
def test_bad_params_are_refused_naming_the_field(change, message):
    with pytest.raises(ValueError, match=message):
        replace(ExoParams(), **change)


def test_a_co_contraction_that_cannot_hold_the_angle_is_refused_with_the_pressures_it_would_take():
    with pytest.raises(ValueError, match="choose another mean pressure"):
        ExoParams().pressures_at(70 * DEG, 1.0)
    with pytest.raises(ValueError, match=r"Patient\.impairment must be in"):
        Patient(impairment=2.0)


def test_the_angle_alone_cannot_see_the_co_contraction_so_the_offset_free_estimator_measures_the_pressures():
    from controllers.estimation import DisturbanceEstimator

    plant = ExoParams().plant()
    with pytest.raises(ValueError, match="cannot see part of the state"):
        DisturbanceEstimator(plant, "load")  # the outputs alone: the two pressures' sum is invisible in the angle
    measured = ExoParams().tuning.measured
    assert measured == ("angle", "flexor_pressure", "extensor_pressure")
    DisturbanceEstimator(plant, "load", measured=measured)


@pytest.mark.parametrize("name", ["lqr", "mpc", "mpc-of", "adaptive-mpc"])
def test_linear_and_adaptive_controllers_with_two_inputs_track_the_intent_within_the_bounds(name):
    from controllers import make_policy
    from pam_envs.evaluation import rollout
    from pam_envs.evaluation.metrics import score

    env = gym.make("PAMExo-v0", duration=3.0)
    metrics = score(rollout(env, make_policy(name, env), seed=1))
    assert metrics["nrmse_pct"] < 4.0
    assert all(metrics[f"{c}.violating_steps"] == 0 for c in ("angle", "speed", "flexor_pressure", "extensor_pressure"))


def test_robust_mpc_tightens_each_bound_by_the_simulated_one_step_push_of_the_patients_largest_torque():
    """The patient's bound by hand (impairment x gain, plus the spastic resistance at 90 deg/s), and the margin of
    each state bound the simulator's own change over one step under that torque, from the operating point."""
    from controllers import make_policy

    params = ExoParams(patient=Patient(impairment=0.5, spasticity=0.2))
    bound = 0.5 * 4.0 + 0.2 * (90.0 - 30.0) * DEG
    assert params.disturbance_bound == pytest.approx((bound,), rel=1e-12)
    policy = make_policy("robust-mpc", gym.make("PAMExo-v0", params=params))
    plant, simulator = params.plant(), params.simulator()
    pushed, rest = (simulator.step(np.array([*plant.x_op, *plant.u_op, w, 1.0]))[:4] for w in (bound, 0.0))
    margin = policy.limits.state_upper - policy.constraint_limits.state_upper
    np.testing.assert_allclose(margin, np.abs(pushed - rest), rtol=2e-3, atol=1e-12)
    np.testing.assert_allclose(policy.constraint_limits.state_lower - policy.limits.state_lower, margin)
    assert margin[1] > 0 and margin[2] == margin[3] == 0.0  # the torque moves the arm, not the pressures


def test_the_full_robust_tightening_would_take_more_than_the_whole_speed_bound():
    """docs/design.md: Chisci et al.'s tightening at the horizon's far end is the speed the patient's 4 N m can reach
    under the LQR loop, sum_j |(A - B K)^j Ed|, about 130 deg/s, more than the 90 deg/s bound; robust-mpc imposes the
    one-step set alone."""
    from controllers import make_policy

    params = ExoParams(patient=Patient(impairment=1.0))
    policy = make_policy("mpc", gym.make("PAMExo-v0", params=params))
    plant = params.plant()
    closed = plant.ad - plant.bd @ policy.lqr.gain
    push, reach = plant.ed[:, 0] * params.disturbance_bound[0], 0.0
    for _ in range(2000):
        reach += abs(push[1])
        push = closed @ push
    assert 125 < reach / DEG < 135 and reach / DEG > params.speed_limit


def test_with_the_delays_preview_plain_mpc_overspeeds_and_robust_and_offset_free_mpc_keep_every_bound():
    """The episode of docs/exo.md's `delay` table (impairment 1, seed 5) where plain MPC plans to the speed bound and
    the patient's torque pushes the arm past it; robust MPC leaves the torque's one-step room, offset-free MPC estimates
    it, and offset-free MPC tracks best."""
    from controllers import make_policy
    from pam_envs.evaluation import rollout
    from pam_envs.evaluation.metrics import score

    env = gym.make("PAMExo-v0", params=ExoParams(patient=Patient(impairment=1.0)), reference_preview=7)
    metrics = {name: score(rollout(env, make_policy(name, env), 5)) for name in ("mpc", "robust-mpc", "mpc-of")}
    bounds = ("angle", "speed", "flexor_pressure", "extensor_pressure")
    assert metrics["mpc"]["speed.violating_steps"] > 0
    for name in ("robust-mpc", "mpc-of"):
        assert all(metrics[name][f"{c}.violating_steps"] == 0 for c in bounds), (name, metrics[name])
    assert metrics["mpc-of"]["nrmse_pct"] < min(metrics["mpc"]["nrmse_pct"], metrics["robust-mpc"]["nrmse_pct"])


@pytest.mark.parametrize("name", ["mpc", "adaptive-mpc"])
@pytest.mark.parametrize("mean_pressure", [2.5, 3.0, 4.5])
def test_the_cost_holds_the_co_contraction_it_is_given(name, mean_pressure):
    """Two valves, one angle: the input target ``u_op`` carries ``operating_pressure``, so the cost sets the
    co-contraction (a stiffer joint at 4.5 bar) and the tracking is the same; re-linearized at every step, adaptive
    MPC's targets keep it too."""
    from controllers import make_policy
    from pam_envs.evaluation import rollout

    env = gym.make("PAMExo-v0", params=ExoParams(operating_pressure=mean_pressure), duration=3.0)
    episode = rollout(env, make_policy(name, env), seed=1)
    pressures = np.asarray(episode.state)[:, 2:4]
    assert abs(pressures.mean() - mean_pressure) < 0.05


@pytest.mark.skipif(__import__("shutil").which("cc") is None, reason="no C compiler (cc) on this machine")
@pytest.mark.parametrize("name", ["mpc", "mpc-of"])
def test_the_compiled_two_input_mpc_acts_as_the_python_one(name, tmp_path):
    from test_export import assert_acts_as_python

    assert_acts_as_python(gym.make("PAMExo-v0", duration=3.0), name, "double", tmp_path)


def test_random_valve_commands_behind_the_safety_filter_almost_never_leave_the_state_bounds():
    """A broken policy: uniform random valves. Bare, the joint overspeeds on hundreds of steps; filtered, the state
    bounds hold but for a few steps where the filter's linear model meets the nonlinear muscles and the unmeasured
    patient (its soft retry), and then by less than 5 % of the speed bound.

    The interaction torque is not a state of the filter's linear model (it is the muscles' nonlinear pull), so
    the filter does not bound it; docs/exo.md says so.
    """
    from test_safety import RandomPolicy

    from controllers.safety import SafetyFilter
    from pam_envs.evaluation import rollout
    from pam_envs.evaluation.metrics import score

    env = gym.make("PAMExo-v0", duration=3.0)
    states = ("angle", "speed", "flexor_pressure", "extensor_pressure")
    bare = filtered = 0
    for seed in range(2):
        bare += sum(score(rollout(env, RandomPolicy(env.action_space, seed), seed))[f"{c}.violating_steps"] for c in states)
        metrics = score(rollout(env, SafetyFilter.from_env(env, RandomPolicy(env.action_space, seed)), seed))
        filtered += sum(metrics[f"{c}.violating_steps"] for c in states)
        assert metrics["speed.peak"] < 0.05 * 90 * DEG
        assert all(metrics[f"{c}.violating_steps"] == 0 for c in ("angle", "flexor_pressure", "extensor_pressure"))
    assert bare > 100
    assert filtered <= 0.01 * bare


def test_the_evaluators_defaults_on_the_elbow_are_what_runs_there_and_pid_is_refused_naming_the_fix():
    from controllers.registry import controllers_for

    assert controllers_for("PAMExo-v0", (), agents=False) == ["lqr", "mpc", "adaptive-mpc"]
    with pytest.raises(ValueError, match=r"pid controls one input; PAMExo-v0 has 2: use lqr or mpc there"):
        controllers_for("PAMExo-v0", ["pid"])


def test_gain_scheduling_which_models_one_muscle_is_refused_on_the_elbow_with_what_runs_there():
    from controllers.specs import ControllerSpec

    with pytest.raises(ValueError, match=r"models one muscle .*PAMNonlinear-v0.*use adaptive-mpc there"):
        ControllerSpec.parse("scheduled-mpc").check("PAMExo-v0")


@pytest.mark.parametrize("reference", ["emg", "emg-fresh"])
def test_every_emg_reference_on_the_elbow_is_the_patients_intent(reference):
    """train.py trains on "emg-fresh": its agents must learn the intent the evaluator's "emg" scores them on."""
    env = gym.make("PAMExo-v0", reference=reference)
    assert isinstance(env.unwrapped.reference, IntentReference)
    env.reset(seed=0, options={"reference": reference})
    assert np.ptp([env.step(np.zeros(2))[4]["disturbance"][0] for _ in range(200)]) > 0.1  # the EMG's torque
