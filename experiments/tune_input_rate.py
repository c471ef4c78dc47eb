"""How the muscle presets' input-rate weight was chosen: mean |du/dt| against tracking, on tuning seeds only.

    python experiments/tune_input_rate.py            # prints the table, draws docs/input_rate_tuning.png
    python experiments/tune_input_rate.py --before-after   # the chosen weight against none on the evaluation seeds 0-9

Each weight ``R_delta`` (on ``(u_k - u_{k-1})^2``, 1/V^2) runs MPC on
PAM-v0 and Koopman MPC on PAMNonlinear-v0 over EMG references of seeds
100-104, which no evaluation uses (the evaluator's seeds start at 0),
simulated afresh (``"emg-fresh"``, as agents train): not segments of the
pool the evaluator's ``"emg"`` episodes come from. The
rule: the largest weight whose mean NRMSE stays within 20 % of the
least weighted one (no weight for MPC, 0.001 for Koopman MPC, which needs one). PAMParams' ``tuning.mpc.input_rate`` and Koopman MPC's
``MOVE_WEIGHT`` hold the chosen values.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np

import pam_envs  # noqa: F401  (registers the envs)
from controllers import AdaptiveMPCPolicy, KoopmanMPCPolicy, MPCPolicy, ScheduledMPCPolicy
from controllers.agents import koopman_model_path
from pam_envs.evaluation import rollout, score

ROOT = Path(__file__).resolve().parents[1]

SEEDS = range(100, 105)
TOLERANCE = 1.20  # NRMSE may grow by 20 %
CASES = {
    "MPC on PAM-v0": ("PAM-v0", lambda env, w: MPCPolicy.from_env(env, r_delta=w), [0.0, 0.01, 0.03, 0.06, 0.1, 0.2, 0.3, 1.0]),
    "Koopman MPC on PAMNonlinear-v0": (
        "PAMNonlinear-v0",
        lambda env, w: KoopmanMPCPolicy.from_env(env, koopman_model_path("PAMNonlinear-v0", ROOT), r_delta=w),
        [0.001, 0.01, 0.04, 0.1, 0.2, 0.3, 1.0],  # its only input weight: it cannot be 0
    ),
}


def means(env: gym.Env, policy, seeds: range) -> tuple[float, float]:
    """Mean NRMSE [%] and mean |du/dt| [V/s] of a policy over episodes."""
    scores = [score(rollout(env, policy, seed=seed)) for seed in seeds]
    return float(np.mean([s["nrmse_pct"] for s in scores])), float(np.mean([s["mean_abs_input_rate"] for s in scores]))


def measure(env_id: str, build, weight: float) -> tuple[float, float]:
    """Mean NRMSE [%] and mean |du/dt| [V/s] over the tuning seeds."""
    env = gym.make(env_id, reference="emg-fresh")
    return means(env, build(env, weight), SEEDS)


# README's before-and-after table: the evaluator's own "emg" episodes, seeds 0-9.
EVALUATION_SEEDS = range(10)
BEFORE_AFTER = {
    "PAM-v0, `mpc`": ("PAM-v0", lambda env, **w: MPCPolicy.from_env(env, **w)),
    "PAMNonlinear-v0, `mpc-of`": ("PAMNonlinear-v0", lambda env, **w: MPCPolicy.from_env(env, offset_free=True, **w)),
    "PAMNonlinear-v0, `adaptive-mpc`": ("PAMNonlinear-v0", lambda env, **w: AdaptiveMPCPolicy.from_env(env, **w)),
    "PAMNonlinear-v0, `scheduled-mpc`": ("PAMNonlinear-v0", lambda env, **w: ScheduledMPCPolicy.from_env(env, **w)),
}


def before_after() -> None:
    """NRMSE and mean |du/dt| with R_delta = 0 and with the preset's, on the evaluator's EMG episodes 0-9."""
    print("| EMG, 10 seeds | NRMSE %, R_delta = 0 | NRMSE %, preset | mean |du/dt|, R_delta = 0 | mean |du/dt|, preset |")
    print("|---|---|---|---|---|")
    for label, (env_id, build) in BEFORE_AFTER.items():
        env = gym.make(env_id, reference="emg")
        (n0, r0), (n1, r1) = (means(env, build(env, **overrides), EVALUATION_SEEDS) for overrides in ({"r_delta": 0.0}, {}))
        print(f"| {label} | {n0:.2f} | {n1:.2f} | {r0:.0f} V/s | {r1:.0f} V/s |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before-after", action="store_true", help="print README's table on the evaluation seeds instead")
    if parser.parse_args().before_after:
        before_after()
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(CASES), figsize=(11, 4), constrained_layout=True)
    for ax, (label, (env_id, build, weights)) in zip(axes, CASES.items()):
        rows = [(w, *measure(env_id, build, w)) for w in weights]
        base = rows[0][1]
        chosen = max(w for w, nrmse, _ in rows if nrmse <= TOLERANCE * base)
        print(f"\n{label} (seeds {SEEDS.start}-{SEEDS.stop - 1}, EMG): chosen R_delta = {chosen}")
        print(f"{'R_delta':>8} {'NRMSE %':>8} {'|du/dt| V/s':>12}")
        for w, nrmse, rate in rows:
            print(f"{w:>8g} {nrmse:>8.3f} {rate:>12.1f}{'  <- chosen' if w == chosen else ''}")
        rates, nrmses = [r[2] for r in rows], [r[1] for r in rows]
        ax.plot(rates, nrmses, "o-")
        for w, nrmse, rate in rows:
            ax.annotate(f"{w:g}", (rate, nrmse), textcoords="offset points", xytext=(4, 4), fontsize=8)
        ax.axhline(TOLERANCE * base, color="grey", linestyle="--", linewidth=0.8, label="NRMSE + 20 %")
        ax.set(title=f"{label}\nchosen R_delta = {chosen:g}", xlabel="mean |du/dt| [V/s]", ylabel="NRMSE [%]")
        ax.legend()
    path = ROOT / "docs" / "input_rate_tuning.png"
    figure.savefig(path, dpi=120)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
