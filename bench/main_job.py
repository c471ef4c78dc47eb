"""CPU and wall time of the main job (``python evaluate.py`` on its defaults), this checkout beside another, interleaved.

    python -m bench.main_job --baseline-commit d23c8de [--rounds 2] [-- EXTRA EVALUATE ARGS]

Checks the baseline commit out into a temporary git worktree, then runs
``evaluate.py`` (each checkout in its own process, its own results folder, in
alternating order per round, so both see the same machine load) and prints
the median wall time and CPU time (user + system of the child) per checkout
and their ratio. Then it compares the two runs' ``episodes.csv`` row by row
(timing columns aside): per controller, the three largest relative differences of
any metric, so a change that meant to keep the numbers shows 0 (or 1e-9) and
one that changes arithmetic (a float64 actor, another solver) shows by how
much. Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

KEYS = ("env", "scenario", "controller", "seed")


def run(tree: Path, output: Path, extra: list[str]) -> tuple[float, float]:
    """Wall and CPU seconds of one ``evaluate.py`` run in ``tree``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(tree), "MPLBACKEND": "Agg"}
    command = [sys.executable, "evaluate.py", "--output", str(output), "--run", "run", *extra]
    subprocess.run(command, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def read(path: Path) -> dict[tuple[str, ...], dict[str, str]]:
    with open(path) as stream:
        return {tuple(row[k] for k in KEYS): row for row in csv.DictReader(stream)}


def relative(x: float, y: float) -> float:
    """|x - y| relative to the larger magnitude (0 when equal, NaN against NaN included)."""
    if x == y or (math.isnan(x) and math.isnan(y)):
        return 0.0
    return abs(x - y) / max(abs(x), abs(y), 1e-300)


def differences(this: Path, base: Path) -> dict[str, list[tuple[float, str]]]:
    """Per controller, the three largest relative differences of a metric between two ``episodes.csv``, with their columns."""
    new, old = read(this), read(base)
    if set(new) != set(old):
        raise SystemExit(f"the runs have different episodes: {sorted(set(new) ^ set(old))[:5]}")
    worst: dict[str, dict[str, float]] = {}
    for key, before in old.items():
        after = new[key]
        for column, value in before.items():
            if column in KEYS or column.startswith("predict_") or value == "" or after.get(column, "") == "":
                continue
            error = relative(float(value), float(after[column]))
            columns = worst.setdefault(key[2], {})
            columns[column] = max(columns.get(column, 0.0), error)
    return {c: sorted(((e, col) for col, e in cols.items()), reverse=True)[:3] for c, cols in worst.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline-commit", required=True, help="the commit to compare with (checked out in a worktree)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("extra", nargs="*", help="arguments for evaluate.py (after --)")
    args = parser.parse_args()
    here = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as scratch:
        base_tree = Path(scratch) / "baseline"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(base_tree), args.baseline_commit],
            cwd=here,
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            trees = {"this checkout": here, f"baseline {args.baseline_commit}": base_tree}
            times: dict[str, list[tuple[float, float]]] = {name: [] for name in trees}
            for round_ in range(args.rounds):
                order = list(trees) if round_ % 2 == 0 else list(reversed(trees))
                for name in order:
                    output = Path(scratch) / f"{name.split()[0]}-{round_}"
                    times[name].append(run(trees[name], output, args.extra))
                    wall, cpu = times[name][-1]
                    print(f"round {round_ + 1}: {name:28s} wall {wall:7.1f} s  cpu {cpu:7.1f} s", flush=True)
            print(f"\nmedians over {args.rounds} rounds of `python evaluate.py {' '.join(args.extra)}`")
            medians = {
                name: (statistics.median(w for w, _ in t), statistics.median(c for _, c in t)) for name, t in times.items()
            }
            for name, (wall, cpu) in medians.items():
                print(f"  {name:28s} wall {wall:7.1f} s  cpu {cpu:7.1f} s")
            (this_wall, this_cpu), (base_wall, base_cpu) = medians.values()
            print(f"  baseline / this: wall {base_wall / this_wall:.2f}x, cpu {base_cpu / this_cpu:.2f}x")
            print("\nlargest relative metric differences per controller (this vs baseline, round 1)")
            worst = differences(
                Path(scratch) / "this-0" / "run" / "episodes.csv", Path(scratch) / "baseline-0" / "run" / "episodes.csv"
            )
            for controller, largest in sorted(worst.items()):
                print(f"  {controller:40s} " + ", ".join(f"{error:.2e} ({column})" for error, column in largest))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base_tree)], cwd=here, check=False)


if __name__ == "__main__":
    main()
