"""Robust MPC on the elbow (PAMExo-v0) with a wrong bound on the patient's torque: what an under- or over-estimate costs.

    python experiments/exo_bound.py [--seeds 20] [--workers 2] [--factors 0 0.25 0.5 0.75 1 1.5 2]   # about a minute

``robust-mpc`` tightens the state bounds for the env's bound on the patient's torque,
``Patient.torque_bound`` at the speed limit (``ExoParams.disturbance_bound``). A clinic would
set that bound from an assessment, which can be wrong. Here MPC runs with ``--factors`` times
the true bound (0: plain MPC), on the same ``--seeds`` episodes (seeds from 0) of the ``emg``
scenario per ``--impairments``, in the benchmark's ``delay`` setting (P=7), where plain MPC
leaves the speed bound. Written to ``--output`` (``docs/exo`` by default): ``bound.csv`` (a row
per impairment x factor x seed: the bound in N m, NRMSE, violating steps per constraint),
``bound.md`` (per impairment and factor: the bound, the mean NRMSE with its 95 % bootstrap
interval, the steps and episodes over the speed bound, the steps leaving another bound) and
``bound.png`` (NRMSE and the speed bound's steps against the factor).
"""

from __future__ import annotations

import argparse
import csv
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from exo_tracking import CONSTRAINTS, make_env, preview_of, violated  # noqa: E402

FACTORS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0)
IMPAIRMENTS = (0.5, 1.0)
SETTING = "delay"


def episode_row(job: tuple[float, float, int]) -> dict[str, Any]:
    """One episode's row (in a worker): MPC tightened for ``factor`` times the patient's true torque bound."""
    import pam_envs  # noqa: F401
    from controllers import MPCPolicy
    from pam_envs.evaluation import rollout
    from pam_envs.evaluation.metrics import score

    impairment, factor, seed = job
    env = make_env(impairment, reference_preview=preview_of(SETTING))
    bound = factor * env.unwrapped.params.disturbance_bound[0]
    metrics = score(rollout(env, MPCPolicy.from_env(env, disturbance_bound=bound), seed))
    row = {"impairment": impairment, "factor": factor, "bound_nm": bound, "seed": seed, "nrmse_pct": metrics["nrmse_pct"]}
    row.update({f"{c}.violating_steps": metrics[f"{c}.violating_steps"] for c in CONSTRAINTS})
    return row


OTHERS = tuple(c for c in CONSTRAINTS if c != "speed")
"""The bounds other than the speed's (the tightening is for the speed's)."""


def speed_steps(row: dict[str, Any]) -> float:
    """Steps of one episode over the speed bound."""
    return float(row["speed.violating_steps"])


def table(rows: list[dict[str, Any]], seeds: int) -> str:
    """The Markdown table: per impairment and factor, the bound, NRMSE and the steps leaving the speed and other bounds."""
    from pam_envs.evaluation.metrics import summarize

    lines = [
        f"| impairment | bound / true bound | bound [N m] | NRMSE % [95 % CI] | steps over the speed bound (episodes), of {seeds} x 1000 | steps leaving another bound |",
        "|---|---|---|---|---|---|",
    ]
    for impairment in sorted({r["impairment"] for r in rows}):
        for factor in sorted({r["factor"] for r in rows if r["impairment"] == impairment}):
            own = [r for r in rows if (r["impairment"], r["factor"]) == (impairment, factor)]
            mean, low, high = summarize([r["nrmse_pct"] for r in own])
            speed = [speed_steps(r) for r in own]
            other = violated(own, OTHERS) or "none"
            lines.append(
                f"| {impairment:g} | {factor:g}{' (plain MPC)' if factor == 0 else ''} | {own[0]['bound_nm']:.2f} "
                f"| {mean:.2f} [{low:.2f}, {high:.2f}] | {sum(speed):.0f} ({sum(s > 0 for s in speed)}) | {other} |"
            )
    return "\n".join(lines) + "\n"


def figure(rows: list[dict[str, Any]], path: Path) -> None:
    """NRMSE and violating steps against the factor, one line per impairment."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    for impairment in sorted({r["impairment"] for r in rows}):
        factors = sorted({r["factor"] for r in rows if r["impairment"] == impairment})
        own = [[r for r in rows if (r["impairment"], r["factor"]) == (impairment, f)] for f in factors]
        left.plot(factors, [np.mean([r["nrmse_pct"] for r in o]) for o in own], marker="o", label=f"impairment {impairment:g}")
        right.plot(factors, [sum(speed_steps(r) for r in o) for o in own], marker="o", label=f"impairment {impairment:g}")
    for ax in (left, right):
        ax.axvline(1.0, color="black", linestyle=":", linewidth=1)
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("bound MPC tightens for / the patient's true torque bound")
        ax.legend(fontsize=8)
    left.set_ylabel("mean NRMSE %")
    right.set_ylabel(f"steps over the speed bound (of {len({r['seed'] for r in rows})} x 1000)")
    fig.suptitle("Robust MPC on the elbow with a wrong torque bound (setting delay, P=7): 0 is plain MPC", fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--factors", nargs="+", type=float, default=list(FACTORS))
    parser.add_argument("--impairments", nargs="+", type=float, default=list(IMPAIRMENTS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--output", default=str(ROOT / "docs" / "exo"))
    args = parser.parse_args()
    if any(not (np.isfinite(f) and f >= 0) for f in args.factors):
        parser.error(f"--factors must be finite and >= 0 (0 is plain MPC), got {args.factors}")
    output = Path(args.output)
    output.mkdir(parents=True, exist_ok=True)
    jobs = [(i, f, seed) for i in args.impairments for f in args.factors for seed in range(args.seeds)]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(episode_row, jobs, chunksize=4))
    with open(output / "bound.csv", "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    text = table(rows, args.seeds)
    (output / "bound.md").write_text(text)
    figure(rows, output / "bound.png")
    print(text)
    print(f"written: {output / 'bound.csv'}, {output / 'bound.md'}, {output / 'bound.png'}")


if __name__ == "__main__":
    main()
