"""Predict time of the safety filter beside MPC's, on every env, in one run.

    python -m bench.safety_filter [--repeats 3]

One closed-loop episode per controller, env and repeat on the ``stress``
scenario (where the filter intervenes most): MPC (p 10, m 3, OSQP), the
filter (N 10, DAQP) around LQR and around PID, as ``filtered:`` builds it
(on ``PAMNonlinear-v0`` the nonlinear filter, two solves a step), and, to
separate the filter's own cost, the wrapped controller alone. Prints the median and p99 of
``predict`` over all steps, and the filter's intervention rate. Not a test:
numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import pam_envs  # noqa: F401  (registers the ids)
from controllers import SafetyFilter, make_policy
from pam_envs.evaluation import SCENARIOS
from pam_envs.evaluation.backends import limit_blas_threads

CONTROLLERS = ("mpc-of", "lqr", "filtered:lqr", "pid", "filtered:pid")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    limit_blas_threads()
    print(f"{'env':16s} {'controller':14s} {'median us':>10s} {'p99 us':>8s} {'changed %':>10s}")
    for env_id in ("DCMotor-v0", "PAM-v0", "PAMNonlinear-v0"):
        for name in CONTROLLERS:
            times, changed, steps = [], 0, 0
            for repeat in range(args.repeats):
                env = SCENARIOS["stress"].make_env(env_id)
                policy = make_policy(name, env)
                obs, _ = env.reset(seed=repeat)
                done, start = False, True
                while not done:
                    began = time.perf_counter()
                    action, _ = policy.predict(obs, episode_start=np.array([start]))
                    times.append(time.perf_counter() - began)
                    start = False
                    obs, _, terminated, truncated, _ = env.step(action)
                    done = terminated or truncated
                if isinstance(policy, SafetyFilter):
                    changed, steps = changed + policy.interventions, steps + policy.steps
            micro = 1e6 * np.asarray(times)
            rate = f"{100 * changed / steps:10.1f}" if steps else f"{'-':>10s}"
            print(f"{env_id:16s} {name:14s} {np.median(micro):10.1f} {np.percentile(micro, 99):8.1f} {rate}")


if __name__ == "__main__":
    main()
