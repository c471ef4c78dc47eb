"""Env cost inside SB3 training: PPO steps/s with 1, 4 and 8 envs on our envs beside a minimal hand-written env.

    python -m bench.train_throughput [--steps 16384] [--repeats 3]

Each run is ``PPO("MlpPolicy", DummyVecEnv(n), n_steps=2048 // n).learn(steps)``
on one core (torch threads 1). A wrapper times every ``env.step`` and
``env.reset``; the table gives training steps/s and the share of the wall time
spent inside the env. The minimal env (``x = Ad x + Bd u`` on PAM-v0's
matrices, no info) is the floor any env pays. Medians over repeats.
Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

import pam_envs  # noqa: F401  (registers the ids)

try:
    from bench.env_step import MinimalLinearEnv
except ImportError:  # run as a script from the repository root
    from env_step import MinimalLinearEnv


class Timed(gym.Wrapper):
    """Accumulates the wall time of step and reset in a shared list."""

    def __init__(self, env: gym.Env, clock: list[float]) -> None:
        super().__init__(env)
        self.clock = clock

    def step(self, action):
        start = time.perf_counter()
        out = self.env.step(action)
        self.clock[0] += time.perf_counter() - start
        return out

    def reset(self, **kwargs):
        start = time.perf_counter()
        out = self.env.reset(**kwargs)
        self.clock[0] += time.perf_counter() - start
        return out


class MinimalEpisodes(MinimalLinearEnv):
    """The minimal env with PAM-v0's episode length, so SB3 sees episodes end."""

    def __init__(self, ad: np.ndarray, bd: np.ndarray, length: int) -> None:
        super().__init__(ad, bd)
        self.observation_space = gym.spaces.Box(-1e3, 1e3, (ad.shape[0],), np.float32)
        self.length, self.k = length, 0

    def reset(self, *, seed=None, options=None):
        self.k = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, _, info = super().step(action)
        self.k += 1
        return np.clip(obs, -1e3, 1e3), reward, terminated, self.k >= self.length, info


def run(make_env, n_envs: int, steps: int) -> tuple[float, float]:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from training.run import quiet

    clock = [0.0]
    venv = DummyVecEnv([lambda: Timed(make_env(), clock) for _ in range(n_envs)])
    model = PPO("MlpPolicy", venv, n_steps=2048 // n_envs, batch_size=64, seed=0, device="cpu", verbose=0)
    quiet(model)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - start
    return steps / wall, clock[0] / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=16384)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    plant = gym.make("PAM-v0").unwrapped.plant
    envs = {
        "minimal Ad x + Bd u": lambda: MinimalEpisodes(plant.ad, plant.bd, 1000),
        "PAM-v0": lambda: gym.make("PAM-v0"),
        "DCMotor-v0": lambda: gym.make("DCMotor-v0"),
    }
    print(f"PPO training, {args.steps} steps, median of {args.repeats} runs")
    print(f"{'env':22s} {'n_envs':>6s} {'steps/s':>9s} {'env share of wall time':>24s}")
    for name, make_env in envs.items():
        for n_envs in (1, 4, 8):
            results = [run(make_env, n_envs, args.steps) for _ in range(args.repeats)]
            rate = statistics.median(r[0] for r in results)
            share = statistics.median(r[1] for r in results)
            print(f"{name:22s} {n_envs:6d} {rate:9.0f} {100 * share:23.1f}%")


if __name__ == "__main__":
    main()
