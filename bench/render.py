"""Rendering cost per frame: the env's in-place figure against a new figure per frame, in one run.

    python -m bench.render [--frames 1000]

One episode per env with ``render_mode="rgb_array"``, a frame after every
step: ``env.render()`` (one :class:`~pam_envs.evaluation.plots.EpisodeView`
per env, only the traces redrawn) beside ``draw_episode`` (a new figure laid
out for every frame, what ``render()`` did before) on the same history, for
every 25th frame. Prints medians and the time to film the episode. Not a
test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import pam_envs  # noqa: F401  (registers the ids)
from pam_envs.evaluation.plots import draw_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000, help="frames per env (steps, at most the episode's)")
    args = parser.parse_args()
    print(f"{'env':12s} {'frames':>6s} {'in place ms':>12s} {'new figure ms':>14s} {'episode filmed s':>17s}")
    for env_id in ("DCMotor-v0", "PAM-v0"):
        env = gym.make(env_id, render_mode="rgb_array")
        core = env.unwrapped
        env.reset(seed=0)
        in_place, fresh = [], []
        for frame in range(min(args.frames, core.episode_steps)):
            env.step(np.full(env.action_space.shape, 0.3 if frame % 200 < 100 else -0.3, dtype=np.float32))
            began = time.perf_counter()
            env.render()
            in_place.append(time.perf_counter() - began)
            if frame % 25 == 0:
                began = time.perf_counter()
                draw_episode(core.history, core.plant, core.limits, duration=core.duration, output_range=core.reference_range)
                fresh.append(time.perf_counter() - began)
        print(
            f"{env_id:12s} {len(in_place):6d} {1e3 * np.median(in_place):12.2f} {1e3 * np.median(fresh):14.1f} {sum(in_place):17.2f}"
        )


if __name__ == "__main__":
    main()
