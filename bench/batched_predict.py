"""Batched ``predict`` against one call per episode: equal actions, and time per observation.

    python -m bench.batched_predict [--envs 8] [--steps 300]

On the batched env (``gym.make_vec(id, N, vectorization_mode="vector_entry_point")``,
the ``emg`` reference, seeds 0 .. N-1) each controller of the default sweep
(and the shipped agents) predicts once for all N sub-envs, beside N copies
that each predict one sub-env's observation, as the evaluator's episodes
do. Prints the largest action difference between the two (0 means bit for
bit) and the median time per observation of each. The batched env's own
step is timed against N single-env steps too. Not a test: times depend on the machine.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import pam_envs  # noqa: F401  (registers the ids)
from controllers.agents import shipped_agents
from controllers.registry import display_name, make_policy
from pam_envs.evaluation.backends import limit_blas_threads

CONTROLLERS = ("lqr", "lqr-of", "mpc", "mpc-of", "pid")


def compare(env_id: str, spec: str, n: int, steps: int) -> tuple[float, float, float]:
    """Largest |batched - single| action, and median us per observation batched and single."""
    env = gym.make(env_id, reference="emg")
    batched_env = gym.make_vec(env_id, n, vectorization_mode="vector_entry_point", reference="emg")
    batch, singles = make_policy(spec, env), [make_policy(spec, env) for _ in range(n)]
    obs, _ = batched_env.reset(seed=list(range(n)))
    largest, batched_times, single_times = 0.0, [], []
    for k in range(steps):
        began = time.perf_counter()
        actions, _ = batch.predict(obs, episode_start=np.full(n, k == 0), deterministic=True)
        batched_times.append((time.perf_counter() - began) / n)
        began = time.perf_counter()
        one = np.stack([singles[i].predict(obs[i], episode_start=k == 0, deterministic=True)[0] for i in range(n)])
        single_times.append((time.perf_counter() - began) / n)
        largest = max(largest, float(np.max(np.abs(actions.astype(np.float64) - one.astype(np.float64)))))
        obs, *_ = batched_env.step(actions)
    return largest, 1e6 * float(np.median(batched_times)), 1e6 * float(np.median(single_times))


def step_times(env_id: str, n: int, steps: int) -> tuple[float, float]:
    """Median us per sub-env step: the batched env, and N single envs."""
    batched_env = gym.make_vec(env_id, n, vectorization_mode="vector_entry_point", reference="emg")
    envs = [gym.make(env_id, reference="emg") for _ in range(n)]
    batched_env.reset(seed=list(range(n)))
    for i, env in enumerate(envs):
        env.reset(seed=i)
    actions = np.zeros((n, 1), dtype=np.float32)
    batched, single = [], []
    for _ in range(steps):
        began = time.perf_counter()
        batched_env.step(actions)
        batched.append((time.perf_counter() - began) / n)
        began = time.perf_counter()
        for env in envs:
            env.step(actions[0])
        single.append((time.perf_counter() - began) / n)
    return 1e6 * float(np.median(batched)), 1e6 * float(np.median(single))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=8, help="sub-envs N (the evaluator's default sweep has 5 seeds)")
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    if args.envs < 1 or args.steps < 1:
        parser.error(f"--envs and --steps must be at least 1, got {args.envs} and {args.steps}")
    limit_blas_threads()
    print(f"N = {args.envs}, {args.steps} steps; us per observation (median)")
    print(f"  {'env':11s} {'controller':24s} {'largest |batched - single|':>27s} {'batched':>8s} {'single':>8s}")
    for env_id in ("DCMotor-v0", "PAM-v0"):
        for spec in (*CONTROLLERS, *shipped_agents(env_id)):
            largest, batched, single = compare(env_id, spec, args.envs, args.steps)
            print(f"  {env_id:11s} {display_name(spec):24s} {largest:27.2e} {batched:8.1f} {single:8.1f}")
        batched, single = step_times(env_id, args.envs, args.steps)
        print(f"  {env_id:11s} {'env.step':24s} {'':27s} {batched:8.1f} {single:8.1f}")


if __name__ == "__main__":
    main()
