import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import interruptible

import evaluate
from controllers.agents import shipped_agents
from controllers.registry import display_name
from pam_envs.evaluation import sweep

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--envs", "PAM-v0", "--scenarios", "step", "emg", "--controllers", "lqr", "mpc", "--seeds", "2", "--no-agents"]


def read_csv(path):
    with open(path) as stream:
        return list(csv.DictReader(stream))


def test_main_on_a_tiny_configuration_writes_files_that_parse(tmp_path, capsys):
    code = evaluate.main([*TINY, "--output", str(tmp_path), "--run", "tiny"])
    assert code == 0
    folder = tmp_path / "tiny"
    rows = read_csv(folder / "episodes.csv")
    assert len(rows) == 1 * 2 * 2 * 2
    assert {r["controller"] for r in rows} == {"lqr", "mpc"} and {r["seed"] for r in rows} == {"0", "1"}
    step_rows = [r for r in rows if r["scenario"] == "step"]
    assert all(np.isfinite(float(r["rise_time"])) for r in step_rows)
    summary = read_csv(folder / "summary.csv")
    assert any(r["metric"] == "nrmse_pct" for r in summary)
    meta = json.loads((folder / "summary.json").read_text())
    assert meta["arguments"]["seeds"] == 2 and "numpy" in meta["versions"] and meta["summary"]
    for name in (
        "tracking_PAM-v0_step.png",
        "tracking_PAM-v0_emg.png",
        "violations.png",
        "predict_time.png",
        "emg_chain_PAM-v0_emg.png",
    ):
        assert (folder / name).stat().st_size > 1000, name
    assert sorted(p.name for p in folder.iterdir() if p.name.startswith(".")) == [], "no temporary files left"
    assert not (folder / "episodes.partial.jsonl").exists()
    assert "NRMSE" in capsys.readouterr().out


def refuse(constant):
    raise ValueError(f"non-standard JSON token {constant}")


def test_result_files_are_strict_json_and_readable_by_others(tmp_path):
    # Step episodes of an env whose output never settles give NaN metrics (rise time, ...): null in the JSON.
    assert evaluate.main([*TINY, "--output", str(tmp_path), "--run", "strict", "--no-plots"]) == 0
    folder = tmp_path / "strict"
    text = (folder / "summary.json").read_text()
    json.loads(text, parse_constant=refuse)  # Python's json accepts NaN; strict parsers do not
    mask = os.umask(0)
    os.umask(mask)
    for name in ("episodes.csv", "summary.csv", "summary.json", "constraints.md"):
        assert (folder / name).stat().st_mode & 0o777 == 0o666 & ~mask, name


def test_json_text_writes_null_for_nan_and_plain_numbers_for_numpy():
    from pam_envs.evaluation.runs import json_text

    text = json_text(
        {"a": float("nan"), "b": [np.float64(np.inf), np.int64(3)], "c": np.array([1.5, np.nan]), "d": np.bool_(True)}
    )
    assert json.loads(text, parse_constant=refuse) == {"a": None, "b": [None, 3], "c": [1.5, None], "d": True}


def test_the_sweep_subcommand_and_plain_options_are_the_same_program():
    assert evaluate.parse_args(TINY) == evaluate.parse_args(["sweep", *TINY])
    assert evaluate.parse_args([]) == evaluate.EvaluateArgs(), "plain `python evaluate.py` runs the default sweep"
    assert isinstance(evaluate.parse_args(["mismatch", *TINY]), evaluate.MismatchArgs)
    assert isinstance(evaluate.parse_args(["reproduce-report"]), evaluate.ReportArgs)


def test_workers_give_the_same_rows(tmp_path):
    assert evaluate.main([*TINY, "--no-plots", "--output", str(tmp_path), "--run", "one"]) == 0
    assert evaluate.main([*TINY, "--no-plots", "--workers", "2", "--output", str(tmp_path), "--run", "two"]) == 0

    def rows(run):
        return [{k: v for k, v in r.items() if not k.startswith("predict")} for r in read_csv(tmp_path / run / "episodes.csv")]

    assert rows("one") == rows("two")


@pytest.mark.parametrize(
    "arguments, message",
    [
        (
            ["--controllers", "lqr", "nmpc"],
            r"unknown controller 'nmpc'; valid are \['lqr', 'mpc', 'pid', 'mpc-of', .*'koopman-mpc-of'\] or sb3:PATH",
        ),
        (
            ["--controllers", "mpc-of:wind"],
            r"unknown disturbance model 'wind' in mpc-of:wind; valid models are \['output', 'input', 'load'\]",
        ),
        (
            ["--envs", "Pendulum-v1"],
            r"unknown env 'Pendulum-v1'; valid envs are \['DCMotor-v0', 'PAM-v0', 'PAMExo-v0', 'PAMNonlinear-v0'\]",
        ),
        (["--envs", "PAM-v0", "--controllers", "adaptive-mpc"], r"adaptive-mpc re-linearizes a nonlinear model; PAM-v0 has none"),
        (
            ["--envs", "DCMotor-v0", "--controllers", "koopman-mpc"],
            r"koopman-mpc needs a Koopman model of DCMotor-v0 at .*models/DCMotor-v0/koopman.npz; fit one with `python fit_koopman.py --env DCMotor-v0",
        ),
        (["--controllers", "sb3:missing/model.zip"], r"agent file missing/model.zip does not exist"),
        (
            ["--scenarios", "ramp"],
            r"unknown scenario 'ramp'; valid scenarios are \['step', 'steps', 'sine', 'random', 'emg', 'emg-fresh', 'emg-file', 'joint-file', 'stress'\]",
        ),
        (["--seeds", "0"], r"--seeds must be >= 1, got 0"),
        (["--workers", "0"], r"--workers must be >= 1, got 0"),
        (["--preview", "0"], r"--preview must be >= 1, got 0"),
        (
            ["--emg-rate", "-5", "--emg-file", "x.npy", "--scenarios", "emg-file"],
            r"--emg-rate must be a positive sampling rate \[Hz\], got -5.0",
        ),
        (["--first-seed", "-1"], r"--first-seed must be >= 0 \(Gymnasium's seeds are\), got -1"),
        (["--noise", "-0.1"], r"--noise must be a finite fraction >= 0 of each bounded state's span, got -0.1"),
        (["--noise", "nan"], r"--noise must be a finite fraction >= 0 of each bounded state's span, got nan"),
        (["--noise", "inf"], r"--noise must be a finite fraction >= 0 .*got inf"),
        (["--mismatch", "1.5"], r"--mismatch must be in \[0, 1\) \(a relative parameter spread\), got 1.5"),
        (["--duration", "-1"], r"--duration must be a positive number of seconds, got -1.0"),
        (
            ["--duration", "1e9"],
            r"DCMotor-v0, scenario step: `duration` 1000000000.0 s is 1e\+12 steps of 0.001 s, more than 10,000,000",
        ),
        (
            ["--envs", "PAM-v0", "--duration", "0.001"],
            r"PAM-v0, scenario step: `duration` must be at least one sample time \(0.01 s\), got 0.001",
        ),
        (["--disturbance", "bogus"], r"DCMotor-v0, scenario step: unknown disturbance 'bogus'; valid names are"),
    ],
)
def test_bad_requests_exit_with_code_2_and_write_nothing(tmp_path, capsys, arguments, message):
    assert evaluate.main([*arguments, "--output", str(tmp_path / "out")]) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


def test_an_unwritable_output_folder_exits_with_code_2(tmp_path, capsys):
    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the folder should be")
    assert evaluate.main([*TINY, "--output", str(blocked)]) == 2
    assert "cannot write results to" in capsys.readouterr().err


def test_a_failed_sweep_leaves_no_half_written_results(tmp_path, monkeypatch):
    calls = {"n": 0}
    original = sweep.run_episode

    def failing(job, make_policy):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("simulated crash")
        return original(job, make_policy)

    monkeypatch.setattr(sweep, "run_episode", failing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        evaluate.main([*TINY, "--no-plots", "--output", str(tmp_path), "--run", "crash"])
    files = sorted(os.listdir(tmp_path / "crash"))
    assert files == ["episodes.partial.jsonl", "run.json"], files
    lines = (tmp_path / "crash" / "episodes.partial.jsonl").read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[0])["controller"] == "lqr", "finished episodes are kept"
    monkeypatch.setattr(sweep, "run_episode", original)
    assert evaluate.main(["resume", str(tmp_path / "crash")]) == 0, "a crashed run resumes too"
    assert len(read_csv(tmp_path / "crash" / "episodes.csv")) == 8


def test_reproduce_report_writes_claims_and_figures(tmp_path):
    assert evaluate.main(["reproduce-report", "--output", str(tmp_path), "--run", "report"]) == 0
    claims = {(r["experiment"], r["claim"]): r for r in read_csv(tmp_path / "report" / "claims.csv")}
    assert {e for e, _ in claims} == {"S1", "S2", "S3", "S4", "S5", "S6", "S5*", "S6*"}
    holding = {e for (e, _), r in claims.items() if r["holds"] == "holds"}
    assert {"S1", "S2", "S3", "S4", "S5*", "S6*"} <= holding, claims
    assert len(list((tmp_path / "report").glob("fig*.png"))) == 6


def test_env_options_reach_every_controller(tmp_path):
    arguments = [*TINY, "--no-plots", "--mismatch", "0.1", "--noise", "0.001", "--disturbance", "random", "--preview", "3"]
    assert evaluate.main([*arguments, "--output", str(tmp_path), "--run", "options"]) == 0
    meta = json.loads((tmp_path / "options" / "summary.json").read_text())
    assert meta["arguments"]["preview"] == 3 and meta["arguments"]["disturbance"] == "random"
    assert {r["preview"] for r in read_csv(tmp_path / "options" / "episodes.csv")} == {"3"}
    options = sweep.env_options("PAM-v0", preview=3, mismatch=0.1, noise=0.001, disturbance="random")
    assert options["parameter_spread"] == 0.1 and options["reference_preview"] == 3 and options["disturbance"] == "random"
    assert options["measurement_noise"] == pytest.approx({"contraction": 6e-5, "pressure": 6e-3})
    assert sweep.env_options("DCMotor-v0", disturbance="50")["disturbance"] == 50.0, "a number is a constant load"


def test_an_sb3_model_is_scored_like_any_controller(tmp_path):
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", gym.make("PAM-v0"), n_steps=64, batch_size=32, seed=0, device="cpu")
    path = tmp_path / "ppo.zip"
    model.save(path)
    arguments = [
        "--envs",
        "PAM-v0",
        "--scenarios",
        "emg",
        "--controllers",
        "lqr",
        f"sb3:{path}",
        "--seeds",
        "1",
        "--no-plots",
        "--no-agents",
    ]
    assert evaluate.main([*arguments, "--output", str(tmp_path), "--run", "sb3"]) == 0
    rows = read_csv(tmp_path / "sb3" / "episodes.csv")
    assert [r["controller"] for r in rows] == ["lqr", f"sb3:{path}"]
    assert float(rows[1]["nrmse_pct"]) > float(rows[0]["nrmse_pct"]), "an untrained agent tracks worse than LQR"


@pytest.mark.parametrize("env_id", ["PAM-v0", "DCMotor-v0", "PAMNonlinear-v0"])
def test_the_default_run_adds_and_scores_the_shipped_agents(tmp_path, env_id):
    shipped = {display_name(s) for s in shipped_agents(env_id, evaluate.ROOT)}
    assert "sb3:sac" in shipped
    arguments = ["--envs", env_id, "--scenarios", "emg", "--controllers", "mpc", "--seeds", "1", "--no-plots"]
    assert evaluate.main([*arguments, "--output", str(tmp_path), "--run", "shipped"]) == 0
    rows = {display_name(r["controller"]): float(r["nrmse_pct"]) for r in read_csv(tmp_path / "shipped" / "episodes.csv")}
    assert set(rows) == {"mpc"} | shipped
    # The shipped agents track: within 10x of MPC's error on this episode (SAC measured 1.2x on the PAM, 3.5x on the motor).
    assert all(rows[name] < 10 * rows["mpc"] for name in shipped), rows


def test_mismatch_sweep_writes_a_grid_and_heat_maps(tmp_path):
    arguments = [
        "mismatch",
        "--envs",
        "PAM-v0",
        "--scenarios",
        "emg",
        "--controllers",
        "mpc",
        "mpc-of",
        "--seeds",
        "1",
        "--no-agents",
    ]
    assert evaluate.main([*arguments, "--output", str(tmp_path), "--run", "sweep"]) == 0
    rows = read_csv(tmp_path / "sweep" / "sweep.csv")
    assert len(rows) == 4 * 5 * 2
    assert {r["axis"] for r in rows} == {"mass", "stiffness", "time_constant", "load"}
    nominal = [r for r in rows if float(r["level"]) == 0.0 and r["controller"] == "mpc"]
    assert len({r["nrmse_pct"] for r in nominal}) == 1, "every zero-perturbation cell is the nominal plant"
    assert (tmp_path / "sweep" / "sweep_PAM-v0.png").stat().st_size > 1000
    assert not (tmp_path / "sweep" / "episodes.partial.jsonl").exists()


def test_the_nonlinear_env_gets_adaptive_scheduled_and_koopman_mpc_by_default(tmp_path):
    arguments = ["--envs", "PAMNonlinear-v0", "--scenarios", "emg", "--seeds", "1", "--no-agents", "--no-plots"]
    assert evaluate.main([*arguments, "--output", str(tmp_path), "--run", "nonlinear"]) == 0
    rows = {r["controller"]: r for r in read_csv(tmp_path / "nonlinear" / "episodes.csv")}
    assert set(rows) == {"lqr", "mpc", "pid", "adaptive-mpc", "scheduled-mpc", "koopman-mpc"}
    for name in ("adaptive-mpc", "scheduled-mpc", "koopman-mpc"):
        assert float(rows[name]["nrmse_pct"]) < float(rows["mpc"]["nrmse_pct"]), name


def test_every_mismatch_axis_is_a_physical_parameter_of_its_env():
    for env_id, axes in sweep.MISMATCH_AXES.items():
        params = gym.make(env_id).unwrapped.params
        for axis in axes:
            assert axis == "load" or axis in params.uncertain_fields, (env_id, axis)
            options = sweep.mismatch_options(env_id, axis, 0.15, {})
            if axis != "load":
                assert getattr(options["simulated_params"], axis) == pytest.approx(1.15 * getattr(params, axis))


def test_a_run_folder_is_claimed_by_one_run_at_a_time(tmp_path, capsys, monkeypatch):
    taken = tmp_path / "mine"
    taken.mkdir()
    evaluate.runs.claim_folder(taken)  # another evaluate.py is writing here (its lock on .claim)
    assert evaluate.main([*TINY, "--no-plots", "--output", str(tmp_path), "--run", "mine"]) == 2
    assert f"another evaluate.py run (PID {os.getpid()}) is writing" in capsys.readouterr().err
    assert sorted(p.name for p in taken.iterdir()) == [".claim"]
    evaluate.runs.release_folder(taken)
    # A killed run's claim (its file, no lock) holds nothing back.
    (taken / ".claim").write_text("12345\n")
    assert evaluate.main([*TINY, "--no-plots", "--output", str(tmp_path), "--run", "mine"]) == 0
    assert not (taken / ".claim").exists()
    # An interrupted run's kept episodes are not truncated by a rerun of the same name.
    kept = tmp_path / "cut"
    kept.mkdir()
    (kept / "episodes.partial.jsonl").write_text('{"env": "PAM-v0"}\n')
    assert evaluate.main([*TINY, "--no-plots", "--output", str(tmp_path), "--run", "cut"]) == 2
    assert "holds the finished episodes of an interrupted run" in capsys.readouterr().err
    assert (kept / "episodes.partial.jsonl").read_text() == '{"env": "PAM-v0"}\n'
    # Two runs started in the same second get a folder each.
    monkeypatch.setattr(evaluate.runs.time, "strftime", lambda _: "20260101-000000")
    assert evaluate.main([*TINY, "--no-plots", "--output", str(tmp_path / "stamped")]) == 0
    assert evaluate.main([*TINY, "--no-plots", "--output", str(tmp_path / "stamped")]) == 0
    folders = sorted(p.name for p in (tmp_path / "stamped").iterdir())
    assert folders == ["20260101-000000", "20260101-000000-2"]
    assert all(not (tmp_path / "stamped" / f / ".claim").exists() for f in folders)


USER_POLICY = '''
import numpy as np


class HalfOpen:
    """A user's policy: always the middle of the action range."""

    @classmethod
    def from_env(cls, env):
        return cls(env.action_space.shape)

    def __init__(self, shape):
        self.shape = shape

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        batch = np.asarray(observation).shape[:-1]
        return np.zeros(batch + self.shape, dtype=np.float32), state


class NoPredict:
    def __init__(self, env):
        pass
'''


def test_no_progress_draws_no_bar(tmp_path, capsys):
    arguments = ["--envs", "PAM-v0", "--scenarios", "step", "--controllers", "lqr", "--seeds", "1", "--duration", "0.2",
                 "--no-agents", "--no-plots", "--output", str(tmp_path)]  # fmt: skip
    assert evaluate.main([*arguments, "--run", "bar"]) == 0
    assert "episodes:" in capsys.readouterr().err
    assert evaluate.main([*arguments, "--run", "quiet", "--no-progress"]) == 0
    assert "episodes:" not in capsys.readouterr().err
    quiet, bar = (without_timing(read_csv(tmp_path / run / "episodes.csv")) for run in ("quiet", "bar"))
    assert quiet == bar and len(quiet) == 1


def test_a_users_policy_class_is_scored_beside_the_controllers(tmp_path, capsys):
    path = tmp_path / "my_policy.py"
    path.write_text(USER_POLICY)
    spec = f"{path}:HalfOpen"
    arguments = [
        "--envs",
        "PAM-v0",
        "--scenarios",
        "step",
        "--seeds",
        "2",
        "--no-agents",
        "--no-plots",
        "--output",
        str(tmp_path),
    ]
    assert evaluate.main([*arguments, "--controllers", "lqr", spec, "--workers", "2", "--run", "user"]) == 0
    rows = read_csv(tmp_path / "user" / "episodes.csv")
    assert sorted({r["controller"] for r in rows}) == sorted(["lqr", spec]) and len(rows) == 4
    # The files keep the spec as given; the console table names the class by its file, and its columns line up.
    table = [line for line in capsys.readouterr().out.splitlines() if line.startswith(("env ", "PAM-v0"))]
    assert len(table) == 3 and any("my_policy.py:HalfOpen" in line for line in table)
    assert str(tmp_path) not in "\n".join(table) and len({len(line) for line in table}) == 1
    assert evaluate.main([*arguments, "--controllers", f"{path}:Missing", "--run", "bad"]) == 2
    assert re.search(
        r"my_policy.py:Missing: .*my_policy.py has no 'Missing'; its classes are \['HalfOpen', 'NoPredict'\]",
        capsys.readouterr().err,
    )
    assert evaluate.main([*arguments, "--controllers", f"{path}:NoPredict", "--run", "bad"]) == 2
    assert "NoPredict built a NoPredict without SB3's predict" in capsys.readouterr().err
    assert evaluate.main([*arguments, "--controllers", "no_such_module:Policy", "--run", "bad"]) == 2
    assert "no_such_module:Policy: cannot import no_such_module (ModuleNotFoundError" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


TIMING = ("predict_mean", "predict_p99", "predict_max", "predict_over_dt_fraction")


def without_timing(rows):
    return [{k: v for k, v in row.items() if k not in TIMING} for row in rows]


def interrupt_after(monkeypatch, episodes):
    """Make the in-process sweep raise KeyboardInterrupt (as Ctrl-C does) once `episodes` episodes have run."""
    real, count = sweep.run_episode, [0]

    def counted(job, make_policy):
        if count[0] == episodes:
            raise KeyboardInterrupt
        count[0] += 1
        return real(job, make_policy)

    monkeypatch.setattr(sweep, "run_episode", counted)


@pytest.mark.parametrize(
    ("command", "table", "interrupt_at"),
    [
        ([], "episodes.csv", 3),
        (["mismatch", "--envs", "DCMotor-v0", "--scenarios", "step", "--controllers", "lqr", "--seeds", "1"], "sweep.csv", 7),
    ],
)
def test_resume_finishes_an_interrupted_run_with_the_rows_of_an_uninterrupted_one(
    tmp_path, monkeypatch, capsys, command, table, interrupt_at
):
    arguments = command or [*TINY, "--duration", "1"]
    if command:
        arguments = [*arguments, "--duration", "0.5", "--no-agents"]
    assert evaluate.main([*arguments, "--output", str(tmp_path), "--run", "whole"]) == 0
    with monkeypatch.context() as patch:
        interrupt_after(patch, interrupt_at)
        assert evaluate.main([*arguments, "--output", str(tmp_path), "--run", "cut"]) == 130
    cut = tmp_path / "cut"
    assert f"python evaluate.py resume {cut}" in capsys.readouterr().err
    kept = (cut / "episodes.partial.jsonl").read_text().splitlines()
    assert len(kept) == interrupt_at and not (cut / table).exists() and not (cut / ".claim").exists()
    # A rerun of the name is refused (it would lose the kept episodes); resume with the sweep's options too.
    assert evaluate.main([*arguments, "--output", str(tmp_path), "--run", "cut"]) == 2
    with pytest.raises(SystemExit) as refused:
        evaluate.main(["resume", str(cut), "--seeds", "9"])  # resume reruns the run's own arguments
    assert refused.value.code == 2 and "--seeds" in capsys.readouterr().err
    # The resumed run runs only the missing episodes (the trace seed's again, for the figures, without a new row).
    ran = []
    real = sweep.run_episode
    monkeypatch.setattr(sweep, "run_episode", lambda job, factory: ran.append(job) or real(job, factory))
    assert evaluate.main(["resume", "cut", "--output", str(tmp_path)]) == 0
    whole = read_csv(tmp_path / "whole" / table)
    assert without_timing(read_csv(cut / table)) == without_timing(whole)
    new = len(whole) - interrupt_at
    assert new <= len(ran) <= new + interrupt_at and not (cut / "episodes.partial.jsonl").exists()
    assert json.loads((cut / "summary.json").read_text())["arguments"]["seeds"] == (1 if command else 2)
    # A finished run has nothing to resume.
    assert evaluate.main(["resume", str(cut)]) == 2
    assert "nothing to resume" in capsys.readouterr().err


def test_a_cut_last_line_of_the_partial_log_is_run_again(tmp_path):
    path = tmp_path / "episodes.partial.jsonl"
    path.write_text('{"env": "PAM-v0", "seed": 0, "rise_time": null}\n{"env": "PAM-v0", "se')
    rows = evaluate.runs.read_partial(path)
    assert len(rows) == 1 and np.isnan(rows[0]["rise_time"])
    with evaluate.runs.PartialLog(path, append=True) as log:
        log.write({"env": "PAM-v0", "seed": 1})
    assert [r["seed"] for r in evaluate.runs.read_partial(path)] == [0, 1]
    path.write_text('not json\n{"env": "PAM-v0"}\n')
    with pytest.raises(ValueError, match=r"line 1, is not a JSON row"):
        evaluate.runs.read_partial(path)


SLOW_POLICY = '''
from controllers import MPCPolicy
from controllers.mpc import MPCSettings


class SlowOSQP(MPCPolicy):
    """MPC whose every step is a long OSQP solve: most of the run is spent inside OSQP's C code."""

    @classmethod
    def from_env(cls, env, **options):
        return super().from_env(env, settings=MPCSettings(horizon=300, control_horizon=300, solver="osqp"))
'''


def slow_arguments(folder, workers):
    """A sweep whose OSQP episodes take long enough to be interrupted mid-solve (its policy file written into ``folder``)."""
    (folder / "slow.py").write_text(SLOW_POLICY)
    arguments = ["--envs", "PAM-v0", "--scenarios", "step", "sine", "--seeds", "3", "--duration", "0.6", "--no-agents"]
    return [*arguments, "--controllers", "lqr", f"{folder / 'slow.py'}:SlowOSQP", "--workers", str(workers), "--no-plots"]


@pytest.fixture(scope="module")
def uninterrupted_slow_run(tmp_path_factory):
    """The rows of the slow sweep run whole, once for both worker counts (its rows do not depend on them)."""
    folder = tmp_path_factory.mktemp("whole")
    assert evaluate.main([*slow_arguments(folder, 1), "--output", str(folder), "--run", "whole"]) == 0
    return slow_rows(folder, "whole")


def slow_rows(folder, run):
    """A slow sweep's rows without their timing, its policy file's folder left out of the controller's spec."""
    rows = read_csv(folder / run / "episodes.csv")
    return without_timing([{**row, "controller": row["controller"].replace(str(folder), "FOLDER")} for row in rows])


@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_stops_a_run_within_a_second_and_resume_finishes_it(tmp_path, workers, uninterrupted_slow_run):
    arguments = slow_arguments(tmp_path, workers)
    script = [sys.executable, str(ROOT / "evaluate.py"), *arguments, "--output", str(tmp_path), "--run", "cut"]
    partial = tmp_path / "cut" / "episodes.partial.jsonl"
    process = interruptible(script)
    deadline = time.monotonic() + 120
    while not (partial.exists() and partial.read_text().count("\n") >= 2) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert process.poll() is None, process.communicate()
    time.sleep(0.3)  # well inside the next episodes' OSQP solves
    sent = time.monotonic()
    os.killpg(process.pid, signal.SIGINT)
    _, err = process.communicate(timeout=30)
    elapsed = time.monotonic() - sent
    assert process.returncode == 130, err
    assert elapsed < 1.0, f"took {elapsed:.2f} s to stop"
    assert "Traceback" not in err and "python evaluate.py resume" in err
    kept = [json.loads(line) for line in partial.read_text().splitlines()]
    assert 2 <= len(kept) < 12 and all(row["fallback_fraction"] == 0 for row in kept)
    if workers == 2:
        assert subprocess.run(["pgrep", "-g", str(process.pid)], capture_output=True).stdout == b"", "workers left behind"
    assert evaluate.main(["resume", str(tmp_path / "cut"), "--workers", str(workers)]) == 0
    assert slow_rows(tmp_path, "cut") == uninterrupted_slow_run and len(uninterrupted_slow_run) == 12


@pytest.fixture(scope="module")
def recording_file(tmp_path_factory):
    """60 s of four-channel EMG at 1 kHz in a .npy (which holds no rate), only channel 2 active."""
    from pam_envs.emg import simulate_activation, simulate_emg

    rng = np.random.default_rng(3)
    emg = 0.01 * rng.standard_normal((60_000, 4))
    emg[:, 2] = simulate_emg(simulate_activation(60.0, 1000.0, rng), 1000.0, rng)
    path = tmp_path_factory.mktemp("emg") / "patient.npy"
    np.save(path, emg)
    return path, emg


def test_a_users_recording_drives_the_emg_file_scenario(tmp_path, capsys, recording_file):
    path, emg = recording_file
    arguments = ["--envs", "PAM-v0", "--scenarios", "emg-file", "--controllers", "lqr", "--seeds", "3", "--no-agents"]
    arguments += ["--emg-file", str(path), "--emg-channel", "2", "--emg-rate", "1000", "--output", str(tmp_path)]
    assert evaluate.main([*arguments, "--run", "mine"]) == 0
    folder = tmp_path / "mine"
    recording = json.loads((folder / "summary.json").read_text())["recording"]
    assert recording["path"] == str(path) and recording["channels"] == [2] and recording["rate_hz"] == 1000.0
    segments = recording["segments"]
    duration = gym.make("PAM-v0").unwrapped.reference_spec().duration  # the episode's reference samples, preview included
    assert [s["seed"] for s in segments] == [0, 1, 2]
    assert all(
        0 <= s["start_s"] and s["end_s"] <= 60.0 and s["end_s"] - s["start_s"] == pytest.approx(duration) for s in segments
    )
    assert len({round(s["start_s"], 3) for s in segments}) == 3, "every seed its own segment of the recording"
    # The figure's chain is the traced episode's: its raw EMG is the recording at the recorded segment, its reference the env's.
    args = evaluate.parse_args(arguments)
    chain, units = evaluate.runner.emg_chain(args, "PAM-v0", "emg-file", 0)
    first = round(segments[0]["start_s"] * 1000)
    np.testing.assert_array_equal(chain.raw[:, 0], emg[first : first + chain.raw.shape[0], 2])
    core, _ = evaluate.runner.episode_env(args, "PAM-v0", "emg-file", 0)
    np.testing.assert_array_equal(chain.reference, core._reference)
    assert "patient.npy" in chain.source and units == "m"
    assert (folder / "emg_chain_PAM-v0_emg-file.png").stat().st_size > 1000
    # The shipped sample gives other episodes (the rows differ), and the summary names it.
    assert evaluate.main([*arguments[:8], "--output", str(tmp_path), "--run", "sample", "--no-plots"]) == 0
    ours, shipped = read_csv(folder / "episodes.csv"), read_csv(tmp_path / "sample" / "episodes.csv")
    assert [r["nrmse_pct"] for r in ours] != [r["nrmse_pct"] for r in shipped]
    assert json.loads((tmp_path / "sample" / "summary.json").read_text())["recording"]["path"].endswith("sample_emg.mat")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (["--emg-file", "absent.mat"], r"--emg-file absent.mat: .*absent.mat"),
        (["--emg-channel", "2"], r"--emg-channel and --emg-rate describe the file of --emg-file; give it too"),
        (["--scenarios", "emg", "--emg-file", "{path}"], r"add emg-file to --scenarios"),
        (["--emg-file", "{path}", "--emg-rate", "1000"], r"patient.npy has 4 channels; the reference uses one"),
        (
            ["--emg-file", "{path}", "--emg-channel", "7", "--emg-rate", "1000"],
            r"has 4 channel\(s\), numbered 0-3; channel\(s\) \[7\] do not exist: give --emg-channel K",
        ),
        (["--emg-file", "{path}", "--emg-channel", "2", "--emg-rate", "0"], r"--emg-rate must be a positive sampling rate"),
        (["--emg-file", "{path}", "--emg-channel", "2"], r"the sampling rate of patient.npy is unknown"),
    ],
)
def test_bad_recording_options_exit_2_before_anything_runs(tmp_path, capsys, recording_file, change, message):
    change = [c.replace("{path}", str(recording_file[0])) for c in change]
    base = ["--envs", "PAM-v0", "--scenarios", "emg-file", "--controllers", "lqr", "--no-agents", "--output", str(tmp_path)]
    assert evaluate.main([*base, *change]) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not any(tmp_path.iterdir())


def test_every_csv_column_is_documented_with_its_unit(tmp_path):
    from controllers.registry import make_policy
    from pam_envs.evaluation import score, step_of
    from pam_envs.evaluation.results import COLUMNS, columns_text

    # Every metric score() can write: step and hold metrics, a safety filter's, a rate bound's, several outputs' suffixes.
    env = gym.make("DCMotor-v0", reference="steps", limits={"voltage_rate": 5e4}, duration=0.5)
    episode = sweep.rollout(env, make_policy("filtered:pid", env), seed=0)
    metrics = score(episode, step=step_of(episode), holds=True)
    columns = ["env", "scenario", "controller", "seed", "preview", "axis", "level", *metrics]
    units = episode.units
    text = columns_text(columns, units, "speed", "voltage")
    assert "| `voltage_rate.peak` | largest excess over the bound (0 if never exceeded; not the largest value) | V/s |" in text
    assert "| `rmse` | root-mean-square tracking error | rad/s |" in text
    assert "| `current.integral` | integral of the excess over the bound | A s |" in text
    assert "| `intervention_rate` |" in text and len(text.splitlines()) == len(columns) + 2
    with pytest.raises(KeyError):
        columns_text(["undocumented"], units, "speed", "voltage")
    # A run writes columns.md for its CSV, in its envs' units (the muscle's metres).
    assert evaluate.main([*TINY, "--no-plots", "--output", str(tmp_path), "--run", "cols"]) == 0
    header = (tmp_path / "cols" / "episodes.csv").read_text().splitlines()[0].split(",")
    document = (tmp_path / "cols" / "columns.md").read_text()
    assert all(f"| `{c}` |" in document for c in header) and "| `contraction.peak` | largest excess" in document
    assert "| `rmse` | root-mean-square tracking error | m |" in document
    assert set(COLUMNS) >= {"rmse", ".peak"}


def test_agents_of_several_training_seeds_are_summarized_over_the_seeds(tmp_path, capsys):
    import scipy.stats

    import train

    runs = tmp_path / "sac"
    arguments = ["--env", "PAM-v0", "--algo", "sac", "--timesteps", "200", "--eval-freq", "0", "--checkpoint-freq", "0"]
    assert train.cli(["seeds", *arguments, "--no-progress", "--seeds", "0", "1", "2", "--output", str(runs)]) == 0
    capsys.readouterr()
    output = tmp_path / "results"
    evaluate.main(["--envs", "PAM-v0", "--scenarios", "step", "--controllers", "lqr", f"sb3:{runs}", "--seeds", "2",
                   "--no-plots", "--no-agents", "--output", str(output)])  # fmt: skip
    table = capsys.readouterr().out
    (folder,) = output.iterdir()
    with open(folder / "episodes.csv", newline="") as stream:
        episodes = list(csv.DictReader(stream))
    members = sorted({row["controller"] for row in episodes} - {"lqr"})
    assert members == [f"sb3:{(runs / f'seed-{s}').as_posix()}" for s in range(3)]
    with open(folder / "summary.csv", newline="") as stream:
        summary = list(csv.DictReader(stream))
    (group,) = [r for r in summary if r["over"] == "training seeds" and r["metric"] == "nrmse_pct"]
    assert group["controller"] == f"sb3:{runs.as_posix()}" and group["n"] == "3"
    # Independently: each seed's mean over the two episodes, then Student's t over the three seeds.
    per_seed = [np.mean([float(r["nrmse_pct"]) for r in episodes if r["controller"] == m]) for m in members]
    low, high = scipy.stats.t.interval(0.95, 2, loc=np.mean(per_seed), scale=scipy.stats.sem(per_seed))
    np.testing.assert_allclose(
        [float(group["mean"]), float(group["ci_low"]), float(group["ci_high"])], [np.mean(per_seed), low, high], rtol=1e-9
    )
    rows = [line for line in table.splitlines() if line.startswith("PAM-v0")]
    assert [line.split()[2:5] for line in rows if "sb3" in line] == [["sb3:sac", "(3", "seeds)"]], rows


def test_a_finished_run_is_not_replaced_unless_asked(tmp_path, capsys):
    arguments = [*TINY, "--no-plots", "--output", str(tmp_path), "--run", "done"]
    assert evaluate.main(arguments) == 0
    kept = (tmp_path / "done" / "episodes.csv").read_text()
    assert evaluate.main([*arguments, "--seeds", "1"]) == 2
    assert "holds a finished run (summary.json); pass --overwrite to replace it" in capsys.readouterr().err
    assert (tmp_path / "done" / "episodes.csv").read_text() == kept
    assert evaluate.main([*arguments, "--seeds", "1", "--overwrite"]) == 0
    assert len(read_csv(tmp_path / "done" / "episodes.csv")) == 4  # 1 seed x 2 scenarios x 2 controllers
    assert not (tmp_path / "done" / ".claim").exists()


def _race_for(folder, start, results_queue, hold):
    """One racer: wait for the start, try to claim the folder, report, hold a won claim until told."""
    from pam_envs.evaluation import runs

    start.wait()
    try:
        runs.resume_folder(folder)
        results_queue.put("claimed")
        hold.wait()
        runs.release_folder(folder)
    except ValueError as err:
        results_queue.put(f"refused: {err}")
        hold.wait()
    except Exception as err:  # the race's other failure: the claim vanishing between two looks
        results_queue.put(f"{type(err).__name__}: {err}")
        hold.wait()


def test_racers_resuming_one_folder_with_a_dead_claim_take_it_once(tmp_path):
    import multiprocessing

    context = multiprocessing.get_context("fork")
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "run.json").write_text("{}")
    (folder / "episodes.partial.jsonl").write_text("")
    racers = 4
    for trial in range(25):
        (folder / ".claim").write_text("999999\n")  # a run that was killed: its PID is gone
        start, hold = context.Barrier(racers), context.Barrier(racers + 1)
        answers = context.Queue()
        processes = [context.Process(target=_race_for, args=(folder, start, answers, hold)) for _ in range(racers)]
        for process in processes:
            process.start()
        got = sorted(answers.get(timeout=30) for _ in range(racers))
        hold.wait(timeout=30)
        for process in processes:
            process.join(timeout=30)
        assert got.count("claimed") == 1, (trial, got)
        assert all(a == "claimed" or a.startswith("refused: evaluate.py (PID") for a in got), (trial, got)


def test_a_full_disk_at_the_last_write_says_what_was_kept_and_how_to_finish(tmp_path, monkeypatch, capsys):
    import errno

    from pam_envs.evaluation import runner

    real = runner.write_atomic

    def full(path, text):
        if path.name == "summary.csv":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, text)

    monkeypatch.setattr(runner, "write_atomic", full)
    assert evaluate.main([*TINY, "--no-plots", "--output", str(tmp_path), "--run", "full"]) == 1
    folder = tmp_path / "full"
    err = capsys.readouterr().err
    assert f"writing {folder / 'summary.csv'}: No space left on device" in err
    assert f"`python evaluate.py resume {folder}`" in err and "Traceback" not in err
    monkeypatch.setattr(runner, "write_atomic", real)
    assert evaluate.main(["resume", str(folder)]) == 0
    assert len(read_csv(folder / "episodes.csv")) == 8
