"""End-of-hold errors of every MPC on the muscles under force disturbances and a stiffness off by 30 %.

    python experiments/offset_free_holds.py          # prints the README's table (about 3 minutes on one core)

Each cell: the ``steps`` reference (five held levels in 20 s), a constant
30 N or the stepped ``"steps"`` force disturbance, and the simulated
stiffness (PAM-v0's ``stiffness``, PAMNonlinear-v0's return ``spring``)
times 0.7 or 1.3; the controllers keep the nominal model. Printed: the
worst end-of-hold error over the cells and seeds (% of the step that began
the hold) and the largest excess over any state bound. The 0.5 % claim
is asserted by ``tests/test_disturbance_models.py`` (seed 0).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools

import gymnasium as gym

import pam_envs  # noqa: F401  (registers the envs)
from controllers import make_policy
from pam_envs import PAMNonlinearParams, PAMParams
from pam_envs.evaluation import hold_errors, rollout

SEEDS = range(3)
MUSCLES = {
    "PAM-v0": (PAMParams(), "stiffness", ["mpc", "mpc-of", "mpc-of:output", "lqr-of"]),
    "PAMNonlinear-v0": (
        PAMNonlinearParams(),
        "spring",
        [
            "mpc",
            "mpc-of",
            "adaptive-mpc",
            "adaptive-mpc-of",
            "scheduled-mpc",
            "scheduled-mpc-of",
            "koopman-mpc",
            "koopman-mpc-of",
        ],
    ),
}


def main(argv: list[str] | None = None) -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(argv)
    print("| env | controller | worst end-of-hold error, % of step | largest bound excess |")
    print("|---|---|---|---|")
    for env_id, (params, stiffness, specs) in MUSCLES.items():
        worst = {spec: (0.0, 0.0) for spec in specs}
        for factor, disturbance in itertools.product((0.7, 1.3), (30.0, "steps")):
            simulated = dataclasses.replace(params, **{stiffness: factor * getattr(params, stiffness)})
            env = gym.make(env_id, reference="steps", disturbance=disturbance, duration=20.0, simulated_params=simulated)
            for spec in specs:
                policy = make_policy(spec, env)
                for seed in SEEDS:
                    episode = rollout(env, policy, seed=seed)
                    error = hold_errors(episode)["hold_error_pct"]
                    excess = max(float(v.max() / episode.violation_scale[n]) for n, v in episode.violations.items())
                    worst[spec] = (max(worst[spec][0], error), max(worst[spec][1], excess))
        for spec, (error, excess) in worst.items():
            print(f"| {env_id} | `{spec}` | {error:.3g} | {100 * excess:.2g} % of the bound |")


if __name__ == "__main__":
    main()
