import csv
import json
import re
import tempfile

import gymnasium as gym
import numpy as np
import pytest

import evaluate
import train
from controllers import saved
from controllers.sb3 import SB3Policy
from pam_envs.evaluation.runs import save_atomic
from training import curves, saving, scoring

pytestmark = pytest.mark.slow


def tiny(tmp_path, algo, **changes):
    options = dict(
        env="PAM-v0", algo=algo, timesteps=300, eval_freq=0, checkpoint_freq=0, progress=False, output=str(tmp_path / algo)
    )
    options.update(changes)
    return train.TrainArgs(**options)


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3", "sbx-sac", "sbx-tqc"])
def test_a_tiny_training_run_writes_an_agent_that_loads_and_is_scored(tmp_path, algo, monkeypatch):
    temporary = tmp_path / "tmp"
    temporary.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temporary))
    folder = train.main(tiny(tmp_path, algo))
    assert not list(temporary.glob("SB3-*")), "learn() left Stable-Baselines3's empty log folder in the temporary directory"
    for name in ("model.zip", "vecnormalize.pkl", "vecnormalize.npz", "args.json", "last_model.zip", "last_vecnormalize.npz"):
        assert (folder / name).is_file(), name
    assert json.loads((folder / "args.json").read_text())["algo"] == algo
    policy = SB3Policy.load(folder)
    assert policy.normalizer is not None and policy.info["env"] == "PAM-v0"
    obs, _ = gym.make("PAM-v0").reset(seed=0)
    action, _ = policy.predict(obs)
    assert action.shape == (1,) and np.all(np.abs(action) <= 1)
    code = evaluate.main(
        [
            "--envs",
            "PAM-v0",
            "--scenarios",
            "emg",
            "--controllers",
            f"sb3:{folder / 'model.zip'}",
            "--seeds",
            "1",
            "--no-plots",
            "--no-agents",
            "--output",
            str(tmp_path),
            "--run",
            "scored",
        ]
    )
    assert code == 0
    with open(tmp_path / "scored" / "episodes.csv") as stream:
        (row,) = list(csv.DictReader(stream))
    assert np.isfinite(float(row["nrmse_pct"])) and row["preview"] == "1"


def test_ppo_on_the_native_batched_env_trains_the_same_as_on_dummyvecenv(tmp_path):
    # Same seeds, same sub-envs (seed + i each), the same arithmetic: the batched env is a faster DummyVecEnv.
    runs = {}
    for batched in (False, True):
        options = dict(n_envs=4, batched=batched, timesteps=512, hyperparameters='{"n_steps": 64, "batch_size": 64}')
        folder = train.main(tiny(tmp_path, "ppo", env="DCMotor-v0", output=str(tmp_path / str(batched)), **options))
        runs[batched] = SB3Policy.load(folder)
    obs = np.random.default_rng(0).normal(size=(32, runs[True].observation_size)).astype(np.float32)
    assert runs[True].model.num_timesteps == runs[False].model.num_timesteps == 512
    np.testing.assert_allclose(runs[True].predict(obs)[0], runs[False].predict(obs)[0], atol=1e-5)


def test_a_run_trains_and_is_evaluated_on_the_rate_weight_it_was_given(tmp_path):
    # The training envs and the evaluation's env carry the weight: their reward is the env's at that weight.
    from dataclasses import replace

    from training.run import make_vec_env

    args = tiny(tmp_path, "sac", timesteps=200, eval_freq=100, rate_weight=0.1)
    assert make_vec_env(args).get_attr("rate_weight") == [0.1]
    folder = train.main(args)
    assert json.loads((folder / "args.json").read_text())["rate_weight"] == 0.1
    agent = SB3Policy.load(folder)
    weighed = scoring.evaluate_agent(agent.model, agent.normalizer, args)
    default = scoring.evaluate_agent(agent.model, agent.normalizer, replace(args, rate_weight=None))
    assert weighed["nrmse_pct"] == default["nrmse_pct"] and weighed["return"] < default["return"]


def test_periodic_evaluation_uses_the_project_metrics_and_keeps_the_best(tmp_path):
    folder = train.main(tiny(tmp_path, "sac", timesteps=400, eval_freq=200))
    with open(folder / "evaluations.csv") as stream:
        rows = list(csv.DictReader(stream))
    assert [int(r["timesteps"]) for r in rows] == [200, 400]
    assert all(float(r["nrmse_pct"]) > 0 for r in rows)


@pytest.mark.parametrize("algo", ["sac", "sbx-sac"])
def test_training_resumes_from_a_checkpoint(tmp_path, algo):
    folder = train.main(tiny(tmp_path, algo, timesteps=400, checkpoint_freq=200))
    checkpoint = folder / "checkpoints" / "model_200_steps.zip"
    assert checkpoint.is_file()
    resumed = train.main(train.TrainArgs(resume=str(checkpoint), timesteps=600, progress=False))
    assert resumed == folder
    last = SB3Policy.load(folder / "last_model.zip")
    assert last.model.num_timesteps == 600
    # The buffer came back with it. A checkpoint is saved in its step's callback, before SB3 stores that step's
    # transition: the 200-step one holds 199, and the 600-step one those 199 and 399 more (399 from an empty buffer).
    last.model.load_replay_buffer(folder / "checkpoints" / "model_replay_buffer_600_steps.pkl")
    assert last.model.replay_buffer.size() == 598


def test_a_missing_or_corrupt_model_gives_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no SB3 model at .*nothing; train one with `python train.py"):
        SB3Policy.load(tmp_path / "nothing")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "model.zip").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match=r"cannot load .*model.zip as an SB3 ppo/sac/td3 model"):
        SB3Policy.load(broken)
    assert (
        evaluate.main(
            [
                "--envs",
                "PAM-v0",
                "--scenarios",
                "emg",
                "--controllers",
                f"sb3:{broken / 'model.zip'}",
                "--no-agents",
                "--output",
                str(tmp_path / "out"),
            ]
        )
        == 2
    )


def test_an_agent_is_refused_on_another_preview(tmp_path, capsys):
    folder = train.main(tiny(tmp_path, "sac", timesteps=100))
    code = evaluate.main(
        ["--envs", "PAM-v0", "--controllers", f"sb3:{folder / 'model.zip'}", "--preview", "5", "--output", str(tmp_path / "out")]
    )
    assert code == 2 and "trained with reference preview 1; evaluate with --preview 1" in capsys.readouterr().err


def test_training_with_the_safety_filter_in_the_loop(tmp_path):
    import warnings

    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    from training.wrappers import FilteredActions

    env = FilteredActions(gym.make("DCMotor-v0", reference="steps", disturbance="steps"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # Gymnasium warns about any wrapper (it checks the unwrapped env best): that one warning only is let through.
        warnings.filterwarnings("ignore", message=".*is different from the unwrapped version.*")
        check_env(env, skip_render_check=True)
        sb3_check_env(env)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.ones(1, dtype=np.float32))
    assert set(info["filter"]) >= {"intervened", "change"} and info["proposed_action"].shape == (1,)
    folder = train.main(tiny(tmp_path, "sac", env="DCMotor-v0", timesteps=400, eval_freq=200, safety_filter=True))
    assert json.loads((folder / "args.json").read_text())["safety_filter"] is True
    with open(folder / "evaluations.csv") as stream:
        rows = list(csv.DictReader(stream))
    # The evaluations filter too: the current bound holds whatever the untrained agent does.
    assert rows and all(float(row["violation_fraction"]) == 0.0 for row in rows)


def scripted_evaluations(monkeypatch, values):
    """Make the periodic evaluation return these NRMSE values (or (NRMSE, violation fraction) pairs) in turn."""
    queue = [value if isinstance(value, tuple) else (value, 0.0) for value in values]

    def evaluate_agent(model, normalizer, args):
        nrmse, violation = queue.pop(0)
        return {"nrmse_pct": nrmse, "violation_fraction": violation, "return": -1.0}

    monkeypatch.setattr(scoring, "evaluate_agent", evaluate_agent)


def test_the_kept_agent_is_the_lowest_nrmse_among_those_that_kept_every_bound(tmp_path, monkeypatch):
    # 5 % violating is kept only until an agent within the bounds is evaluated (12 %); 8 % violating never
    # replaces it; 9 % does, then 7 % within the bounds; a resumed run is held to that, 6.5 % violating does not beat it.
    scripted_evaluations(monkeypatch, [(5.0, 0.02), (12.0, 0.0), (8.0, 0.01), (9.0, 0.0), (7.0, 0.0), (6.5, 0.001)])
    folder = train.main(tiny(tmp_path, "sac", timesteps=1000, eval_freq=200, checkpoint_freq=200))
    kept = saved.check_agent(folder)
    assert (kept["timesteps"], kept["nrmse_pct"], kept["violation_fraction"]) == (1000, 7.0, 0.0)
    assert saving.previous_key(folder) == (False, 7.0)
    scripted_evaluations(monkeypatch, [(6.5, 0.001)])
    train.main(train.TrainArgs(resume=str(folder / "checkpoints" / "model_1000_steps.zip"), timesteps=1200, progress=False))
    assert saved.check_agent(folder)["nrmse_pct"] == 7.0


def test_a_resumed_run_keeps_its_best_agent_unless_it_beats_it(tmp_path, monkeypatch):
    scripted_evaluations(monkeypatch, [10.0, 12.0, 20.0, 9.0])
    folder = train.main(tiny(tmp_path, "sac", timesteps=400, eval_freq=200, checkpoint_freq=200))
    best = (folder / "model.zip").read_bytes()
    checkpoint = folder / "checkpoints" / "model_400_steps.zip"
    # 20 % is worse than the kept 10 %: model.zip must not move (it did: "best" restarted at infinity).
    train.main(train.TrainArgs(resume=str(checkpoint), timesteps=600, progress=False))
    assert (folder / "model.zip").read_bytes() == best
    train.main(train.TrainArgs(resume=str(folder / "checkpoints" / "model_600_steps.zip"), timesteps=800, progress=False))
    assert (folder / "model.zip").read_bytes() != best  # 9 % beats it
    with open(folder / "evaluations.csv") as stream:
        assert [float(r["nrmse_pct"]) for r in csv.DictReader(stream)] == [10.0, 12.0, 20.0, 9.0]


def test_the_plateau_rule_stops_a_run_and_a_resumed_run_counts_its_earlier_evaluations(tmp_path, monkeypatch, capsys):
    # Evaluations every 100 steps. At 800 steps (8 evaluations) the best up to 600 is 5.0 and the best of all 4.9:
    # a 2 % gain, below 5 %, so the run stops there although its budget is 2000 steps.
    scripted_evaluations(monkeypatch, [9.0, 7.0, 6.0, 5.5, 5.2, 5.0, 4.95, 4.9, 1.0])
    folder = train.main(tiny(tmp_path, "sac", timesteps=2000, eval_freq=100, checkpoint_freq=100, plateau=0.05))
    assert saved.check_agent(folder, "last_")["timesteps"] == 800
    assert saved.check_agent(folder, "last_")["plateau_gain"] == pytest.approx(0.02)
    assert "plateau: the best NRMSE improved 2.0 % over the last quarter" in capsys.readouterr().err
    # Trained to 600 steps without the rule, then resumed with it: the 6 earlier evaluations count, so the rule
    # applies at 800 steps again (with only its own evaluations it would wait until 1400).
    scripted_evaluations(monkeypatch, [9.0, 7.0, 6.0, 5.5, 5.2, 5.0, 4.95, 4.9, 1.0])
    other = train.main(tiny(tmp_path, "sac", timesteps=600, eval_freq=100, checkpoint_freq=100, output=str(tmp_path / "b")))
    assert "plateau_gain" not in saved.check_agent(other, "last_")
    checkpoint = other / "checkpoints" / "model_600_steps.zip"
    train.main(train.TrainArgs(resume=str(checkpoint), timesteps=2000, plateau=0.05, progress=False))
    assert saved.check_agent(other, "last_")["timesteps"] == 800


def test_plateau_gain_is_the_best_scores_relative_gain_over_the_last_quarter():
    steps = np.arange(1, 9) * 10_000.0
    assert curves.plateau_gain(steps, [8, 6, 5, 4, 4, 4, 3.9, 3.0]) == pytest.approx((4 - 3.0) / 4)  # up to 60k: 4
    assert curves.plateau_gain(steps, [8, 6, 5, 4, 4, 4, 4.1, 4.2]) == 0.0  # the last quarter made it no better
    assert curves.plateau_gain(steps[:7], [8, 6, 5, 4, 4, 4, 3.9]) is None  # too few evaluations to judge
    assert curves.plateau_gain(steps, [np.nan] * 6 + [3.0, 2.0]) is None  # nothing scored in the first three quarters


@pytest.mark.parametrize(
    "arguments, message",
    [
        (["--timesteps", "-5"], r"--timesteps must be at least 1 env step, got -5"),
        (["--timesteps", "0"], r"--timesteps must be at least 1 env step, got 0"),
        (
            ["--env", "PAM-v1"],
            r"unknown env 'PAM-v1'; pam_envs registers \['DCMotor-v0', 'PAM-v0', 'PAMExo-v0', 'PAMNonlinear-v0'\]",
        ),
        (["--algo", "dqn"], r"unknown algorithm 'dqn'; valid are \['ppo', 'sac', 'td3', 'sbx-sac', 'sbx-tqc'\]"),
        (["--n-envs", "0"], r"--n-envs must be at least 1, got 0"),
        (["--seed", "-1"], r"--seed must be at least 0, got -1"),
        (["--preview", "0"], r"--preview must be at least 1, got 0"),
        (["--eval-freq", "-1"], r"--eval-freq must be at least 0, got -1"),
        (["--spread", "1.5"], r"--spread must be in \[0, 1\), got 1.5"),
        (["--batched", "--safety-filter"], r"--batched steps the envs as one native batch, which --safety-filter cannot wrap"),
        (["--rate-weight", "-1"], r"--rate-weight must be a finite weight >= 0 \(the env's default is 0.01\), got -1.0"),
        (["--plateau", "5"], r"--plateau must be a fraction in \[0, 1\), e.g. 0.05, got 5.0"),
        (["--plateau", "0.05", "--eval-freq", "0"], r"--plateau stops on the evaluations' NRMSE; give an --eval-freq above 0"),
    ],
)
def test_a_bad_request_exits_2_with_its_reason_before_anything_is_written(tmp_path, capsys, arguments, message):
    output = tmp_path / "run"
    assert train.cli([*arguments, "--output", str(output), "--no-progress"]) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not output.exists()


def test_an_sbx_algorithm_without_sbx_is_refused_with_the_extra_to_install(tmp_path, capsys, monkeypatch):
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "sbx" else find_spec(name, *a))
    assert train.cli(["--algo", "sbx-sac", "--output", str(tmp_path / "run"), "--no-progress"]) == 2
    assert '--algo sbx-sac trains with SBX (Stable-Baselines3 on JAX): pip install "pam-envs[jax]", or --algo sac' in (
        capsys.readouterr().err
    )
    assert not (tmp_path / "run").exists()


def test_tensorboard_without_tensorboard_is_refused_with_the_fix(tmp_path, capsys, monkeypatch):
    import training.run

    real = training.run.importlib.util.find_spec
    monkeypatch.setattr(training.run.importlib.util, "find_spec", lambda name: None if name == "tensorboard" else real(name))
    assert train.cli(["--tensorboard", "--output", str(tmp_path / "run")]) == 2
    assert 'pip install "pam-envs[tensorboard]"' in capsys.readouterr().err


def test_an_existing_run_is_not_overwritten_unless_asked(tmp_path, capsys):
    folder = train.main(tiny(tmp_path, "ppo"))
    kept = (folder / "model.zip").read_bytes()
    arguments = ["--env", "PAM-v0", "--algo", "ppo", "--timesteps", "300", "--eval-freq", "0", "--checkpoint-freq", "0"]
    assert train.cli([*arguments, "--no-progress", "--output", str(folder)]) == 2
    assert "already holds a training run; pass --overwrite" in capsys.readouterr().err
    assert (folder / "model.zip").read_bytes() == kept
    assert train.cli([*arguments, "--no-progress", "--seed", "1", "--output", str(folder), "--overwrite"]) == 0
    assert (folder / "model.zip").read_bytes() != kept


def test_a_save_interrupted_midway_leaves_the_previous_model_whole(tmp_path):
    target = tmp_path / "model.zip"
    target.write_bytes(b"the best agent so far")

    def dying_save(path):
        path.write_bytes(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        save_atomic(target, dying_save)
    assert target.read_bytes() == b"the best agent so far"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]


def test_an_output_that_cannot_be_written_is_refused_before_anything_is_written(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert train.cli(["--output", str(blocker / "run"), "--no-progress"]) == 2
    assert re.search(
        r"cannot write the run to .*a-file/run: .*a-file is a file; choose another --output", capsys.readouterr().err
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"], "the probe leaves nothing behind"
    assert train.cli(["--output", "/proc/no-such/run", "--no-progress"]) == 2
    assert "cannot write the run to /proc/no-such/run" in capsys.readouterr().err


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_tensorboard_keeps_every_periodic_evaluation(tmp_path, algo):
    # 600 steps, shorter than one 1000-step episode: SAC dumps its logs only every few episodes, so before the fix
    # its evaluation scalars were overwritten or never written. Read back with TensorBoard's own event reader.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folder = train.main(tiny(tmp_path, algo, timesteps=600, eval_freq=200, tensorboard=True, n_envs=1))
    (events,) = [path.parent for path in (folder / "tensorboard").rglob("events.out.tfevents.*")]
    accumulator = EventAccumulator(str(events))
    accumulator.Reload()
    with open(folder / "evaluations.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    steps = [int(row["timesteps"]) for row in rows]
    assert steps[:3] == [200, 400, 600]  # PPO trains whole rollouts, so it may run past 600
    for tag, key in (("eval/nrmse_pct", "nrmse_pct"), ("eval/violation_fraction", "violation_fraction")):
        scalars = accumulator.Scalars(tag)
        assert [s.step for s in scalars] == steps, (tag, [s.step for s in scalars])
        np.testing.assert_allclose([s.value for s in scalars], [float(row[key]) for row in rows], rtol=1e-6)


def test_learning_curves_of_several_seeds_and_algorithms_with_mpcs_line(tmp_path, capsys, monkeypatch):
    for algo in ("sac", "ppo"):
        arguments = ["--env", "PAM-v0", "--algo", algo, "--timesteps", "300", "--eval-freq", "100", "--checkpoint-freq", "0"]
        assert train.cli(["seeds", *arguments, "--no-progress", "--seeds", "0", "1", "--output", str(tmp_path / algo)]) == 0
    figures = curves.draw_curves([str(tmp_path / "sac"), str(tmp_path / "ppo")], str(tmp_path / "figures"))
    assert figures == [tmp_path / "figures" / "learning_curves_PAM-v0.png"] and figures[0].stat().st_size > 10_000
    # A group trained with a preview gets its own figure beside the others, not drawn over them.
    arguments = ["--env", "PAM-v0", "--algo", "ppo", "--timesteps", "200", "--eval-freq", "100", "--checkpoint-freq", "0"]
    assert (
        train.cli(["seeds", *arguments, "--preview", "3", "--no-progress", "--seeds", "0", "--output", str(tmp_path / "p3")]) == 0
    )
    both = curves.draw_curves([str(tmp_path / "ppo"), str(tmp_path / "p3")], str(tmp_path / "both"))
    assert both == [tmp_path / "both" / "learning_curves_PAM-v0.png", tmp_path / "both" / "learning_curves_PAM-v0_preview3.png"]
    # The lines drawn are MPC's and LQR's own scores on the evaluation episodes, as evaluate_agent scores an agent.
    baselines = scoring.baseline_scores("PAM-v0")
    env = gym.make("PAM-v0", reference=scoring.TRAINING_REFERENCE)
    from controllers import MPCPolicy
    from pam_envs.evaluation import rollout, score

    nrmse = np.mean([score(rollout(env, MPCPolicy.from_env(env), seed))["nrmse_pct"] for seed in scoring.EVAL_SEEDS])
    assert baselines["MPC"]["nrmse_pct"] == pytest.approx(nrmse, rel=1e-12)
    # The figures' third line is the oracle's (the episodes' optimum of J, with their whole reference known): it
    # tracks far better than MPC here (0.70 % against 3.99 %); without its solver the line is left out, not an error.
    with_oracle = scoring.baseline_scores("PAM-v0", oracle=True)
    assert with_oracle[scoring.ORACLE_LABEL]["nrmse_pct"] < 0.5 * with_oracle["MPC"]["nrmse_pct"]
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "clarabel" else find_spec(name, *a))
    assert list(scoring.baseline_scores("PAM-v0", oracle=True)) == ["MPC", "LQR"]
    with pytest.raises(ValueError, match=r"holds no seed-\*/evaluations.csv"):
        curves.draw_curves([str(tmp_path / "figures")])


KILLED = r"""
import os, signal, sys
from pathlib import Path

import train
from controllers import sb3
from training import scoring

scores = iter([10.0, 9.0, 8.0, 7.0, 6.0, 5.0])
scoring.evaluate_agent = lambda model, normalizer, args: {"nrmse_pct": next(scores), "violation_fraction": 0.0, "return": -1.0}
point, nth = sys.argv[1], int(sys.argv[2])
seen = []


def kill_at(owner, name, hits):
    original = getattr(owner, name)

    def wrapped(*args, **kwargs):
        if hits(*args):
            seen.append(args)
            if len(seen) == nth:
                os.kill(os.getpid(), signal.SIGKILL)
        return original(*args, **kwargs)

    setattr(owner, name, wrapped)


if point == "npz":  # inside the best agent's save, writing its plain normalization
    kill_at(sb3.ObservationStats, "save", lambda self, path: Path(path).name == ".vecnormalize.npz.partial")
elif point == "rename":  # between the renames of one save: the model moved into place, its normalization not yet
    kill_at(os, "replace", lambda source, target: Path(target).name == "vecnormalize.pkl")
elif point == "buffer":  # inside a checkpoint's replay-buffer save
    from stable_baselines3 import SAC

    kill_at(SAC, "save_replay_buffer", lambda self, path: True)
sys.exit(train.cli(sys.argv[3:]))
"""
"""A training run killed (SIGKILL, nothing cleans up) at a named point, with evaluations scripted to improve every time."""


def killed_run(folder, point, nth):
    import signal
    import subprocess
    import sys
    from pathlib import Path

    arguments = ["--env", "PAM-v0", "--algo", "sac", "--timesteps", "600", "--eval-freq", "200", "--checkpoint-freq", "200"]
    done = subprocess.run(
        [sys.executable, "-c", KILLED, point, str(nth), *arguments, "--no-progress", "--output", str(folder)],
        cwd=Path(__file__).resolve().parent.parent,
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == -signal.SIGKILL, done.stderr[-2000:]


def one_save(folder):
    """The steps of the agent in model.zip, after checking that its two normalization files are its own."""
    import pickle

    policy = SB3Policy.load(folder)  # completes a save the kill left counted; refuses a pair that is not one
    steps = policy.model.num_timesteps
    with open(folder / "vecnormalize.pkl", "rb") as stream:
        pickled = pickle.load(stream)
    plain = np.load(folder / "vecnormalize.npz")
    np.testing.assert_array_equal(plain["mean"], pickled.obs_rms.mean, err_msg="vecnormalize.npz is not vecnormalize.pkl")
    # One observation per step and one per reset: the statistics of the model's own steps.
    assert abs(pickled.obs_rms.count - steps) <= 2, (pickled.obs_rms.count, steps)
    return steps


@pytest.mark.parametrize("point", ["npz", "rename"])
def test_a_kill_inside_the_best_agents_save_leaves_one_agent_and_its_own_score(tmp_path, point):
    folder = tmp_path / "run"
    killed_run(folder, point, nth=2)  # the second best save, at 400 steps (the first, at 200 steps, scored 10 %)
    steps = one_save(folder)
    # The score a resumed run must beat is the kept agent's: 10 % at 200 steps, 9 % at 400 (not a phantom 9 %).
    assert saving.previous_best(folder) == {200: 10.0, 400: 9.0}[steps], steps
    assert steps == (200 if point == "npz" else 400)  # killed before the save counted / after


def test_a_checkpoint_is_whole_and_resuming_without_its_buffer_is_refused_unless_asked(tmp_path, capsys):
    folder = tmp_path / "run"
    killed_run(folder, "buffer", nth=2)  # inside the second checkpoint's buffer save (400 steps)
    checkpoints = sorted((folder / "checkpoints").glob("model_*_steps.zip"), key=lambda p: int(p.stem.split("_")[1]))
    newest = checkpoints[-1]
    assert saving.checkpoint_buffer(newest).is_file(), [p.name for p in (folder / "checkpoints").iterdir()]
    saving.checkpoint_buffer(newest).unlink()  # lost: a resume would train on an empty buffer
    assert train.cli(["run", "--resume", str(newest), "--no-progress"]) == 2
    assert "its replay buffer model_replay_buffer_200_steps.pkl is missing" in capsys.readouterr().err
    assert train.cli(["--resume", str(newest), "--no-progress", "--resume-without-buffer"]) == 0
    assert "without its replay buffer (--resume-without-buffer)" in capsys.readouterr().err


def test_the_closing_message_names_the_agent_kept_as_best_and_the_last(tmp_path, monkeypatch, capsys):
    scripted_evaluations(monkeypatch, [10.0, 12.0])
    train.main(tiny(tmp_path, "sac", timesteps=400, eval_freq=200))
    out = capsys.readouterr().out
    assert "saved the best agent (200 steps, evaluation NRMSE 10.00 %) as" in out and "last (400 steps)" in out
