"""The elbow (PAMExo-v0) on the patient's EMG intent at impairments 0, 0.5 and 1: the tracking table and an episode's figure.

    python experiments/exo_tracking.py [--seeds 20] [--workers 2] [--settings none delay]   # about 25 CPU minutes
    python experiments/exo_tracking.py --controllers --agents agents/PAMExo-v0/sbx-sac-seeds agents/PAMExo-v0/ppo-seeds

Every controller on the same ``--seeds`` episodes (seeds from 0) of the ``emg`` scenario (the angle the patient
intends, from a flexor and an extensor EMG channel), once per impairment of the patient (0 a passive arm, 0.5,
1 healthy), whose torque from the same EMG acts on the joint unmeasured, and once per information setting of the
benchmark (``--settings``): ``none`` (the next sample of the intent, P=1) and ``delay`` (the preview of the EMG
chain's 60 ms electromechanical delay, P=7). Written to ``--output`` (``docs/exo`` by default): ``episodes.csv``
(a row per setting x impairment x controller x seed: NRMSE, mean error, violating steps per constraint),
``tracking.md`` (per setting, mean NRMSE with its 95 % bootstrap interval, the paired difference from MPC with its
interval, violating steps), and ``episode.png`` and ``episode_delay.png`` (one episode at impairment 0.5 per
setting: angle and intent, the two pressures, the patient's and the exoskeleton's torques).

``--agents``: seed-group folders of ``train.py seeds`` (``FOLDER/seed-*/model.zip``), each agent on the same
episodes in the setting of the preview it was trained with (``args.json``); a group's row is the mean over its
training seeds of each seed's mean NRMSE, with Student's t 95 % interval over the training seeds. Rows already in
``episodes.csv`` for controllers or agents not run again are kept, so agents can be added to a finished table.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CONTROLLERS = ("lqr", "mpc", "robust-mpc", "mpc-of", "adaptive-mpc", "adaptive-mpc-of")
IMPAIRMENTS = (0.0, 0.5, 1.0)
CONSTRAINTS = ("angle", "speed", "flexor_pressure", "extensor_pressure", "interaction_torque")
SETTINGS = ("none", "delay")
"""The benchmark's information settings (``pam_envs.evaluation.benchmark.SETTINGS``)."""


def make_env(impairment: float, **kwargs: Any) -> Any:
    """PAMExo-v0 with a patient of this impairment (the other patient and plant values the defaults)."""
    import gymnasium as gym

    from pam_envs import ExoParams, Patient

    return gym.make("PAMExo-v0", params=ExoParams(patient=Patient(impairment=impairment)), **kwargs)


def preview_of(setting: str) -> int:
    """The reference preview of a benchmark setting on the elbow (1 or 7 steps)."""
    from pam_envs.evaluation.benchmark import preview_steps

    return preview_steps("PAMExo-v0", setting)


def episode_row(job: tuple[str, float, str, int]) -> dict[str, Any]:
    """One episode's row (in a worker)."""
    import pam_envs  # noqa: F401
    from controllers import make_policy
    from pam_envs.evaluation import rollout
    from pam_envs.evaluation.metrics import score

    setting, impairment, controller, seed = job
    env = make_env(impairment, reference_preview=preview_of(setting))
    episode = rollout(env, make_policy(controller, env, root=ROOT), seed)
    metrics = score(episode)
    error = np.asarray(episode.output)[1:, 0] - np.asarray(episode.reference)[1:, 0]
    row = {
        "setting": setting,
        "impairment": impairment,
        "controller": controller,
        "seed": seed,
        "nrmse_pct": metrics["nrmse_pct"],
        "mean_error_deg": float(np.degrees(error.mean())),
    }
    row.update({f"{c}.violating_steps": metrics[f"{c}.violating_steps"] for c in CONSTRAINTS})
    return row


def violated(rows: list[dict[str, Any]], constraints: tuple[str, ...] = CONSTRAINTS) -> str:
    """The violating steps of some rows per constraint, the constraints with any ("speed 12, ..."), or "" for none."""
    totals = {c: sum(r[f"{c}.violating_steps"] for r in rows) for c in constraints}
    return ", ".join(f"{c} {n:.0f}" for c, n in totals.items() if n > 0)


def group_of(controller: str) -> str:
    """An agent's seed group (``sb3:FOLDER/seed-k/model.zip`` -> ``FOLDER``), or the controller's name."""
    if controller.startswith("sb3:"):
        return Path(controller.removeprefix("sb3:")).parent.parent.as_posix()
    return controller


def paired_difference(rows: list[dict[str, Any]], controller: str, baseline: str) -> tuple[float, float, float]:
    """Mean NRMSE of ``controller`` minus ``baseline``'s on the same seeds, with its 95 % bootstrap interval.

    ``rows`` are those of one setting and impairment.
    """
    from pam_envs.evaluation.metrics import summarize

    base = {r["seed"]: r["nrmse_pct"] for r in rows if r["controller"] == baseline}
    own = sorted((r for r in rows if r["controller"] == controller and r["seed"] in base), key=lambda r: r["seed"])
    return summarize([r["nrmse_pct"] - base[r["seed"]] for r in own])


def table(rows: list[dict[str, Any]], seeds: int) -> str:
    """The Markdown tables, one per setting: per impairment and controller, NRMSE, the gain on MPC, violating steps."""
    from pam_envs.evaluation.metrics import summarize, t_interval

    lines: list[str] = []
    for setting in (s for s in SETTINGS if any(r["setting"] == s for r in rows)):
        if lines:
            lines.append("")
        lines += [
            f"Setting `{setting}` (P={preview_of(setting)}):",
            "",
            f"| impairment | controller | NRMSE % [95 % CI] | minus MPC's, paired [95 % CI] | mean error [deg] | violating steps (of {seeds} x 1000) |",
            "|---|---|---|---|---|---|",
        ]
        for impairment in sorted({r["impairment"] for r in rows if r["setting"] == setting}):
            mine = [r for r in rows if (r["setting"], r["impairment"]) == (setting, impairment)]
            controllers = [c for c in CONTROLLERS if any(r["controller"] == c for r in mine)]
            agent_lines = []
            for group in sorted({group_of(r["controller"]) for r in mine if r["controller"].startswith("sb3:")}):
                own = [r for r in mine if group_of(r["controller"]) == group]
                agents = sorted({r["controller"] for r in own})
                per_seed = [float(np.mean([r["nrmse_pct"] for r in own if r["controller"] == a])) for a in agents]
                low, high = t_interval(per_seed)
                violations = violated(own)
                agent_lines.append(
                    f"| {impairment:g} | {group} ({len(agents)} training seeds) | {np.mean(per_seed):.2f} [{float(low):.2f}, {float(high):.2f}] (t over seeds) "
                    f"| - | {float(np.mean([r['mean_error_deg'] for r in own])):+.2f} | {violations or 'none'} (of {len(agents)} x {seeds} x 1000) |"
                )
            has_mpc = "mpc" in controllers
            for controller in controllers:
                own = sorted((r for r in mine if r["controller"] == controller), key=lambda r: r["seed"])
                mean, low, high = summarize([r["nrmse_pct"] for r in own])
                paired = "-"
                if controller != "mpc" and has_mpc:
                    d_mean, d_low, d_high = paired_difference(mine, controller, "mpc")
                    paired = f"{d_mean:+.3f} [{d_low:+.3f}, {d_high:+.3f}]"
                bias = float(np.mean([r["mean_error_deg"] for r in own]))
                violations = violated(own)
                lines.append(
                    f"| {impairment:g} | {controller} | {mean:.2f} [{low:.2f}, {high:.2f}] | {paired} | {bias:+.2f} | {violations or 'none'} |"
                )
            lines += agent_lines
    return "\n".join(lines) + "\n"


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of an ``episodes.csv`` (a file from before the settings is setting ``none``)."""
    with open(path, newline="") as stream:
        rows: list[dict[str, Any]] = [
            {k: (v if k in ("controller", "setting") else float(v)) for k, v in r.items()} for r in csv.DictReader(stream)
        ]
    for r in rows:
        r["seed"] = int(r["seed"])
        r.setdefault("setting", "none")
        if r["controller"].startswith("sb3:/"):  # written by a build that named agents by their absolute path
            r["controller"] = "sb3:agents/" + r["controller"].split("/agents/", 1)[1]
    return rows


def agent_setting(model: Path) -> str:
    """The setting whose preview an agent was trained with (its ``args.json``)."""
    preview = json.loads((model.parent / "args.json").read_text()).get("preview", 1)
    for setting in SETTINGS:
        if preview_of(setting) == preview:
            return setting
    raise SystemExit(f"{model}: trained with a preview of {preview} steps, which is no setting's ({SETTINGS})")


def figure(path: Path, setting: str = "none", seed: int = 0) -> None:
    """One episode at impairment 0.5 with MPC and offset-free MPC in a setting: angle, pressures, torques."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from controllers import make_policy

    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for controller, colour in (("mpc", "tab:blue"), ("mpc-of", "tab:orange")):
        env = make_env(0.5, reference_preview=preview_of(setting))
        observation, _ = env.reset(seed=seed)
        policy = make_policy(controller, env, root=ROOT)
        episode_start = np.array([True])
        state = None
        log: dict[str, list[float]] = {k: [] for k in ("t", "angle", "reference", "flexor", "extensor", "patient", "exo")}
        done = False
        while not done:
            action, state = policy.predict(observation, state=state, episode_start=episode_start, deterministic=True)
            episode_start = np.array([False])
            observation, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            log["t"].append(info["time"])
            log["angle"].append(np.degrees(info["state"][0]))
            log["reference"].append(np.degrees(info["reference"][0]))
            log["flexor"].append(info["state"][2])
            log["extensor"].append(info["state"][3])
            log["patient"].append(info["patient_torque"])
            log["exo"].append(info["interaction_torque"])
        label = {"mpc": "MPC", "mpc-of": "offset-free MPC"}[controller]
        if controller == "mpc":
            axes[0].plot(log["t"], log["reference"], "k--", lw=1, label="intended angle (EMG)")
            axes[3].plot(log["t"], log["patient"], color="tab:green", lw=1.2, label="patient's torque")
        axes[0].plot(log["t"], log["angle"], color=colour, lw=1, label=label)
        axes[1].plot(log["t"], log["flexor"], color=colour, lw=1, label=f"{label}: flexor")
        axes[2].plot(log["t"], log["extensor"], color=colour, lw=1, label=f"{label}: extensor")
        axes[3].plot(log["t"], log["exo"], color=colour, lw=1, label=f"{label}: exoskeleton's torque")
    limits = make_env(0.5).unwrapped.limits
    for axis, ylabel in zip(axes, ("angle [deg]", "flexor pressure [bar]", "extensor pressure [bar]", "torque on the arm [N m]")):
        axis.set_ylabel(ylabel)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8, loc="upper right")
    for i, axis in ((2, axes[1]), (3, axes[2])):
        axis.axhline(limits.state_upper[i], color="r", ls=":", lw=0.8)
    axes[3].axhline(6.0, color="r", ls=":", lw=0.8)
    axes[3].axhline(-6.0, color="r", ls=":", lw=0.8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"PAMExo-v0, emg, impairment 0.5, seed {seed}, setting {setting} (P={preview_of(setting)})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--controllers", nargs="*", default=list(CONTROLLERS))
    parser.add_argument("--agents", nargs="*", default=[], help="seed-group folders (FOLDER/seed-*/model.zip)")
    parser.add_argument("--impairments", nargs="+", type=float, default=list(IMPAIRMENTS))
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=SETTINGS)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--output", default=str(ROOT / "docs" / "exo"))
    args = parser.parse_args()
    output = Path(args.output)
    output.mkdir(parents=True, exist_ok=True)
    models = [model for folder in args.agents for model in sorted((ROOT / folder).glob("seed-*/model.zip"))]
    if args.agents and not models:
        parser.error(f"no seed-*/model.zip under {args.agents}")
    runs = [(s, c) for s in args.settings for c in args.controllers]
    runs += [(agent_setting(m), f"sb3:{Path(os.path.relpath(m, ROOT)).as_posix()}") for m in models]  # make_policy's root
    jobs = [(s, i, c, seed) for s, c in runs for i in args.impairments for seed in range(args.seeds)]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(episode_row, jobs, chunksize=4))
    if (output / "episodes.csv").is_file():  # keep what is not run again
        rows = [r for r in read_rows(output / "episodes.csv") if (r["setting"], r["controller"]) not in set(runs)] + rows
    rows.sort(key=lambda r: SETTINGS.index(r["setting"]))  # stable: the settings in order, each as it was
    with open(output / "episodes.csv", "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=["setting", *(k for k in rows[-1] if k != "setting")])
        writer.writeheader()
        writer.writerows(rows)
    text = table(rows, args.seeds)
    (output / "tracking.md").write_text(text)
    print(text)
    written = [output / "episodes.csv", output / "tracking.md"]
    for setting in args.settings if args.controllers else ():
        figure(output / ("episode.png" if setting == "none" else f"episode_{setting}.png"), setting)
        written.append(output / ("episode.png" if setting == "none" else f"episode_{setting}.png"))
    print(f"written: {', '.join(map(str, written))}")


if __name__ == "__main__":
    main()
