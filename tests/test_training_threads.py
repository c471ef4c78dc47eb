"""A training process runs on one torch and one BLAS thread unless told otherwise (train.py run --threads)."""

import subprocess
import sys

import pytest

import train
from training.config import TrainArgs

PROBE = (
    "import torch; from threadpoolctl import threadpool_info; from training.run import limit_threads; "
    "limit_threads({threads}); print(torch.get_num_threads(), max(i['num_threads'] for i in threadpool_info()))"
)


def threads_after(threads: int) -> tuple[int, int]:
    done = subprocess.run([sys.executable, "-c", PROBE.format(threads=threads)], capture_output=True, text=True, check=True)
    torch_threads, blas_threads = done.stdout.split()
    return int(torch_threads), int(blas_threads)


def test_one_thread_by_default_and_the_flag_changes_it():
    assert TrainArgs().threads == 1 and train.parse_args(["run", "--threads", "2"]).threads == 2
    assert threads_after(1) == (1, 1)
    assert threads_after(2) == (2, 2)
    # 0 leaves the libraries' own defaults (here, as many threads as cores).
    default = subprocess.run([sys.executable, "-c", "import torch; print(torch.get_num_threads())"], capture_output=True,
                             text=True, check=True)  # fmt: skip
    assert threads_after(0)[0] == int(default.stdout)


def test_a_negative_thread_count_is_refused(capsys):
    assert train.cli(["run", "--threads", "-1", "--timesteps", "10"]) == 2
    assert "--threads must be at least 0, got -1" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["seeds", "search"])
def test_seeds_and_search_runs_take_the_flag_too(command):
    assert "--threads" in subprocess.run([sys.executable, "train.py", command, "--help"], capture_output=True, text=True).stdout
