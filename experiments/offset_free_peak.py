"""How far offset-free MPC goes past the DC motor's 96 A under load steps, on seeds no test or table used before.

    python experiments/offset_free_peak.py           # prints the README's lines (about 20 s on one core)

The ``steps`` reference with the stepped load torque (``--disturbance steps``),
seeds 9100-9119 (the issue's 9000-9019 gave 96.031 A): per controller the
largest |current|, the episodes and steps past 96 A by more than the
evaluator's counting tolerance. A load step lands between two samples and the
estimate needs a few to see it, so the plan's current bound holds for the
estimated, not the true, current; ``MPCSettings(backoff=1)`` tightens the
bound by one standard deviation of the estimate's error.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import pam_envs  # noqa: F401  (registers the envs)
from controllers import MPCPolicy
from pam_envs.evaluation import SCENARIOS, rollout, violation_tolerances

SEEDS = range(9100, 9120)
CONTROLLERS = {
    "mpc-of": {},
    "mpc-of, backoff=1": {"backoff": 1.0},
}


def main(argv: list[str] | None = None) -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(argv)
    env = SCENARIOS["steps"].make_env("DCMotor-v0", disturbance="steps")
    bound = float(env.unwrapped.limits.state_upper[0])
    tolerance = violation_tolerances(env.unwrapped.limits, env.unwrapped.dt)["current"]
    print(f"DCMotor-v0, steps reference, stepped load torque, seeds {SEEDS.start}-{SEEDS.stop - 1}; "
          f"counting tolerance {tolerance:.1e} A")  # fmt: skip
    for name, settings in CONTROLLERS.items():
        peaks, episodes, steps = [], 0, 0
        for seed in SEEDS:
            episode = rollout(env, MPCPolicy.from_env(env, offset_free=True, **settings), seed)
            current = np.abs(episode.state[:, 0])
            over = current > bound + tolerance
            peaks.append(current.max())
            episodes += int(over.any())
            steps += int(over.sum())
        print(f"{name:20s} peak {max(peaks):.4f} A ({100 * (max(peaks) / bound - 1):+.3f} %), "
              f"{episodes} of {len(SEEDS)} episodes and {steps} steps over {bound:g} A")  # fmt: skip


if __name__ == "__main__":
    gym.logger.min_level = 40
    main()
