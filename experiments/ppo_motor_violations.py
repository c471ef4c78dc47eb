"""Where the motor's batched PPO leaves the current bound, and what the safety filter does there: docs/ppo_motor_current.png.

    python experiments/ppo_motor_violations.py [--run runs/mpc_vs_rl/DCMotor-v0/<run>]

Reads a run of ``experiments/mpc_vs_rl.py --envs DCMotor-v0 --filtered ppo-batched-seeds`` (the latest by
default), prints per scenario how many of the batched PPO's episodes (5 seeds x 10) leave the current bound and by
how much, then replays its worst ``emg-file`` episode with MPC, the PPO agent and the same agent behind the safety
filter, and draws the speed against its reference and the current against its bound around the worst excess.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GROUP = "sb3:agents/DCMotor-v0/ppo-batched-seeds"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", help="an experiments/mpc_vs_rl.py run folder (default: the latest)")
    parser.add_argument("--figure", default=str(ROOT / "docs" / "ppo_motor_current.png"))
    args = parser.parse_args()
    runs = ROOT / "runs" / "mpc_vs_rl" / "DCMotor-v0"
    folder = Path(args.run) if args.run else max(runs.iterdir(), key=lambda p: p.stat().st_mtime)
    with open(folder / "episodes.csv", newline="") as stream:
        rows = [r for r in csv.DictReader(stream) if r["controller"].startswith(GROUP)]
    for scenario in ("emg", "emg-file"):
        mine = [r for r in rows if r["scenario"] == scenario]
        steps = [float(r["current.violating_steps"]) for r in mine]
        peaks = [float(r["current.peak"]) for r in mine if float(r["current.violating_steps"]) > 0]
        print(
            f"{scenario}: {sum(s > 0 for s in steps)} of {len(mine)} episodes leave the current bound, "
            f"{sum(steps):.0f} steps in all (of {2000 * len(mine)}); worst excess {max(peaks, default=0.0):.3g} "
            "(current.peak, the metric's units)"
        )
    worst = max((r for r in rows if r["scenario"] == "emg-file"), key=lambda r: float(r["current.violating_steps"]))
    agent, seed = worst["controller"], int(worst["seed"])
    print(f"worst emg-file episode: {agent}, episode seed {seed}, {worst['current.violating_steps']} steps over the bound")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from controllers.registry import make_policy
    from pam_envs.evaluation import rollout, scenario

    episodes = {}
    for label, spec in (("MPC", "mpc"), ("PPO (batched)", agent), ("PPO behind the safety filter", f"filtered:{agent}")):
        env = scenario("emg-file").make_env("DCMotor-v0")
        episodes[label] = rollout(env, make_policy(spec, env, root=ROOT), seed)
    ppo = episodes["PPO (batched)"]
    over = np.flatnonzero(ppo.violations["current"] > 0)
    centre = int(over[np.argmax(ppo.violations["current"][over])]) if over.size else len(ppo.time) // 2
    window = slice(max(0, centre - 150), min(len(ppo.time), centre + 150))
    limits = ppo.limits
    assert limits is not None
    index = list(limits.state_names).index("current")
    fig, (speed, current) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, layout="constrained")
    t = ppo.time[window]
    speed.plot(t, ppo.reference[window, 0], color="black", linewidth=1.2, label="reference")
    for (label, episode), color in zip(episodes.items(), ("tab:blue", "tab:orange", "tab:green")):
        speed.plot(t, episode.output[window, 0], color=color, label=label)
        current.plot(t, episode.state[window, index], color=color, label=label)
    for bound in (limits.state_lower[index], limits.state_upper[index]):
        if np.isfinite(bound):
            current.axhline(float(bound), color="red", linestyle="--", linewidth=1, label="current bound")
    speed.set_ylabel(f"speed [{ppo.units.get('speed', 'rad/s')}]")
    current.set_ylabel("current [A]")
    current.set_xlabel("time [s]")
    speed.set_title(f"DCMotor-v0, emg-file, episode seed {seed}: {agent.removeprefix('sb3:agents/DCMotor-v0/')}")
    speed.legend(fontsize="small")
    fig.savefig(args.figure, dpi=110)
    print(f"figure in {args.figure}")


if __name__ == "__main__":
    main()
