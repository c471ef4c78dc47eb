"""A training process runs on one torch and one BLAS thread unless told otherwise (train.py run --threads)."""

import subprocess
import sys

import train
from training.config import TrainArgs

# One fresh process (torch's default is read before anything caps it), the three settings in turn.
PROBE = """
import torch
from threadpoolctl import threadpool_info
from training.run import limit_threads

default = torch.get_num_threads()
for threads in (1, 2, 0):
    limit_threads(threads)
    print(threads, torch.get_num_threads(), max(i["num_threads"] for i in threadpool_info()), default)
"""


def test_one_thread_by_default_and_the_flag_changes_it():
    assert TrainArgs().threads == 1 and train.parse_args(["run", "--threads", "2"]).threads == 2
    done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True)
    rows = {int(r[0]): tuple(int(v) for v in r[1:]) for r in (line.split() for line in done.stdout.splitlines())}
    assert rows[1][:2] == (1, 1)
    assert rows[2][:2] == (2, 2)
    assert rows[0][0] == 2  # 0 leaves the threads as they are (here the 2 just set), not back to one


def test_a_negative_thread_count_is_refused(capsys):
    assert train.cli(["run", "--threads", "-1", "--timesteps", "10"]) == 2
    assert "--threads must be at least 0, got -1" in capsys.readouterr().err


def test_seeds_and_search_runs_take_the_flag_too():
    assert train.parse_args(["seeds", "--threads", "2"]).threads == 2
    assert train.parse_args(["search", "--threads", "2"]).threads == 2
