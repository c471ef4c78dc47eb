"""The README's MPC-vs-RL table: MPC, LQR and every trained algorithm's training seeds, on the same EMG episodes.

    python experiments/mpc_vs_rl.py [--seeds 10] [--workers 2] [--envs PAMNonlinear-v0] [--filtered ppo-batched-seeds]
                                    [--groups agents/PAMNonlinear-v0/search/ppo-batched-seeds]

Per env, ``evaluate.py`` scores ``mpc``, ``lqr`` (on ``PAMNonlinear-v0`` also
``mpc-of``, ``adaptive-mpc`` and ``koopman-mpc``) and each ``agents/<env>/<algo>-seeds``
folder (``experiments/rl_runs.sh seeds``) on the ``emg`` and ``emg-file`` scenarios
with 10 episode seeds. An algorithm's row is the mean over its training
seeds of each seed's mean over the 10 episodes, with the 95 % t interval
across training seeds; MPC's and LQR's intervals are over the episodes
(bootstrap). Prints the Markdown table and writes the runs to
``runs/mpc_vs_rl/``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # evaluate.py is a script at the root, not a module of the package

import evaluate  # noqa: E402

ENVS = ("DCMotor-v0", "PAM-v0", "PAMNonlinear-v0")
SCENARIOS = ("emg", "emg-file")
NONLINEAR_MPC = {"mpc-of": "offset-free MPC", "adaptive-mpc": "adaptive MPC", "koopman-mpc": "Koopman MPC"}
"""On the nonlinear muscle the 3 bar MPC is not the best MPC: the nonlinear section's variants are scored beside it."""


def groups(env_id: str) -> dict[str, str]:
    """Algorithm label -> its training-seed folder's spec, for the folders that hold seeds trained without preview.

    The table is the comparison at one step of preview, the evaluator's default (a preview group is the
    benchmark's, ``docs/benchmark.md``). A group trained behind the safety filter is scored behind it.
    """
    out = {}
    for folder in sorted((ROOT / "agents" / env_id).glob("*-seeds")):
        trained = sorted(folder.glob("seed-*/args.json"))
        if not any(folder.glob("seed-*/model.zip")):
            continue
        run = json.loads(trained[0].read_text())
        if run.get("preview", 1) != 1:
            continue
        label, spec = folder.name.removesuffix("-seeds").upper(), f"sb3:{folder.relative_to(ROOT).as_posix()}"
        if run.get("safety_filter"):  # trained behind the filter: it is meant to run behind it
            out[f"{label}, trained and run behind the safety filter"] = f"filtered:{spec}"
        else:
            out[label] = spec
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--envs", nargs="+", choices=ENVS, default=list(ENVS), help="envs to score (default: all three)")
    parser.add_argument(
        "--filtered", nargs="*", default=[], metavar="GROUP", help="also score these seed folders behind the safety filter"
    )
    parser.add_argument(
        "--groups", nargs="*", default=[], metavar="FOLDER", help="more seed folders to score, each on the env it trained on"
    )
    args = parser.parse_args()
    lines = [
        "| env, scenario | policy | NRMSE % [95 % interval] | / MPC's | steps violating a bound % | predict us |",
        "|---|---|---|---|---|---|",
    ]
    for env_id in args.envs:
        agents = groups(env_id)
        for folder in (Path(f).resolve() for f in args.groups):
            if json.loads(next(folder.glob("seed-*/args.json")).read_text())["env"] == env_id:
                label = folder.relative_to(ROOT).as_posix().split("/", 2)[2].removesuffix("-seeds").upper()
                agents[label] = f"sb3:{folder.as_posix()}"
        if not agents:
            continue
        for name in args.filtered:
            spec = agents.get(name.removesuffix("-seeds").upper())
            if spec is not None:
                agents[f"{name.removesuffix('-seeds').upper()}, safety filter"] = f"filtered:{spec}"
        extra = NONLINEAR_MPC if env_id == "PAMNonlinear-v0" else {}
        output = ROOT / "runs" / "mpc_vs_rl" / env_id
        evaluate.main([
            "--envs", env_id, "--scenarios", *SCENARIOS, "--controllers", "mpc", "lqr", *extra, *agents.values(),
            "--seeds", str(args.seeds), "--workers", str(args.workers), "--no-agents", "--no-plots", "--output", str(output),
        ])  # fmt: skip
        folder = max(output.iterdir(), key=lambda p: p.stat().st_mtime)
        with open(folder / "summary.csv", newline="") as stream:
            summary = {(r["scenario"], r["controller"], r["metric"]): r for r in csv.DictReader(stream)}
        for scenario in SCENARIOS:
            mpc = float(summary[(scenario, "mpc", "nrmse_pct")]["mean"])
            named = (
                ("MPC", "mpc"),
                *((v, k) for k, v in extra.items()),
                ("LQR", "lqr"),
                *((f"{k} ({v})", v) for k, v in agents.items()),
            )
            for label, spec in named:
                row = summary[(scenario, spec, "nrmse_pct")]
                n = f", {row['n']} training seed{'' if row['n'] == '1' else 's'}" if row["over"] == "training seeds" else ""
                fractions = [
                    float(r["mean"])
                    for (s, c, m), r in summary.items()
                    if (s, c) == (scenario, spec) and m.endswith(".violation_fraction")
                ]
                predict = float(summary[(scenario, spec, "predict_mean")]["mean"]) * 1e6
                name = label.split(" (")[0] + n
                lines.append(
                    f"| {env_id}, {scenario} | {name} | {float(row['mean']):.2f} [{float(row['ci_low']):.2f}, {float(row['ci_high']):.2f}] "
                    f"| {float(row['mean']) / mpc:.2f} | {100 * max(fractions, default=0.0):.2f} | {predict:.0f} |"
                )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
