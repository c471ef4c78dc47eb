"""How far each controller's episode cost is from the full-information optimum: J / J_oracle on the same episodes.

    python experiments/oracle_gap.py [--seeds 5] [--scenarios emg steps] [--controllers lqr mpc mpc-matched pid]
    python experiments/oracle_gap.py --preview-ms 60 --controllers mpc mpc-matched   # the EMG delay's preview

J = -sum(reward) of the env's own reward; the oracle (``controllers.mpc.oracle``) knows the plant, the whole
reference and the disturbances and minimizes that J over the episode (one QP, Clarabel). ``--preview-ms`` shows the
controllers that much of the reference ahead (``reference_preview``, rounded to whole steps of each env). Prints, per env and
scenario, each controller's median ratio with its range over the seeds. The numbers of docs/mpc-vs-rl.md's
"A bound on what is achievable".
"""

from __future__ import annotations

import argparse
import statistics

import gymnasium as gym
import numpy as np

import pam_envs  # noqa: F401  (registers the ids)
from controllers.mpc.oracle import episode_optimum
from controllers.registry import make_policy
from pam_envs.evaluation import rollout, scenario


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["DCMotor-v0", "PAM-v0"])
    parser.add_argument("--scenarios", nargs="+", default=["emg", "steps"])
    parser.add_argument("--controllers", nargs="+", default=["lqr", "mpc", "mpc-matched", "pid"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--preview-ms", type=float, default=0.0, help="reference preview the controllers see [ms] (0: none)")
    args = parser.parse_args()
    print(f"J / J_oracle, median [min, max] over seeds 0-{args.seeds - 1}, preview {args.preview_ms:g} ms")
    print(f"{'env':12s} {'scenario':9s} {'oracle J (median)':>18s} " + " ".join(f"{c:>22s}" for c in args.controllers))
    for env_id in args.envs:
        for name in args.scenarios:
            dt = gym.make(env_id).unwrapped.dt
            preview = 1 + round(args.preview_ms / 1000 / dt)  # 1: the next sample only (no preview)

            def make(env_id: str = env_id, name: str = name, preview: int = preview) -> gym.Env:
                return scenario(name).make_env(env_id, reference_preview=preview)

            oracle = [episode_optimum(make, seed).cost for seed in range(args.seeds)]
            cells = []
            for spec in args.controllers:
                ratios = []
                for seed in range(args.seeds):
                    env = make()
                    ratios.append(-float(np.sum(rollout(env, make_policy(spec, env), seed).reward)) / oracle[seed])
                cells.append(f"{statistics.median(ratios):7.2f} [{min(ratios):5.1f}, {max(ratios):6.1f}]")
            print(f"{env_id:12s} {name:9s} {statistics.median(oracle):18.4g} " + " ".join(f"{c:>22s}" for c in cells))


if __name__ == "__main__":
    main()
