"""Episodes per second of a mismatch sweep on the local process pool and on Ray, 1 and 2 workers, side by side; Ray's cost per task.

    python -m bench.backends [--rounds 3]

A mismatch sweep of PAM-v0 (step reference, 10 s episodes, LQR and MPC,
three seeds: 120 episodes) runs through ``sweep.run_episodes`` on each
backend and worker count, ``rounds`` times (medians printed). The local
pool starts its processes for each sweep (as evaluate.py does); Ray's local
cluster is started once per worker count, its start-up printed apart, and
its workers warmed up by a few episodes first (as a running cluster's are).
Ray's per-task cost: a no-op task's round trip and the throughput of many
no-op tasks. Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import ray

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # evaluate.py of this checkout
import evaluate
from pam_envs.evaluation import backends, sweep

ARGS = evaluate.MismatchArgs(envs=("PAM-v0",), scenarios=("step",), controllers=("lqr", "mpc"), seeds=3, agents=False)


def episodes_per_second(jobs: list[sweep.Job], backend: str, workers: int) -> float:
    start = time.perf_counter()
    for _ in sweep.run_episodes(jobs, evaluate.POLICIES, workers, backend=backend):
        pass
    return len(jobs) / (time.perf_counter() - start)


@ray.remote
def nothing() -> None:
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    backends.limit_blas_threads()
    jobs = evaluate.jobs_of(ARGS, evaluate.plan(ARGS))
    print(f"mismatch sweep of {len(jobs)} episodes (PAM-v0, step, 10 s, lqr and mpc, 3 seeds), medians of {args.rounds} rounds")
    rates: dict[tuple[str, int], list[float]] = {}
    overhead: dict[int, tuple[float, float, float]] = {}
    for workers in (1, 2):
        for _ in range(args.rounds):
            rates.setdefault(("local", workers), []).append(episodes_per_second(jobs, "local", workers))
        start = time.perf_counter()
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        started = time.perf_counter() - start
        episodes_per_second(jobs[: 2 * workers], "ray", workers)  # the cluster's workers up, their imports done
        for _ in range(args.rounds):
            rates.setdefault(("ray", workers), []).append(episodes_per_second(jobs, "ray", workers))
        trips = []
        for _ in range(200):
            begin = time.perf_counter()
            ray.get(nothing.remote())
            trips.append(time.perf_counter() - begin)
        begin = time.perf_counter()
        ray.get([nothing.remote() for _ in range(2000)])
        pipelined = 2000 / (time.perf_counter() - begin)
        overhead[workers] = (started, statistics.median(trips), pipelined)
        ray.shutdown()
    print(f"  {'backend':8s} {'workers':>7s} {'episodes/s':>11s}")
    for (backend, workers), values in rates.items():
        print(f"  {backend:8s} {workers:7d} {statistics.median(values):11.2f}")
    for workers, (started, trip, pipelined) in overhead.items():
        print(
            f"  Ray, {workers} CPU(s): start-up {started:.1f} s; a no-op task's round trip {trip * 1e3:.2f} ms (median); "
            f"{pipelined:.0f} no-op tasks/s submitted at once"
        )


if __name__ == "__main__":
    main()
