"""Env-steps per second of the native batched env beside Gymnasium's SyncVectorEnv, SB3's DummyVecEnv and a hand-batched step.

    python -m bench.vector_env [--sizes 1,8,64,256,1024] [--steps 200] [--rounds 3] [--ppo]

For each env id and batch size N, in interleaved rounds (every variant once
per round, so all see the same machine load), it times ``--steps`` steps
with random actions and prints the median env-steps/s:

- ``native full``: ``gym.make_vec(id, N)`` (pam_envs.vector), every info key batched;
- ``native lean``: the same with ``infos="lean"``;
- ``hand-batched``: the linear plants' maths written directly on arrays (``X Ad' + U Bd'``,
  the reward with its rate and violation terms, the observation with its preview): the floor;
- ``sync``: ``gym.make_vec(id, N, vectorization_mode="sync")``;
- ``dummy``: SB3's ``DummyVecEnv`` of N single envs (N <= 256: it is slow).

``--ppo`` adds SB3 PPO's training throughput (env-steps/s of ``learn``) on
:class:`~pam_envs.sb3_vec.SB3VecEnv` against ``DummyVecEnv`` at N = 8 and 64.
It also prints the reset time of an EMG episode against the step time.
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
from pam_envs.emg import POOL_SECONDS, EMGReference

ENV_IDS = ("DCMotor-v0", "PAM-v0", "PAMNonlinear-v0")
DURATION = {"DCMotor-v0": 2.0, "PAM-v0": 10.0, "PAMNonlinear-v0": 10.0}  # long episodes: steps, not resets, are timed


class HandBatched:
    """The linear env's step on arrays, written for speed and nothing else (no validation, no autoreset)."""

    def __init__(self, env_id: str, n: int) -> None:
        core = gym.make(env_id).unwrapped
        plant, limits = core.plant, core.limits
        self.ad_t, self.bd_t = plant.ad.T.copy(), plant.bd.T.copy()
        self.offset = plant.x_op - plant.ad @ plant.x_op - plant.bd @ plant.u_op
        self.c_t, self.y_offset = plant.c.T.copy(), plant.y_op - plant.c @ plant.x_op
        self.low, self.half = limits.input_lower, 0.5 * (limits.input_upper - limits.input_lower)
        self.x = np.tile(plant.x_op, (n, 1))
        self.u_prev = np.tile(plant.u_op, (n, 1))
        self.reference = np.full((n, core.episode_steps + 2), float(plant.y_op[0]))
        self.scale = float(core.reference_range[1][0] - core.reference_range[0][0])
        self.span = 2.0 * self.half
        self.x_low, self.x_high = limits.state_lower, limits.state_upper
        self.k = 0

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = self.low + (np.clip(actions, -1.0, 1.0) + 1.0) * self.half
        self.x = self.x @ self.ad_t + u @ self.bd_t + self.offset
        y = self.x @ self.c_t + self.y_offset
        r = self.reference[:, self.k + 1 : self.k + 2]
        excess = np.maximum(self.x - self.x_high, 0.0) + np.maximum(self.x_low - self.x, 0.0)
        reward = -(((y - r) / self.scale) ** 2).sum(1) - 0.01 * (((u - self.u_prev) / self.span) ** 2).sum(1) - excess.sum(1)
        self.u_prev = u
        self.k = (self.k + 1) % (self.reference.shape[1] - 2)
        obs = np.concatenate([self.x, u, self.reference[:, self.k + 1 : self.k + 2]], axis=1).astype(np.float32)
        return obs, reward


def rate(make: Callable[[], object], n: int, steps: int, kind: str) -> float:
    """Env-steps per second of one variant."""
    env = make()
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, n, 1)).astype(np.float32)
    if kind == "dummy":
        env.reset()  # type: ignore[attr-defined]
    elif kind != "hand":
        env.reset(seed=0)  # type: ignore[attr-defined]
    step = env.step  # type: ignore[attr-defined]
    start = time.perf_counter()
    for a in actions:
        step(a)
    elapsed = time.perf_counter() - start
    close = getattr(env, "close", None)
    if close is not None:
        close()
    return n * steps / elapsed


def variants(env_id: str, n: int) -> dict[str, Callable[[], object]]:
    from stable_baselines3.common.vec_env import DummyVecEnv

    duration = DURATION[env_id]
    out: dict[str, Callable[[], object]] = {
        "native full": lambda: gym.make_vec(env_id, n, duration=duration),
        "native lean": lambda: gym.make_vec(env_id, n, duration=duration, infos="lean"),
    }
    if env_id != "PAMNonlinear-v0":
        out["hand-batched"] = lambda: HandBatched(env_id, n)
    out["sync"] = lambda: gym.make_vec(env_id, n, vectorization_mode="sync", duration=duration)
    if n <= 256:
        out["dummy"] = lambda: DummyVecEnv([lambda: gym.make(env_id, duration=duration) for _ in range(n)])
    return out


def ppo_throughput(rounds: int) -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from pam_envs.sb3_vec import SB3VecEnv
    from training.run import quiet

    print("\nSB3 PPO learn() on PAM-v0, env-steps/s (median over rounds)")
    print(f"  {'N':>5s} {'SB3VecEnv':>12s} {'DummyVecEnv':>12s} {'ratio':>7s}")
    for n in (8, 64):
        samples: dict[str, list[float]] = {"native": [], "dummy": []}
        total = 64 * 64
        for round_ in range(rounds):
            for name in ["native", "dummy"] if round_ % 2 == 0 else ["dummy", "native"]:
                env = SB3VecEnv("PAM-v0", n) if name == "native" else DummyVecEnv([lambda: gym.make("PAM-v0") for _ in range(n)])
                model = PPO("MlpPolicy", env, n_steps=max(16, total // n // 2), batch_size=256, n_epochs=1, seed=0, device="cpu")
                quiet(model)
                start = time.perf_counter()
                model.learn(total)
                samples[name].append(model.num_timesteps / (time.perf_counter() - start))
        native, dummy = statistics.median(samples["native"]), statistics.median(samples["dummy"])
        print(f"  {n:5d} {native:12.0f} {dummy:12.0f} {native / dummy:6.2f}x")


def emg_reset() -> None:
    print("\nEMG reset vs step (single env, medians of 7 rounds of 50 resets and 200 steps), fresh and pooled EMG")
    print(f"  {'env':16s} {'step us':>8s} {'fresh: ms':>10s} {'steps':>6s} {'pooled: ms':>11s} {'steps':>6s}")
    for env_id in ENV_IDS:
        row = []
        for reference in (EMGReference(pool=None), EMGReference(pool=POOL_SECONDS)):
            env = gym.make(env_id, reference=reference).unwrapped
            env.reset(seed=0)  # a pool is made here, once per process
            resets, steps = [], []
            action = np.zeros(1, dtype=np.float32)
            for _ in range(7):
                start = time.perf_counter()
                for seed in range(50):
                    env.reset(seed=seed)
                resets.append((time.perf_counter() - start) / 50)
                start = time.perf_counter()
                for _ in range(200):
                    env.step(action)
                steps.append((time.perf_counter() - start) / 200)
            row.append((statistics.median(resets), statistics.median(steps)))
        (fresh, step), (pooled, _) = row
        print(
            f"  {env_id:16s} {step * 1e6:8.2f} {fresh * 1e3:10.2f} {fresh / step:6.0f} {pooled * 1e3:11.3f} {pooled / step:6.0f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,8,64,256,1024")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--ppo", action="store_true", help="add SB3 PPO's training throughput")
    parser.add_argument("--emg-only", action="store_true", help="only the EMG reset's cost")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",") if s]
    for env_id in [] if args.emg_only else ENV_IDS:
        print(f"\n{env_id}: env-steps/s (median of {args.rounds} interleaved rounds of {args.steps} steps)")
        names = list(variants(env_id, 1))
        print(f"  {'N':>5s} " + " ".join(f"{name:>13s}" for name in names) + f" {'full/hand':>10s}")
        for n in sizes:
            table = variants(env_id, n)
            samples: dict[str, list[float]] = {name: [] for name in table}
            order = list(table)
            for round_ in range(args.rounds):
                shift = round_ % len(order)
                for name in order[shift:] + order[:shift]:
                    samples[name].append(rate(table[name], n, args.steps, "hand" if name == "hand-batched" else name))
            medians = {name: statistics.median(values) for name, values in samples.items()}
            row = " ".join(f"{medians[name]:13.0f}" if name in medians else f"{'-':>13s}" for name in names)
            ratio = f"{medians['hand-batched'] / medians['native full']:9.2f}x" if "hand-batched" in medians else f"{'-':>10s}"
            print(f"  {n:5d} {row} {ratio}")
    emg_reset()
    if args.ppo:
        ppo_throughput(args.rounds)


if __name__ == "__main__":
    main()
