"""Training wall time with torch and BLAS capped at one thread (train.py's default) and uncapped, side by side.

    python -m bench.train_threads [--steps 3000] [--repeats 3] [--algo sac] [--env DCMotor-v0]

Each run is ``train.py run --timesteps STEPS --eval-freq 0 --checkpoint-freq 0`` in a fresh process, alternately
``--threads 1`` and ``--threads 0`` (the libraries' defaults: as many threads as cores), one at a time; the table
gives median wall and CPU seconds per run and the ratio. Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def timed_run(env: str, algo: str, steps: int, threads: int) -> tuple[float, float]:
    """Wall and CPU seconds (user + system of the child) of one short training run."""
    with tempfile.TemporaryDirectory() as folder:
        command = [sys.executable, str(ROOT / "train.py"), "run", "--env", env, "--algo", algo, "--timesteps", str(steps),
                   "--eval-freq", "0", "--checkpoint-freq", "0", "--no-progress", "--threads", str(threads),
                   "--output", str(Path(folder) / "run")]  # fmt: skip
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        subprocess.run(command, check=True, capture_output=True)
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--algo", default="sac")
    parser.add_argument("--env", default="DCMotor-v0")
    args = parser.parse_args()
    times: dict[int, list[tuple[float, float]]] = {1: [], 0: []}
    for _ in range(args.repeats):
        for threads in (1, 0):  # alternated, so that a slow spell of the machine hits both
            times[threads].append(timed_run(args.env, args.algo, args.steps, threads))
    print(f"{args.algo.upper()} on {args.env}, {args.steps} steps, medians of {args.repeats}")
    print(f"{'threads':>20s} {'wall s':>8s} {'CPU s':>8s}")
    for threads, label in ((1, "1 (default)"), (0, "uncapped")):
        wall = statistics.median(w for w, _ in times[threads])
        cpu = statistics.median(c for _, c in times[threads])
        print(f"{label:>20s} {wall:8.1f} {cpu:8.1f}")
    ratio = statistics.median(w for w, _ in times[0]) / statistics.median(w for w, _ in times[1])
    print(f"uncapped / capped wall time: {ratio:.2f}x")


if __name__ == "__main__":
    main()
