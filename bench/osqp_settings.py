"""OSQP's settings on MPC's QP: ADMM iterations and predict time per setting, side by side in one run.

    python -m bench.osqp_settings [--episodes 3] [--rounds 3] [--horizon 10] [--control-horizon 3]

The closed loops of ``bench/mpc_solve.py`` (DCMotor-v0 on the ``steps``
reference, the 96 A bound active on most steps; PAM-v0 with a 20 V/s rate
bound), p = 10, m = 3 unless told, MPC on OSQP with :data:`controllers.mpc.solvers.OSQP_SETTINGS`
(with :data:`~controllers.mpc.solvers.OSQP_CONDENSED_SETTINGS` over them,
the condensed QPs' defaults) and each variant below over those, beside DAQP
on the same observations:
median and p99 of ``predict`` time, median and p99 ADMM iterations, the
steps answered by a fallback (an iteration limit hit, say), and the largest
first-move difference from DAQP's exact answer (fraction of the input
range). Rounds are interleaved, the order rotated. Not a test: times depend on the machine.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import pam_envs  # noqa: F401  (registers the ids)
from bench.mpc_solve import ADMM_AT_1E6, SCENARIOS  # bench/mpc_solve.py's closed loops and the settings before
from controllers import MPCPolicy
from pam_envs.evaluation.backends import limit_blas_threads

VARIANTS: dict[str, dict[str, object]] = {
    "before: eps 1e-6, rho 0.1 adaptive, no polishing": ADMM_AT_1E6,
    "defaults: eps 1e-3, check 10, rho 0.3 fixed, polishing": {},
    "defaults, eps 1e-4, check 25": {"eps_abs": 1e-4, "eps_rel": 1e-4, "check_termination": 25},
    "defaults, rho 0.1 adaptive": {"rho": 0.1, "adaptive_rho": True},
    "defaults, no polishing (then ADMM on to 1e-6)": {"polishing": False},
}


def episodes(
    env_id: str, settings: dict[str, object], seeds: range, horizons: tuple[int, int]
) -> tuple[list[float], list[int], int, float]:
    """Predict times, iterations, fallbacks and the largest first-move gap to DAQP over closed-loop episodes."""
    env = gym.make(env_id, **SCENARIOS[env_id])
    span = env.action_space.high - env.action_space.low
    p, m = horizons
    times, iterations, fallbacks, gap = [], [], 0, 0.0
    for seed in seeds:
        mpc = MPCPolicy.from_env(env, horizon=p, control_horizon=m, solver="osqp", solver_settings=settings)
        exact = MPCPolicy.from_env(env, horizon=p, control_horizon=m, solver="daqp")
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            began = time.perf_counter()
            action, _ = mpc.predict(obs)
            times.append(time.perf_counter() - began)
            iterations.append(int(mpc.diagnostics[0]["iterations"]))
            fallbacks += mpc.diagnostics[0]["fallback"] is not None
            gap = max(gap, float(np.max(np.abs(action - exact.predict(obs)[0]) / span)))
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    return times, iterations, fallbacks, gap


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=10, help="prediction horizon p")
    parser.add_argument("--control-horizon", type=int, default=3, help="control horizon m (at most p)")
    args = parser.parse_args()
    if min(args.episodes, args.rounds, args.control_horizon) < 1 or args.control_horizon > args.horizon:
        parser.error(
            f"--episodes, --rounds and --control-horizon must be at least 1 and --control-horizon at most --horizon, "
            f"got {args.episodes}, {args.rounds}, {args.control_horizon} and --horizon {args.horizon}"
        )
    limit_blas_threads()  # one BLAS thread, as in the evaluator's workers
    results: dict[tuple[str, str], tuple[list[float], list[int], list[int], list[float]]] = {
        (e, v): ([], [], [], []) for e in SCENARIOS for v in VARIANTS
    }
    names = list(VARIANTS)
    for round_ in range(args.rounds):
        order = names[round_ % len(names) :] + names[: round_ % len(names)]
        for env_id in SCENARIOS:
            for name in order:
                times, iterations, fallbacks, gap = episodes(
                    env_id, VARIANTS[name], range(args.episodes), (args.horizon, args.control_horizon)
                )
                kept = results[(env_id, name)]
                kept[0].extend(times)
                kept[1].extend(iterations)
                kept[2].append(fallbacks)
                kept[3].append(gap)
    print(f"p = {args.horizon}, m = {args.control_horizon}")
    print(
        f"{'env':11s} {'OSQP settings':55s} {'median us':>9s} {'p99 us':>8s} {'iterations':>10s} {'p99 its':>7s} "
        f"{'fallbacks':>9s} {'gap to DAQP':>11s}"
    )
    for (env_id, name), (times, iterations, fallbacks, gaps) in results.items():
        print(
            f"{env_id:11s} {name:55s} {1e6 * np.median(times):9.1f} {1e6 * np.percentile(times, 99):8.0f} "
            f"{np.median(iterations):10.0f} {np.percentile(iterations, 99):7.0f} {sum(fallbacks):9d} {max(gaps):11.1e}"
        )


if __name__ == "__main__":
    main()
