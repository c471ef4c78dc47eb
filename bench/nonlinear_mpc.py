"""Predict time of the MPCs for the nonlinear muscle, and the step time of PAMNonlinear-v0, in one run.

    python -m bench.nonlinear_mpc [--seconds 10] [--repeats 3]

One closed-loop episode of PAMNonlinear-v0 (default EMG reference, seed 0)
per controller and repeat; prints the median and p99 of ``predict`` over all
steps. ``adaptive-mpc (build_qp)`` is the same controller re-building its QP
with the generic ``build_qp`` instead of the re-condensing fast path. The
second table times ``env.step`` of the nonlinear env (RK4, 10 sub-steps) beside
``PAM-v0``'s exact linear step. Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import pam_envs  # noqa: F401  (registers the ids)
from controllers import AdaptiveMPCPolicy, KoopmanMPCPolicy, MPCPolicy, ScheduledMPCPolicy
from pam_envs.evaluation.backends import limit_blas_threads

ROOT = Path(__file__).resolve().parents[1]


def generic_adaptive(env: gym.Env) -> AdaptiveMPCPolicy:
    return AdaptiveMPCPolicy.from_env(env, recondense=False)  # every step through build_qp


def agent(name: str):
    def load(env: gym.Env):
        from controllers.sb3 import SB3Policy

        return SB3Policy.load(ROOT / "agents" / "PAMNonlinear-v0" / name)

    return load


CONTROLLERS = {
    "mpc (linear at 3 bar)": MPCPolicy.from_env,
    "adaptive-mpc": AdaptiveMPCPolicy.from_env,
    "adaptive-mpc (build_qp)": generic_adaptive,
    "scheduled-mpc": ScheduledMPCPolicy.from_env,
    "koopman-mpc": lambda env: KoopmanMPCPolicy.from_env(env, ROOT / "models" / "PAMNonlinear-v0" / "koopman.npz"),
    "sb3:sac": agent("sac"),
    "sb3:td3": agent("td3"),
}


def predict_times(build, seconds: float, repeats: int) -> np.ndarray:
    times = []
    for _ in range(repeats):
        env = gym.make("PAMNonlinear-v0", duration=seconds)
        policy = build(env)
        obs, _ = env.reset(seed=0)
        done = False
        while not done:
            start = time.perf_counter()
            action, _ = policy.predict(obs, deterministic=True)
            times.append(time.perf_counter() - start)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    return np.array(times)


def step_time(env_id: str, steps: int, repeats: int) -> float:
    env = gym.make(env_id).unwrapped
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, 1)).astype(np.float32)
    medians = []
    for _ in range(repeats):
        env.reset(seed=0)
        start = time.perf_counter()
        for k in range(steps):
            _, _, _, truncated, _ = env.step(actions[k])
            if truncated:
                env.reset()
        medians.append((time.perf_counter() - start) / steps)
    return float(np.median(medians))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="episode length [s]")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    limit_blas_threads()
    print(f"predict time on PAMNonlinear-v0, EMG reference, {args.repeats} x {args.seconds:g} s episodes [us]")
    print(f"  {'controller':26s} {'median':>9s} {'p99':>9s}")
    for name, build in CONTROLLERS.items():
        try:
            times = predict_times(build, args.seconds, args.repeats)
        except FileNotFoundError as error:
            print(f"  {name:26s} missing: {error}")
            continue
        print(f"  {name:26s} {np.median(times) * 1e6:9.1f} {np.percentile(times, 99) * 1e6:9.1f}")
    print(f"\nenv.step (raw), median of {args.repeats} x 5000 steps [us]")
    for env_id in ("PAM-v0", "PAMNonlinear-v0"):
        print(f"  {env_id:26s} {step_time(env_id, 5000, args.repeats) * 1e6:9.1f}")


if __name__ == "__main__":
    main()
