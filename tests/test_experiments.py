"""The experiments that made the documentation's numbers run, and the ones cheap enough to repeat still make them."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
from documents import all_text

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = sorted((ROOT / "experiments").glob("*.py"))


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_every_experiment_says_what_it_makes_and_writes_nothing_when_asked_for_help(script):
    before = subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True).stdout
    result = subprocess.run([sys.executable, str(script), "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage:")
    assert subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True).stdout == before


def test_the_shell_runs_parse():
    assert subprocess.run(["bash", "-n", str(ROOT / "experiments" / "rl_runs.sh")]).returncode == 0


def test_the_docs_name_every_experiment():
    readme = all_text() + (ROOT / "experiments" / "README.md").read_text()
    assert [s.name for s in SCRIPTS if f"experiments/{s.name}" not in readme and f"`{s.name}`" not in readme] == []


def test_write_hyperparams_writes_the_shipped_files_again(tmp_path):
    subprocess.run([sys.executable, "experiments/write_hyperparams.py", "--output", str(tmp_path)], cwd=ROOT, check=True)
    for shipped in sorted((ROOT / "hyperparams").glob("*.yml")):
        assert (tmp_path / shipped.name).read_text() == shipped.read_text(), shipped.name


def test_the_batched_zoo_file_holds_each_envs_best_search_and_sb3s_ppo_takes_it():
    import json
    import warnings

    import gymnasium as gym
    import yaml
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    import pam_envs  # noqa: F401

    entries = yaml.safe_load((ROOT / "hyperparams" / "ppo-batched.yml").read_text())
    records = {
        env: min(
            (json.loads(p.read_text()) for p in (ROOT / "hyperparams" / "search").glob(f"{env}-ppo-batched*/best.json")),
            key=lambda r: r["best_nrmse_pct"],
        )
        for env in ("DCMotor-v0", "PAM-v0", "PAMNonlinear-v0")
    }
    records["PAMExo-v0"] = records["PAM-v0"]
    assert set(entries) == set(records)
    for env, record in records.items():
        best, entry = record["best"], entries[env]
        assert entry["n_envs"] == 16 and entry["policy_kwargs"] == {"net_arch": [best["net_width"]] * 2}, env
        assert {k: entry[k] for k in best if k != "net_width"} == {k: v for k, v in best.items() if k != "net_width"}, env
    kwargs = {k: v for k, v in entries["PAMNonlinear-v0"].items() if k not in ("n_timesteps", "policy", "n_envs", "normalize")}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a rollout that the batch size does not divide warns
        PPO("MlpPolicy", DummyVecEnv([lambda: gym.make("PAMNonlinear-v0")] * 16), **kwargs)


@pytest.mark.slow
def test_offset_free_peak_prints_the_documented_numbers():
    result = subprocess.run(
        [sys.executable, "experiments/offset_free_peak.py"], cwd=ROOT, capture_output=True, text=True, check=True
    )
    plain, backoff = result.stdout.splitlines()[1:3]
    readme = all_text()
    peak = float(plain.split("peak ")[1].split(" A")[0])
    episodes, steps = plain.split("), ")[1].split(" of ")[0], plain.split("episodes and ")[1].split(" steps")[0]
    assert f"peaks at {peak:.3f} A" in readme and f"in {steps} steps of {episodes} of the 20 episodes" in readme, plain
    assert f"holds {float(backoff.split('peak ')[1].split(' A')[0]):.3f} A" in readme, backoff


ORACLE_TABLES = [
    ([], "## A bound on what is achievable"),
    (["--preview-ms", "60", "--controllers", "lqr", "mpc", "mpc-matched"], "### With the preview the EMG delay"),
]


@pytest.mark.slow
def test_oracle_gap_prints_the_documented_tables():
    # Both settings at once, one process per core.
    runs = [
        subprocess.Popen([sys.executable, "experiments/oracle_gap.py", *arguments], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        for arguments, _ in ORACLE_TABLES
    ]
    outputs = [run.communicate(timeout=600)[0] for run in runs]
    assert [run.returncode for run in runs] == [0, 0]
    for output, (_, section) in zip(outputs, ORACLE_TABLES):
        page = (ROOT / "docs" / "mpc-vs-rl.md").read_text().split(section)[1]
        printed = output.splitlines()[2:]
        assert len(printed) == 4
        for line in printed:
            env_id, scenario, oracle = line.split()[:3]
            medians = [float(oracle)] + [float(m) for m in re.findall(r"(\S+) \[\s*\S+,\s*\S+\]", line)]  # "median [min, max]"
            row = next(text for text in page.splitlines() if text.startswith(f"| {env_id}, {scenario} |"))
            documented = [float(cell.split()[0]) for cell in row.strip("|").split("|")[1:]]
            assert documented == pytest.approx(medians, rel=5e-3), (row, medians)


def experiment(name):
    """experiments/<name>.py as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def exo_tracking():
    """experiments/exo_tracking.py as a module."""
    return experiment("exo_tracking")


def test_the_elbows_tracking_tables_in_the_docs_are_read_back_from_the_committed_episodes():
    script = exo_tracking()
    rows = script.read_rows(ROOT / "docs" / "exo" / "episodes.csv")
    assert {r["setting"] for r in rows} == set(script.SETTINGS)
    text = script.table(rows, len({r["seed"] for r in rows}))
    assert (ROOT / "docs" / "exo" / "tracking.md").read_text() == text
    page = (ROOT / "docs" / "exo.md").read_text()
    assert [line for line in text.splitlines() if line.startswith("|") and line not in page] == []
    # The must-show's comparison: offset-free against robust MPC, both keeping the bounds, in each setting.
    for setting in script.SETTINGS:
        for impairment in script.IMPAIRMENTS:
            mine = [r for r in rows if (r["setting"], r["impairment"]) == (setting, impairment)]
            mean, low, high = script.paired_difference(mine, "mpc-of", "robust-mpc")
            assert f"{mean:+.2f} [{low:+.2f}, {high:+.2f}]" in " ".join(page.split()), (setting, impairment)


@pytest.mark.slow
def test_the_elbows_tracking_runs_each_setting_with_its_preview_and_keeps_rows_it_does_not_run_again(tmp_path):
    command = [sys.executable, "experiments/exo_tracking.py", "--seeds", "1", "--impairments", "0.5", "--workers", "1"]
    command += ["--output", str(tmp_path)]
    subprocess.run([*command, "--controllers", "mpc", "mpc-of"], cwd=ROOT, check=True, capture_output=True)
    subprocess.run([*command, "--controllers", "lqr", "--settings", "delay"], cwd=ROOT, check=True, capture_output=True)
    script = exo_tracking()
    rows = script.read_rows(tmp_path / "episodes.csv")
    runs = sorted({(r["setting"], r["controller"]) for r in rows})
    assert runs == [("delay", "lqr"), ("delay", "mpc"), ("delay", "mpc-of"), ("none", "mpc"), ("none", "mpc-of")]
    assert len(rows) == len(runs)
    # The preview reaches the controller: MPC tracks better with the delay's 7 steps than with one.
    nrmse = {r["setting"]: r["nrmse_pct"] for r in rows if r["controller"] == "mpc"}
    assert nrmse["delay"] < 0.5 * nrmse["none"], nrmse
    assert (tmp_path / "episode.png").is_file() and (tmp_path / "episode_delay.png").is_file()


def test_the_trainer_tables_in_the_docs_are_the_bench_files_rows():
    # docs/rl.md's three tables are `python -m bench.trainers --markdown` of the tracked bench/results/trainers.csv.
    from bench.trainers import markdown

    page = (ROOT / "docs" / "rl.md").read_text().splitlines()
    head, _, *rows = markdown(ROOT / "bench" / "results" / "trainers.csv").splitlines()
    assert page.count(head) == 3 and len(rows) == 21
    missing = [row for row in rows if row not in page]
    assert missing == [], "regenerate them with `python -m bench.trainers --markdown`"


def test_the_elbows_wrong_bound_table_in_the_docs_is_read_back_from_the_committed_episodes():
    import csv

    with open(ROOT / "docs" / "exo" / "bound.csv", newline="") as stream:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(stream)]
    text = experiment("exo_bound").table(rows, len({r["seed"] for r in rows}))
    assert (ROOT / "docs" / "exo" / "bound.md").read_text() == text
    page = (ROOT / "docs" / "exo.md").read_text()
    assert [line for line in text.splitlines() if line.startswith("|") and line not in page] == []
    # At the true bound robust MPC keeps the speed bound on every seed; plain MPC does not.
    speed = {(r["impairment"], r["factor"]): 0.0 for r in rows}
    for r in rows:
        speed[r["impairment"], r["factor"]] += r["speed.violating_steps"]
    assert speed[1.0, 1.0] == speed[0.5, 1.0] == 0 and speed[1.0, 0.0] > 0 and speed[0.5, 0.0] > 0


@pytest.mark.slow
def test_the_elbows_wrong_bound_experiment_prints_the_documented_rows(tmp_path):
    # A part of the table: impairment 1 at three factors, the same 20 seeds (about 15 s on one core).
    result = subprocess.run(
        [sys.executable, "experiments/exo_bound.py", "--impairments", "1", "--factors", "0", "0.5", "1", "--workers", "1",
         "--output", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    rows = [line for line in result.stdout.splitlines() if line.startswith("| 1 |")]
    assert len(rows) == 3
    page = (ROOT / "docs" / "exo.md").read_text()
    assert [row for row in rows if row not in page] == []
    assert (tmp_path / "bound.png").is_file()


def test_the_mpc_vs_rl_table_runs_a_group_trained_behind_the_filter_behind_it():
    found = experiment("mpc_vs_rl").groups("DCMotor-v0")
    assert found["SAC-FILTERED, trained and run behind the safety filter"] == "filtered:sb3:agents/DCMotor-v0/sac-filtered-seeds"
    assert found["SAC"] == "sb3:agents/DCMotor-v0/sac-seeds"
    assert not any("preview" in spec for spec in found.values())
