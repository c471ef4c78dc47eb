import csv
import json

import gymnasium as gym
import numpy as np
import pytest

import evaluate
import train
from controllers.sb3 import SB3Policy

pytestmark = pytest.mark.slow


def tiny(tmp_path, algo, **changes):
    options = dict(
        env="PAM-v0", algo=algo, timesteps=300, eval_freq=0, checkpoint_freq=0, progress=False, output=str(tmp_path / algo)
    )
    options.update(changes)
    return train.TrainArgs(**options)


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_a_tiny_training_run_writes_an_agent_that_loads_and_is_scored(tmp_path, algo):
    folder = train.main(tiny(tmp_path, algo))
    for name in ("model.zip", "vecnormalize.pkl", "args.json", "last_model.zip"):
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


def test_periodic_evaluation_uses_the_project_metrics_and_keeps_the_best(tmp_path):
    folder = train.main(tiny(tmp_path, "sac", timesteps=400, eval_freq=200))
    with open(folder / "evaluations.csv") as stream:
        rows = list(csv.DictReader(stream))
    assert [int(r["timesteps"]) for r in rows] == [200, 400]
    assert all(float(r["nrmse_pct"]) > 0 for r in rows)


def test_training_resumes_from_a_checkpoint(tmp_path):
    folder = train.main(tiny(tmp_path, "sac", timesteps=400, checkpoint_freq=200))
    checkpoint = folder / "checkpoints" / "model_200_steps.zip"
    assert checkpoint.is_file()
    resumed = train.main(train.TrainArgs(resume=str(checkpoint), timesteps=600, progress=False))
    assert resumed == folder
    assert SB3Policy.load(folder / "last_model.zip").model.num_timesteps == 600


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

    from controllers.mpc.safety import FilteredActions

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
