"""Steps per second of DCMotor-v0 and PAM-v0 beside a minimal ``x = Ad x + Bd u`` env, in one run.

    python bench/env_step.py [--steps 20000] [--repeats 7] [--gem]

Prints the median over repeats of the time per step (and steps/s) for each
env: the raw env (``env.unwrapped``), the ``gym.make`` env (with Gymnasium's
checker wrappers), and a minimal hand-written Gymnasium env that only does the
matrix update. ``--gem`` adds gym-electric-motor's DC motor env when installed.
Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import pam_envs  # noqa: F401  (registers the ids)


class MinimalLinearEnv(gym.Env):
    """The floor: ``x = Ad x + Bd u`` with a float32 observation, nothing else."""

    def __init__(self, ad: np.ndarray, bd: np.ndarray) -> None:
        self.ad, self.bd = ad, bd
        self.action_space = gym.spaces.Box(-1.0, 1.0, (bd.shape[1],), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (ad.shape[0],), np.float32)
        self.x = np.zeros(ad.shape[0])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.zeros(self.ad.shape[0])
        return self.x.astype(np.float32), {}

    def step(self, action):
        self.x = self.ad @ self.x + self.bd @ np.asarray(action, dtype=np.float64)
        return self.x.astype(np.float32), -float(self.x @ self.x), False, False, {}


def time_per_step(env: gym.Env, steps: int, repeats: int) -> float:
    """Median seconds per step over ``repeats`` runs of ``steps`` steps (resets excluded)."""
    actions = np.random.default_rng(0).uniform(-1, 1, (steps,) + env.action_space.shape).astype(np.float32)
    samples = []
    for _ in range(repeats):
        env.reset(seed=0)
        elapsed = 0.0
        start = time.perf_counter()
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                elapsed += time.perf_counter() - start
                env.reset()
                start = time.perf_counter()
        elapsed += time.perf_counter() - start
        samples.append(elapsed / steps)
    return statistics.median(samples)


def gem_dc_motor() -> gym.Env | None:
    try:
        import gym_electric_motor as gem
    except ImportError:
        return None
    return gem.make("Cont-SC-ExtExDc-v0")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--gem", action="store_true", help="include gym-electric-motor's DC motor env if installed")
    args = parser.parse_args()

    cases: list[tuple[str, Callable[[], gym.Env | None]]] = []
    for env_id in ("DCMotor-v0", "PAM-v0"):
        plant = gym.make(env_id).unwrapped.plant
        cases += [
            (f"minimal Ad x + Bd u ({env_id} matrices)", lambda p=plant: MinimalLinearEnv(p.ad, p.bd)),
            (f"{env_id} raw (env.unwrapped)", lambda i=env_id: gym.make(i).unwrapped),
            (f"{env_id} gym.make", lambda i=env_id: gym.make(i)),
        ]
    if args.gem:
        cases.append(("gym-electric-motor Cont-SC-ExtExDc-v0", gem_dc_motor))

    print(f"median of {args.repeats} runs x {args.steps} steps")
    print(f"{'env':48s} {'us/step':>9s} {'steps/s':>10s} {'vs minimal':>10s}")
    floor = None
    measured = {}
    for name, build in cases:
        env = build()
        if env is None:
            print(f"{name:48s} {'not installed':>9s}")
            continue
        seconds = measured[name] = time_per_step(env, args.steps, args.repeats)
        if name.startswith("minimal"):
            floor = seconds
        ratio = f"{seconds / floor:9.2f}x" if floor else ""
        print(f"{name:48s} {seconds * 1e6:9.2f} {1 / seconds:10.0f} {ratio:>10s}")
    gem_name = "gym-electric-motor Cont-SC-ExtExDc-v0"
    if gem_name in measured:
        speedup = measured[gem_name] / measured["DCMotor-v0 raw (env.unwrapped)"]
        print(f"DCMotor-v0 raw is {speedup:.1f}x faster than gym-electric-motor's DC motor env (resets after its limit violations excluded)")


if __name__ == "__main__":
    main()
