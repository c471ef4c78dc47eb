"""Step time of DCMotor-v0, PAM-v0 and PAMNonlinear-v0 beside a minimal ``x = Ad x + Bd u`` env, in one run.

    python -m bench.env_step [--steps 10000] [--repeats 7] [--gem]
    python -m bench.env_step --baseline /path/to/another/checkout     # before/after, interleaved

Prints the median over repeats of the time per step (and steps/s) for each
env: the raw env (``env.unwrapped``), the ``gym.make`` env (with Gymnasium's
checker wrappers), and a minimal hand-written Gymnasium env that only does the
matrix update. ``--baseline`` times another checkout of the project (say, the
commit before a change) in the same run: each repeat runs one worker process
per checkout, in alternating order, so both see the same machine load; the table puts
their medians side by side. ``--gem`` adds gym-electric-motor's DC motor env
when installed. Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

ENV_IDS = ("DCMotor-v0", "PAM-v0", "PAMNonlinear-v0")


class MinimalLinearEnv(gym.Env):
    """The floor: ``x = Ad x + Bd u`` with a float32 observation, nothing else."""

    def __init__(self, ad: np.ndarray, bd: np.ndarray) -> None:
        self.ad, self.bd = ad, bd
        self.action_space = gym.spaces.Box(-1.0, 1.0, (bd.shape[1],), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (ad.shape[0],), np.float32)
        self.x = np.zeros(ad.shape[0])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.x = np.zeros(self.ad.shape[0])
        return self.x.astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.x = self.ad @ self.x + self.bd @ np.asarray(action, dtype=np.float64)
        return self.x.astype(np.float32), -float(self.x @ self.x), False, False, {}


def time_per_step(env: gym.Env, steps: int) -> float:
    """Seconds per step over ``steps`` steps (resets excluded)."""
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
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
    return elapsed / steps


def gem_dc_motor() -> gym.Env | None:
    """gym-electric-motor's externally excited DC motor env, if installed."""
    try:
        import gym_electric_motor as gem  # type: ignore[import-not-found]
    except ImportError:
        return None
    return gem.make("Cont-SC-ExtExDc-v0")


def cases(gem: bool) -> list[tuple[str, Callable[[], gym.Env | None]]]:
    """The envs to time, by name (imports ``pam_envs`` from wherever ``sys.path`` finds it)."""
    import pam_envs  # noqa: F401  (registers the ids)

    out: list[tuple[str, Callable[[], gym.Env | None]]] = []
    for env_id in ENV_IDS:
        plant = gym.make(env_id).unwrapped.plant  # type: ignore[attr-defined]
        out += [
            (f"minimal Ad x + Bd u ({env_id} matrices)", lambda p=plant: MinimalLinearEnv(p.ad, p.bd)),
            (f"{env_id} raw (env.unwrapped)", lambda i=env_id: gym.make(i).unwrapped),
            (f"{env_id} gym.make", lambda i=env_id: gym.make(i)),
        ]
    if gem:
        out.append(("gym-electric-motor Cont-SC-ExtExDc-v0", gem_dc_motor))
    return out


def measure_once(steps: int, gem: bool) -> dict[str, float]:
    """One repeat of every case: seconds per step by name (a case whose env is missing is left out)."""
    out = {}
    for name, build in cases(gem):
        env = build()
        if env is not None:
            out[name] = time_per_step(env, steps)
    return out


def in_worker(checkout: Path, steps: int, gem: bool) -> dict[str, float]:
    """:func:`measure_once` in a fresh process that imports ``pam_envs`` from ``checkout``."""
    environment = {
        **os.environ,
        "PYTHONPATH": f"{checkout}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "OPENBLAS_NUM_THREADS": "1",
    }
    command = [sys.executable, __file__, "--worker", "--steps", str(steps), *(["--gem"] if gem else [])]
    result = subprocess.run(command, cwd=checkout, env=environment, capture_output=True, text=True, check=True)
    return json.loads(result.stdout.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--gem", action="store_true", help="include gym-electric-motor's DC motor env if installed")
    parser.add_argument("--baseline", type=Path, help="another checkout to time in the same run, interleaved")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(measure_once(args.steps, args.gem)))
        return

    here = Path(__file__).resolve().parents[1]
    trees = {"this checkout": here, **({"baseline": args.baseline.resolve()} if args.baseline else {})}
    samples: dict[str, dict[str, list[float]]] = {tree: {} for tree in trees}
    for repeat in range(args.repeats):
        # Alternate which checkout goes first, so that neither gets a systematically quieter slot.
        for tree, path in list(trees.items())[:: 1 if repeat % 2 == 0 else -1]:
            for name, seconds in in_worker(path, args.steps, args.gem).items():
                samples[tree].setdefault(name, []).append(seconds)
    medians = {tree: {name: statistics.median(values) for name, values in by_case.items()} for tree, by_case in samples.items()}

    print(
        f"median of {args.repeats} runs x {args.steps} steps, us/step"
        + (f"; baseline {trees['baseline']}" if args.baseline else "")
    )
    header = f"{'env':48s} {'this':>9s} {'vs minimal':>10s}" + (f" {'baseline':>9s} {'this/base':>9s}" if args.baseline else "")
    print(header)
    floor = None
    for name, seconds in medians["this checkout"].items():
        if name.startswith("minimal"):
            floor = seconds
        line = f"{name:48s} {seconds * 1e6:9.2f} {seconds / floor:9.2f}x" if floor else f"{name:48s} {seconds * 1e6:9.2f}"
        if args.baseline and name in medians["baseline"]:
            base = medians["baseline"][name]
            line += f" {base * 1e6:9.2f} {seconds / base:9.3f}"
        print(line)


if __name__ == "__main__":
    main()
