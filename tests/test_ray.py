"""The evaluator on Ray (``evaluate.py --backend ray``): the local run's rows, and faults a cluster has."""

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import evaluate

ray = pytest.importorskip("ray", reason="Ray is part of the dev extra: pip install -e '.[dev]'")

ROOT = Path(evaluate.__file__).resolve().parent
FIXED = ["--envs", "DCMotor-v0", "PAM-v0", "--scenarios", "step", "emg", "--controllers", "lqr", "mpc", "pid", "--seeds", "4"]
FIXED += ["--no-agents", "--no-plots"]
TIMING = ("predict_mean", "predict_p99", "predict_max", "predict_over_dt_fraction")


def rows(path):
    with open(path) as stream:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(stream)]


def test_the_ray_backend_writes_the_local_runs_rows(tmp_path):
    assert evaluate.main([*FIXED, "--output", str(tmp_path), "--run", "local", "--workers", "2"]) == 0
    assert evaluate.main([*FIXED, "--output", str(tmp_path), "--run", "ray", "--backend", "ray", "--workers", "2"]) == 0
    local, remote = rows(tmp_path / "local" / "episodes.csv"), rows(tmp_path / "ray" / "episodes.csv")
    assert len(local) == 2 * 2 * 3 * 4 and remote == local
    assert json.loads((tmp_path / "ray" / "summary.json").read_text())["arguments"]["backend"] == "ray"


def test_a_killed_ray_worker_loses_nothing_its_episode_runs_again(tmp_path):
    # A worker process dies mid-sweep (SIGKILL by its pid): Ray runs its episode again, and the rows are the local run's.
    assert evaluate.main([*FIXED, "--output", str(tmp_path), "--run", "local"]) == 0
    partial = tmp_path / "ray" / "episodes.partial.jsonl"
    killed = []

    def kill_one_worker():
        deadline = time.monotonic() + 120
        while not (partial.exists() and partial.read_text().count("\n") >= 5) and time.monotonic() < deadline:
            time.sleep(0.05)
        found = subprocess.run(["pgrep", "-f", "ray::_ray_task"], capture_output=True, text=True).stdout.split()
        if found:
            os.kill(int(found[0]), signal.SIGKILL)
            killed.append(int(found[0]))

    killer = threading.Thread(target=kill_one_worker)
    killer.start()
    assert evaluate.main([*FIXED, "--output", str(tmp_path), "--run", "ray", "--backend", "ray", "--workers", "2"]) == 0
    killer.join()
    assert killed, "a worker was running an episode when the sweep was half done"
    assert rows(tmp_path / "ray" / "episodes.csv") == rows(tmp_path / "local" / "episodes.csv")


def test_ctrl_c_stops_a_ray_sweep_with_its_finished_episodes_kept(tmp_path):
    script = [sys.executable, str(ROOT / "evaluate.py"), *FIXED, "--backend", "ray", "--workers", "2"]
    script += ["--output", str(tmp_path), "--run", "cut"]
    partial = tmp_path / "cut" / "episodes.partial.jsonl"
    process = subprocess.Popen(
        script,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 120
    while not (partial.exists() and partial.read_text().count("\n") >= 3) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert process.poll() is None, process.communicate()
    os.kill(process.pid, signal.SIGINT)  # the driver only: Ray's own processes are its to stop
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    kept = [json.loads(line) for line in partial.read_text().splitlines()]
    assert 3 <= len(kept) < 48 and "--resume" in err
    assert evaluate.main(["--resume", str(tmp_path / "cut")]) == 0
    assert len(rows(tmp_path / "cut" / "episodes.csv")) == 48
