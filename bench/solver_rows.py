"""MPC's rows on DAQP (the default) beside the same MPC on OSQP: how much the solver moves the main job's numbers.

    python -m bench.solver_rows [--seeds 5] [--workers 2] [-- EXTRA EVALUATE ARGS]

Runs ``evaluate.py`` once on its default envs and scenarios with ``mpc`` and
``mpc-of`` (DAQP) and the same two on OSQP (``bench/solver_rows.py:OSQPMPC``
and ``:OSQPMPCOffsetFree``, user policies), paired seeds, then compares
each DAQP episode's row with its OSQP twin: per env and scenario, the
largest relative difference of any metric (timing columns aside) and its
column, and the fraction of steps each solver answered by a fallback.
Two peak excesses of a constraint that both lie within its counting
tolerance (``pam_envs.evaluation.violation_tolerances``; for excess
integrals, that times the episode's duration) count as equal: below it an
excess is the solvers' accuracy, not a violation, and two solvers agree on
it to that accuracy, not in its digits. ``fallback_fraction`` is shown in
its own column, not among the metrics. Not a test.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import gymnasium as gym

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the user policies below are imported by path, in every worker

from bench.main_job import KEYS, read, relative  # noqa: E402  (bench/main_job.py's row comparison)
from controllers import MPCPolicy  # noqa: E402
from pam_envs.evaluation import scenario as lookup  # noqa: E402
from pam_envs.evaluation import violation_tolerances  # noqa: E402

PAIRS = {"mpc": "bench/solver_rows.py:OSQPMPC", "mpc-of": "bench/solver_rows.py:OSQPMPCOffsetFree"}


class OSQPMPC:
    """``mpc`` with OSQP as its solver."""

    @classmethod
    def from_env(cls, env: gym.Env) -> MPCPolicy:
        return MPCPolicy.from_env(env, solver="osqp")


class OSQPMPCOffsetFree:
    """``mpc-of`` with OSQP as its solver."""

    @classmethod
    def from_env(cls, env: gym.Env) -> MPCPolicy:
        return MPCPolicy.from_env(env, offset_free=True, solver="osqp")


def excess_floors(env_id: str, scenario_name: str) -> dict[str, float]:
    """``<constraint>.peak`` -> its counting tolerance and ``<constraint>.integral`` -> that over the episode, in a scenario's env."""
    core = lookup(scenario_name).make_env(env_id).unwrapped
    tolerances = violation_tolerances(core.limits, core.dt)
    duration = core.episode_steps * core.dt
    return {
        **{f"{name}.peak": tolerance for name, tolerance in tolerances.items()},
        **{f"{name}.integral": tolerance * duration for name, tolerance in tolerances.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("extra", nargs="*", help="more evaluate.py arguments (after --)")
    args = parser.parse_args()
    if args.seeds < 1 or args.workers < 1:
        parser.error(f"--seeds and --workers must be at least 1, got {args.seeds} and {args.workers}")
    with tempfile.TemporaryDirectory() as folder:
        controllers = [*PAIRS, *PAIRS.values()]
        command = [sys.executable, "evaluate.py", "--controllers", *controllers, "--no-agents", "--no-plots",
                   "--seeds", str(args.seeds), "--workers", str(args.workers), "--output", folder, "--run", "run", *args.extra]  # fmt: skip
        subprocess.run(command, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        rows = read(Path(folder) / "run" / "episodes.csv")
    print(
        f"{'env':11s} {'scenario':9s} {'MPC':7s} {'largest relative difference':>28s}  {'column (seed): DAQP / OSQP':58s} {'fallback % DAQP / OSQP':>22s}"
    )
    for env, scenario, controller, seed in sorted(rows):
        if controller not in PAIRS or seed != "0":
            continue
        worst, where, fallbacks = 0.0, "-", [0.0, 0.0]
        floors = excess_floors(env, scenario)
        for episode in range(args.seeds):
            daqp, osqp = rows[(env, scenario, controller, str(episode))], rows[(env, scenario, PAIRS[controller], str(episode))]
            fallbacks[0] += 100.0 * float(daqp["fallback_fraction"]) / args.seeds
            fallbacks[1] += 100.0 * float(osqp["fallback_fraction"]) / args.seeds
            for column, value in daqp.items():
                if column in KEYS or column.startswith("predict_") or column == "fallback_fraction" or value == "":
                    continue
                x, y = float(value), float(osqp[column])
                within = column in floors and max(abs(x), abs(y)) <= floors[column]
                difference = 0.0 if within else relative(x, y)
                if difference > worst:
                    worst, where = difference, f"{column} (seed {episode}): {float(value):.4g} / {float(osqp[column]):.4g}"
        shown = f"{fallbacks[0]:.2f} / {fallbacks[1]:.2f}"
        print(f"{env:11s} {scenario:9s} {controller:7s} {worst:28.2e}  {where:58s} {shown:>22s}")


if __name__ == "__main__":
    main()
