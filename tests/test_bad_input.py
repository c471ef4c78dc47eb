"""Bad arguments anywhere in the public API get a TypeError or ValueError that names the argument.

An audit fed about 870 bad values (wrong types, NaN, inf, negative, wrong
shapes) to the envs' keyword arguments, reset and step, the controllers'
predict, the MPC settings, the reference generators and the EMG chain; before
these checks about 85 distinct messages came from numpy, scipy or Python
("ufunc 'isfinite' not supported", "cannot unpack non-iterable float",
"float division by zero") without naming what was wrong.
"""

import math
import re

import gymnasium as gym
import numpy as np
import pytest
import scipy.io

import pam_envs  # noqa: F401
from controllers import LQRPolicy, MPCPolicy, PIDPolicy
from controllers.mpc import MPCSettings
from pam_envs import EMGProcessing, EMGReference, load_recording
from pam_envs.references import RandomReference, Sine, Step, Steps

WRONG = ["x", [1.0, 2.0], {"a": 1}, None, math.nan, math.inf]


def refused(make, name):
    with pytest.raises((TypeError, ValueError)) as caught:
        make()
    assert name in str(caught.value), (name, str(caught.value))


ENV_NUMBERS = ["duration", "parameter_spread", "rate_weight", "violation_weight"]


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0", "PAMNonlinear-v0"])
@pytest.mark.parametrize("name", ENV_NUMBERS)
@pytest.mark.parametrize("value", [v for v in WRONG if v is not None] + [-1.0])
def test_env_numbers_of_the_wrong_type_or_range_are_named(env_id, name, value):
    refused(lambda: gym.make(env_id, **{name: value}), name)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"reference": {"a": 1}}, "reference"),
        ({"disturbance": {"a": 1}}, "disturbance"),
        ({"disturbance": True}, "disturbance"),
        ({"disturbance": "x"}, "disturbance"),
        ({"terminate_on_violation": "yes"}, "terminate_on_violation"),
        ({"measurement_noise": {"contraction": "x"}}, "measurement_noise"),
        ({"limits": {"contraction": "x"}}, "contraction"),
        ({"duration": 1e9}, "duration"),
    ],
)
def test_env_arguments_of_the_wrong_kind_are_named(kwargs, name):
    refused(lambda: gym.make("PAM-v0", **kwargs), name)


@pytest.mark.parametrize("options", ["not a dict", {"x0": "a"}, {"x0": [math.nan] * 3}, {"reference": {"a": 1}}])
def test_reset_options_are_named(options):
    env = gym.make("PAM-v0")
    name = "options" if isinstance(options, str) else next(iter(options))
    refused(lambda: env.reset(seed=0, options=options), name)


@pytest.mark.parametrize("cls", [LQRPolicy, MPCPolicy, PIDPolicy])
@pytest.mark.parametrize("observation", ["a", [[1.0, 2.0]], np.zeros((0, 5)), np.full(5, np.nan), np.zeros(6)])
def test_controllers_name_a_bad_observation(cls, observation):
    env = gym.make("PAM-v0")
    policy = cls.from_env(env)
    refused(lambda: policy.predict(observation), "observation")


@pytest.mark.parametrize(
    ("field", "value"),
    [("q", "x"), ("r", [1.0, 2.0]), ("r_delta", math.nan), ("horizon", 0), ("solver", "x"), ("backoff", -1.0)]
    + [("disturbance_bound", v) for v in (math.nan, math.inf, -1.0, True, "2", (), (1.0, math.nan), [[1.0]])],
)
def test_mpc_settings_name_the_field(field, value):
    env = gym.make("PAM-v0")
    refused(lambda: MPCPolicy.from_env(env, settings=MPCSettings(**{field: value})), field)


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_unknown_solver_settings_are_refused(solver):
    env = gym.make("PAM-v0")
    settings = MPCSettings(solver=solver, solver_settings={"bogus": 1})
    refused(lambda: MPCPolicy.from_env(env, settings=settings).predict(env.reset(seed=0)[0]), "bogus")


@pytest.mark.parametrize(
    ("make", "name"),
    [
        (lambda v: Step(level=v), "level"),
        (lambda v: Step(initial=v), "initial"),
        (lambda v: Step(time=v), "time"),
        (lambda v: Steps(levels=v), "levels"),
        (lambda v: Steps(interval=v), "interval"),
        (lambda v: Steps(start_time=v), "start_time"),
        (lambda v: Steps(n_levels=v), "n_levels"),
        (lambda v: Steps(phase=v), "phase"),
        (lambda v: Steps(jitter=v), "jitter"),
        (lambda v: Sine(frequency=v), "frequency"),
        (lambda v: Sine(amplitude=v), "amplitude"),
        (lambda v: Sine(offset=v), "offset"),
        (lambda v: Sine(phase=v), "phase"),
        (lambda v: RandomReference(bandwidth=v), "bandwidth"),
        (lambda v: RandomReference(max_rate=v), "max_rate"),
        (lambda v: RandomReference(fill=v), "fill"),
        (lambda v: EMGProcessing(band=v), "band"),
        (lambda v: EMGProcessing(band_order=v), "band_order"),
        (lambda v: EMGProcessing(notch=v), "notch"),
        (lambda v: EMGProcessing(notch_quality=v), "notch_quality"),
        (lambda v: EMGProcessing(envelope_cutoff=v), "envelope_cutoff"),
        (lambda v: EMGProcessing(delay=v), "delay"),
        (lambda v: EMGProcessing(mvc=v), "mvc"),
        (lambda v: EMGReference(warmup=v), "warmup"),
    ],
)
@pytest.mark.parametrize("value", ["x", {"a": 1}, math.nan])
def test_reference_and_emg_settings_name_the_field(make, name, value):
    refused(lambda: make(value), name)


@pytest.mark.parametrize(
    ("make", "name"), [(lambda: Step(level=[1, 2, 3]), "level"), (lambda: EMGProcessing(mvc=(1, 2, 3)), "mvc")]
)
def test_a_value_per_channel_of_the_wrong_count_is_named(make, name):
    generator = make()
    reference = EMGReference(processing=generator) if isinstance(generator, EMGProcessing) else generator
    refused(lambda: gym.make("PAM-v0", reference=reference).reset(seed=0), name)


HUGE = [10**400, -(10**400)]
"""Integers past float's (and C long's) range: each must be named, not raise OverflowError from numpy or Python."""


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0", "PAMNonlinear-v0"])
@pytest.mark.parametrize(
    "name", ["reference_preview", "duration", "parameter_spread", "rate_weight", "violation_weight", "disturbance", "reference"]
)
@pytest.mark.parametrize("value", HUGE)
def test_a_huge_integer_in_an_env_argument_is_named(env_id, name, value):
    refused(lambda: gym.make(env_id, **{name: value}).reset(seed=0), name)


@pytest.mark.parametrize(
    ("env_id", "kwargs", "message"),
    [
        # The bound each crosses, in the message.
        ("DCMotor-v0", {"reference_preview": 100_000}, r"`reference_preview` must be at most the episode's 2000 steps"),
        ("PAM-v0", {"duration": 0.025}, r"`duration` 0.025 s is 2.5 steps of 0.01 s; .* give 0.02 or 0.03 s"),
        ("PAM-v0", {"disturbance": 1e300}, r"`disturbance` reaches 1e\+300, beyond \[-1050, 1050\]"),
        ("DCMotor-v0", {"disturbance": [0.0, -1e12]}, r"`disturbance` reaches -1e\+12, beyond \[-4200, 4200\]"),
        ("DCMotor-v0", {"limits": {"voltage": (-1e40, 1e40)}}, r"bounds for 'current' .* lie beyond float32's range"),
        ("PAM-v0", {"params": "damping 1e-9"}, r"too lightly damped for its observation to be bounded"),
    ],
)
def test_a_numeric_edge_case_is_refused_at_construction_with_the_bound(env_id, kwargs, message):
    if kwargs.get("params") == "damping 1e-9":
        from pam_envs import PAMParams

        kwargs = {"params": PAMParams(damping=1e-9)}
    with pytest.raises(ValueError, match=message):
        gym.make(env_id, **kwargs)


def test_disturbances_within_the_headroom_still_run_with_finite_rewards():
    # The stress scenario pushes 1.75 ranges beyond the middle: far inside the headroom.
    env = gym.make("PAM-v0", disturbance=500.0, duration=0.5)  # ten times the random range's 50 N
    env.reset(seed=0)
    for _ in range(50):
        _, reward, *_ = env.step(np.ones(1, dtype=np.float32))
        assert math.isfinite(reward)


def test_a_generator_whose_disturbance_is_beyond_the_headroom_is_refused_at_reset():
    env = gym.make("DCMotor-v0", disturbance=Step(level=1e30))
    with pytest.raises(ValueError, match=r"disturbance generator Step\(.*\) reaches 1e\+30"):
        env.reset(seed=0)


def test_a_refused_first_reset_says_what_gymnasiums_checker_does_and_the_workaround_works():
    env = gym.make("PAM-v0")
    with pytest.raises(TypeError, match=r"first reset: .* every step of this env now fails; .*disable_env_checker=True"):
        env.reset(seed=0, options={"x0": "a"})
    with pytest.raises(ValueError, match=r"option `x0` must be a finite array") as later:
        env.reset(seed=0, options={"x0": [math.nan] * 3})
    assert "first reset" not in str(later.value)  # only the first reset is the checker's
    usable = gym.make("PAM-v0", disable_env_checker=True)
    with pytest.raises(TypeError):
        usable.reset(seed=0, options={"x0": "a"})
    usable.reset(seed=0)
    for _ in range(3):
        usable.step(usable.action_space.sample())


def write_npy(path, emg):
    np.save(path, emg)
    return path


@pytest.mark.parametrize(
    ("build", "kwargs", "message"),
    [
        ("garbled", {}, r"cannot read the EMG recording .*garbled.mat \(zlib.error: .*\); is it a complete MATLAB .mat file"),
        ("inf rate", {}, r"infrate.mat's 'frequency' is inf, not a sampling rate \[Hz\]; give the right one with `rate=`"),
        ("one column", {"rate": 2000.0, "channels": [3]}, r"has 1 channel\(s\), numbered 0-0; channel\(s\) \[3\] do not exist"),
        (
            "one column",
            {"rate": 2000.0, "channels": [0.5]},
            r"channels of one.npy must be column numbers \(integers\), got \[0.5\]",
        ),
        ("one column", {"rate": 2000.0, "channels": [True]}, r"must be column numbers \(integers\), got \[True\]"),
    ],
)
def test_a_bad_recording_is_named_before_any_episode(tmp_path, build, kwargs, message):
    from pam_envs.recordings import SAMPLE_RECORDING

    sample = load_recording(SAMPLE_RECORDING)
    if build == "garbled":
        data = bytearray(SAMPLE_RECORDING.read_bytes())
        for i in range(400, 2000, 7):
            data[i] ^= 0x55
        path = tmp_path / "garbled.mat"
        path.write_bytes(bytes(data))
    elif build == "inf rate":
        path = tmp_path / "infrate.mat"
        scipy.io.savemat(path, {"emg": sample.emg, "frequency": np.inf})
    else:
        path = write_npy(tmp_path / "one.npy", sample.emg[:, 0])
    with pytest.raises(ValueError, match=message):
        load_recording(path, **kwargs)


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--emg-file", "{dir}/two.npy"], r"the sampling rate of two.npy is unknown: give it with --emg-rate HZ"),
        (
            ["--emg-file", "{dir}/four.npy", "--emg-rate", "2000"],
            r"has 4 channels; .*choose them with --emg-channel K or --emg-channel AGONIST ANTAGONIST",
        ),
        (
            ["--emg-file", "{dir}/two.npy", "--emg-rate", "2000", "--emg-channel", "5"],
            r"channel\(s\) \[5\] do not exist: give --emg-channel K",
        ),
        (["--emg-file", "{dir}/garbled.mat"], r"--emg-file .*garbled.mat: cannot read the EMG recording"),
        (
            ["--emg-file", "{dir}/infrate.mat"],
            r"infrate.mat's 'frequency' is inf, not a sampling rate \[Hz\]; give the right one with --emg-rate HZ",
        ),
        (
            ["--emg-file", "{dir}/one.npy", "--emg-rate", "2000", "--emg-channel", "3"],
            r"one.npy has 1 channel\(s\), numbered 0-0",
        ),
        (["--emg-file", "{dir}/two.npy", "--emg-rate", "inf"], r"--emg-rate must be a positive sampling rate \[Hz\], got inf"),
        (["--preview", "100000"], r"PAM-v0, scenario emg-file: `reference_preview` must be at most the episode's 1000 steps"),
    ],
)
def test_the_evaluator_refuses_a_bad_recording_in_its_own_flags_before_the_run(tmp_path, capsys, arguments, message):
    import evaluate
    from pam_envs.recordings import SAMPLE_RECORDING

    sample = load_recording(SAMPLE_RECORDING)
    write_npy(tmp_path / "two.npy", sample.emg)
    write_npy(tmp_path / "four.npy", np.hstack([sample.emg, sample.emg[::-1]]))
    write_npy(tmp_path / "one.npy", sample.emg[:, 0])
    scipy.io.savemat(tmp_path / "infrate.mat", {"emg": sample.emg, "frequency": np.inf})
    data = bytearray(SAMPLE_RECORDING.read_bytes())
    for i in range(400, 2000, 7):
        data[i] ^= 0x55
    (tmp_path / "garbled.mat").write_bytes(bytes(data))
    given = [a.replace("{dir}", str(tmp_path)) for a in arguments]
    command = ["--envs", "PAM-v0", "--scenarios", "emg-file", "--controllers", "lqr", "--seeds", "1", "--no-agents", "--no-plots"]
    assert evaluate.main([*command, *given, "--output", str(tmp_path / "results")]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert "`rate" not in err and "channels=" not in err  # the Python arguments' names are not this command's
    assert not (tmp_path / "results").exists()


def test_the_evaluator_says_which_channel_of_a_file_drives_a_one_muscle_env_and_records_it(tmp_path, capsys):
    import json

    import evaluate
    from pam_envs.recordings import SAMPLE_RECORDING

    path = write_npy(tmp_path / "two.npy", load_recording(SAMPLE_RECORDING).emg)
    command = ["--scenarios", "emg-file", "--controllers", "lqr", "--seeds", "1", "--no-agents", "--no-plots"]
    arguments = [*command, "--emg-file", str(path), "--emg-rate", "2000", "--output", str(tmp_path)]
    assert evaluate.main(["--envs", "PAM-v0", "DCMotor-v0", *arguments, "--run", "both"]) == 0
    err = capsys.readouterr().err
    assert "PAM-v0 drives one muscle (a one-sided range): emg-file uses channel 0 of two.npy alone; --emg-channel K" in err
    used = json.loads((tmp_path / "both" / "summary.json").read_text())["recording"]["channels_used"]
    assert used == {"PAM-v0": ["channel 0"], "DCMotor-v0": ["channel 0 (agonist)", "channel 1 (antagonist)"]}
    assert evaluate.main(["--envs", "PAM-v0", *arguments, "--emg-channel", "1", "--run", "second"]) == 0
    assert "note" not in capsys.readouterr().err
    used = json.loads((tmp_path / "second" / "summary.json").read_text())["recording"]["channels_used"]
    assert used == {"PAM-v0": ["channel 1"]}


def test_the_emg_figure_names_the_files_channel_not_its_position(tmp_path):
    from pam_envs.evaluation.plots import plot_emg_chain
    from pam_envs.recordings import SAMPLE_RECORDING

    path = write_npy(tmp_path / "two.npy", load_recording(SAMPLE_RECORDING).emg)
    generator = EMGReference.from_file(path, rate=2000.0, channels=[1])
    env = gym.make("PAM-v0", reference=generator)
    _, info = env.reset(seed=0)
    core = env.unwrapped
    chain = generator.chain(core.reference_spec(info["output"]), np.random.default_rng(core.stream_seeds["reference"]))
    assert chain.channels == ("channel 1",) and "two.npy, channel 1," in chain.source
    labels = [t.get_text() for t in plot_emg_chain(chain, "m").axes[2].get_legend().get_texts()]
    assert labels == ["normalized envelope, channel 1"], labels
