"""OSQP's settings on MPC's QP: ADMM iterations and predict time per setting, side by side in one run.

    python bench/osqp_settings.py [--episodes 3] [--rounds 3]

The closed loops of ``bench/mpc_solve.py`` (DCMotor-v0 on the ``steps``
reference, the 96 A bound active on most steps; PAM-v0 with a 20 V/s rate
bound), p = 10, m = 3, MPC on OSQP with :data:`controllers.mpc.solvers.OSQP_SETTINGS`
and each variant below over them, beside DAQP on the same observations:
median and p99 of ``predict`` time, median ADMM iterations, and the largest
first-move difference from DAQP's exact answer (fraction of the input
range). Rounds are interleaved, the order rotated. Not a test: times depend on the machine.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import pam_envs  # noqa: F401  (registers the ids)
from controllers import MPCPolicy
from pam_envs.evaluation.sweep import limit_blas_threads

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/, however this script was started
from mpc_solve import SCENARIOS  # bench/mpc_solve.py's closed loops

VARIANTS: dict[str, dict[str, object]] = {
    "defaults (rho 0.1)": {},
    "rho 1": {"rho": 1.0},
    "rho 1, check_termination 10": {"rho": 1.0, "check_termination": 10},
    "rho 1, adaptive_rho_interval 25, check_termination 10": {
        "rho": 1.0,
        "adaptive_rho_interval": 25,
        "check_termination": 10,
    },
    "rho 3, check_termination 10": {"rho": 3.0, "check_termination": 10},
}


def episodes(env_id: str, settings: dict[str, object], seeds: range) -> tuple[list[float], list[int], float]:
    """Predict times, iterations and the largest first-move gap to DAQP over closed-loop episodes."""
    env = gym.make(env_id, **SCENARIOS[env_id])
    span = env.action_space.high - env.action_space.low
    times, iterations, gap = [], [], 0.0
    for seed in seeds:
        mpc = MPCPolicy.from_env(env, solver="osqp", solver_settings=settings)
        exact = MPCPolicy.from_env(env, solver="daqp")
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            began = time.perf_counter()
            action, _ = mpc.predict(obs)
            times.append(time.perf_counter() - began)
            iterations.append(int(mpc.diagnostics[0]["iterations"]))
            gap = max(gap, float(np.max(np.abs(action - exact.predict(obs)[0]) / span)))
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    return times, iterations, gap


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    limit_blas_threads()  # one BLAS thread, as in the evaluator's workers
    results: dict[tuple[str, str], tuple[list[float], list[int], list[float]]] = {
        (e, v): ([], [], []) for e in SCENARIOS for v in VARIANTS
    }
    names = list(VARIANTS)
    for round_ in range(args.rounds):
        order = names[round_ % len(names) :] + names[: round_ % len(names)]
        for env_id in SCENARIOS:
            for name in order:
                times, iterations, gap = episodes(env_id, VARIANTS[name], range(args.episodes))
                kept = results[(env_id, name)]
                kept[0].extend(times)
                kept[1].extend(iterations)
                kept[2].append(gap)
    print(f"{'env':11s} {'OSQP settings':55s} {'median us':>9s} {'p99 us':>8s} {'iterations':>10s} {'gap to DAQP':>11s}")
    for (env_id, name), (times, iterations, gaps) in results.items():
        print(
            f"{env_id:11s} {name:55s} {1e6 * np.median(times):9.1f} {1e6 * np.percentile(times, 99):8.0f} "
            f"{np.median(iterations):10.0f} {max(gaps):11.1e}"
        )


if __name__ == "__main__":
    main()
