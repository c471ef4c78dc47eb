"""``evaluate.py --batch`` against one rollout per episode: CPU time at several seed counts, and equal rows.

    python -m bench.batched_sweep [--seeds 5,16,32] [--rounds 1] [-- EXTRA EVALUATE ARGS]

For each seed count S, runs ``evaluate.py --seeds S`` (default envs and
controllers with the shipped agents, the ``step`` and ``emg`` scenarios
unless the extra arguments say otherwise, no figures) once with ``--batch 1``
and once with ``--batch S``, in alternating order per round, each in its own
process, and prints the median CPU time (user + system) of each and their
ratio. Then it compares the two runs' ``episodes.csv`` row by row (timing
columns aside): the largest relative difference of any metric, which must
be 0. Not a test: times depend on the machine.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from bench.main_job import differences, run  # bench/main_job.py's timed run and row comparison

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="5,16,32", help="comma-separated seed counts")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("extra", nargs="*", help="more evaluate.py arguments (after --)")
    args = parser.parse_args()
    try:
        counts = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    if min(counts) < 1 or args.rounds < 1:
        parser.error(f"seed counts and --rounds must be at least 1, got {counts} and {args.rounds}")
    extra = args.extra if any(a.startswith("--scenarios") for a in args.extra) else ["--scenarios", "step", "emg", *args.extra]
    print(f"evaluate.py {' '.join(extra)} --no-plots; CPU seconds, median of {args.rounds} round(s)")
    print(f"  {'seeds':>5s} {'--batch 1':>10s} {'--batch S':>10s} {'ratio':>6s}  largest row difference")
    with tempfile.TemporaryDirectory() as folder:
        for count in counts:
            times: dict[int, list[float]] = {1: [], count: []}
            for round_ in range(args.rounds):
                for batch in (1, count) if round_ % 2 == 0 else (count, 1):
                    output = Path(folder) / f"s{count}-b{batch}"
                    _, cpu = run(ROOT, output, ["--seeds", str(count), "--batch", str(batch), "--no-plots", *extra])
                    times[batch].append(cpu)
            worst = differences(
                Path(folder) / f"s{count}-b{count}/run/episodes.csv", Path(folder) / f"s{count}-b1/run/episodes.csv"
            )
            largest = max((error for columns in worst.values() for error, _ in columns), default=0.0)
            single, batched = statistics.median(times[1]), statistics.median(times[count])
            print(f"  {count:5d} {single:10.1f} {batched:10.1f} {single / batched:5.2f}x  {largest:.1e}", flush=True)


if __name__ == "__main__":
    main()
