"""Trainers side by side on the envs: steps per CPU second and evaluation NRMSE at equal step budgets.

    python -m bench.trainers [--envs DCMotor-v0] [--trainers sb3-sac sbx-sac ...] [--seeds 0 1 2]
                             [--budgets 25000 50000 100000] [--workers 2] [--output bench/results/trainers.csv]

Trainers: Stable-Baselines3's SAC, TD3 and PPO (``sb3-*``), SBX's SAC, TQC and CrossQ (``sbx-*``, Stable-Baselines3 on
JAX: ``pip install sbx-rl``), and SB3's PPO on the native batched env with 16 sub-envs (``sb3-ppo-batched``, also
scored at 300k and 1M steps: :data:`LONGER`). Every
trainer learns on the envs train.py trains on (simulated EMG made afresh, VecNormalize as the zoo files say) with
the zoo files' settings for its algorithm (TQC and SBX's SAC take SAC's; CrossQ its own networks and no target
network, with SAC's discount, learning rate and learning starts, a 64x64 actor and a 256x256 critic: the paper's
2048-wide critic trains at about 24 steps per CPU second here), one process per run, one thread per library
(torch, BLAS and XLA). At each budget the agent is scored as train.py's evaluations score it (the project's NRMSE on
the fixed ``EVAL_SEEDS`` episodes, deterministic actions). CPU seconds count ``learn`` only (not the evaluations)
and every thread of the process.

Each finished run appends its rows to ``--output`` at once; run again, the bench skips the runs already there, so a
long comparison can span several sessions. Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
TRAINERS = ("sb3-sac", "sb3-td3", "sb3-ppo", "sbx-sac", "sbx-tqc", "sbx-crossq", "sb3-ppo-batched")
ZOO_ALGO = {"sac": "sac", "td3": "td3", "ppo": "ppo", "tqc": "sac", "crossq": "sac", "ppo-batched": "ppo"}
LONGER = {"sb3-ppo-batched": (300_000, 1_000_000)}
"""Further budgets of a trainer, beyond --budgets: at 4000 steps per CPU second the batched PPO's 1M steps cost
about what SB3's SAC spends on 50k."""
FIELDS = ("env", "trainer", "seed", "steps", "cpu_s", "wall_s", "steps_per_cpu_s", "nrmse_pct", "violation_fraction")
ONE_THREAD = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    "JAX_PLATFORMS": "cpu",
}


def build(env_id: str, trainer: str, seed: int) -> tuple[Any, Any]:
    """The model and its VecNormalize for one run (in the job's process)."""
    import numpy as np
    from stable_baselines3.common.vec_env import VecNormalize

    from pam_envs.sb3_vec import SB3VecEnv
    from training.config import TrainArgs
    from training.run import make_vec_env
    from training.scoring import TRAINING_REFERENCE
    from training.zoo import hyperparameters, zoo_entry

    library, algo = trainer.split("-", 1)
    zoo = ZOO_ALGO[algo]
    options = hyperparameters(env_id, zoo)
    entry = zoo_entry(env_id, zoo)
    if algo == "ppo-batched":
        venv: Any = SB3VecEnv(env_id, 16, reference=TRAINING_REFERENCE)
        venv.seed(seed)
        # SB3's default rollout, 2048 steps, as 128 per sub-env: the zoo's n_steps (512, chosen on one env) split
        # 16 ways is 32 steps of a 2000-step episode per env, too short a segment for GAE (6.4 % at 100k, against 1.4 %).
        options["n_steps"] = 128
    else:
        venv = make_vec_env(TrainArgs(env=env_id, algo=zoo, seed=seed))
    normalize = entry.get("normalize", {})
    venv = VecNormalize(venv, **({} if normalize is True else normalize), gamma=options.get("gamma", 0.99))
    if entry.get("noise_type") == "normal":
        from stable_baselines3.common.noise import NormalActionNoise

        n = int(np.prod(venv.action_space.shape))
        options["action_noise"] = NormalActionNoise(np.zeros(n), float(entry["noise_std"]) * np.ones(n))
    if library == "sb3":
        from stable_baselines3 import PPO, SAC, TD3

        cls: Any = {"sac": SAC, "td3": TD3, "ppo": PPO, "ppo-batched": PPO}[algo]
        return cls("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **options), venv
    import sbx

    if algo == "crossq":  # batch-normalized critics and no target network: no tau; a critic 4x the actor's width
        options = {
            k: options[k] for k in ("gamma", "learning_rate", "learning_starts", "buffer_size", "batch_size") if k in options
        }
        options["policy_kwargs"] = {"net_arch": {"pi": [64, 64], "qf": [256, 256]}}
    cls = {"sac": sbx.SAC, "tqc": sbx.TQC, "crossq": sbx.CrossQ}[algo]
    return cls("MlpPolicy", venv, seed=seed, verbose=0, **options), venv


def job(env_id: str, trainer: str, seed: int, budgets: list[int]) -> list[dict[str, Any]]:
    """Train one run to each budget in turn; its rows (in the job's own process, one thread per library)."""
    from training.config import TrainArgs
    from training.run import limit_threads, quiet
    from training.scoring import evaluate_agent

    limit_threads(1)
    model, venv = build(env_id, trainer, seed)
    quiet(model)
    args = TrainArgs(env=env_id, algo="sac", seed=seed)
    rows, done, cpu, wall = [], 0, 0.0, 0.0
    # The batched PPO is cheap per step: it also trains on to where its CPU time meets the others' (300k, 1M).
    for budget in sorted({*budgets, *LONGER.get(trainer, ())}):
        start_cpu, start_wall = time.process_time(), time.perf_counter()
        model.learn(total_timesteps=budget - done, reset_num_timesteps=done == 0, progress_bar=False)
        cpu += time.process_time() - start_cpu
        wall += time.perf_counter() - start_wall
        done = budget
        scores = evaluate_agent(model, venv, args)
        rows.append({
            "env": env_id, "trainer": trainer, "seed": seed, "steps": budget, "cpu_s": round(cpu, 2), "wall_s": round(wall, 2),
            "steps_per_cpu_s": round(budget / cpu, 1), "nrmse_pct": round(scores["nrmse_pct"], 4),
            "violation_fraction": round(scores["violation_fraction"], 6),
        })  # fmt: skip
    return rows


def done_runs(path: Path) -> set[tuple[str, str, int]]:
    if not path.is_file():
        return set()
    with open(path, newline="") as stream:
        return {(r["env"], r["trainer"], int(r["seed"])) for r in csv.DictReader(stream)}


def append(path: Path, rows: list[dict[str, Any]]) -> None:
    new = not path.is_file()
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", newline="") as stream:
        writer = csv.DictWriter(stream, FIELDS)
        if new:
            writer.writeheader()
        writer.writerows(rows)
        stream.flush()
        os.fsync(stream.fileno())


def run_one(env_id: str, trainer: str, seed: int, budgets: list[int]) -> list[dict[str, Any]]:
    """One run in a fresh process (its thread limits and JIT caches its own)."""
    command = [sys.executable, "-m", "bench.trainers", "--job", json.dumps([env_id, trainer, seed, budgets])]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, env={**os.environ, **ONE_THREAD}, check=False)
    if done.returncode != 0:
        print(f"{env_id} {trainer} seed {seed} failed:\n{done.stderr[-2000:]}", file=sys.stderr)
        return []
    return json.loads(done.stdout.strip().splitlines()[-1])


def table(path: Path) -> str:
    with open(path, newline="") as stream:
        rows = list(csv.DictReader(stream))
    budgets = sorted({int(r["steps"]) for r in rows})
    lines = [
        f"{'env':16s} {'trainer':16s} {'seeds':>5s} {'steps/CPU s':>11s} "
        + " ".join(f"{f'NRMSE % @{b // 1000}k':>22s}" for b in budgets)
    ]
    for key in sorted({(r["env"], r["trainer"]) for r in rows}):
        mine = [r for r in rows if (r["env"], r["trainer"]) == key]
        # Its speed over its whole run: at its own largest budget (the batched PPO trains on past the others').
        longest = max(int(r["steps"]) for r in mine)
        speed = statistics.median(float(r["steps_per_cpu_s"]) for r in mine if int(r["steps"]) == longest)
        cells = []
        for budget in budgets:
            values = [float(r["nrmse_pct"]) for r in mine if int(r["steps"]) == budget]
            cells.append(f"{statistics.mean(values):6.2f} [{min(values):5.2f}, {max(values):5.2f}]" if values else "-")
        seeds = len({r["seed"] for r in mine})
        lines.append(f"{key[0]:16s} {key[1]:16s} {seeds:5d} {speed:11.0f} " + " ".join(f"{c:>22s}" for c in cells))
    return "\n".join(lines)


NAMES = {
    "sb3-sac": "SB3 SAC",
    "sb3-td3": "SB3 TD3",
    "sb3-ppo": "SB3 PPO",
    "sbx-sac": "SBX SAC",
    "sbx-tqc": "SBX TQC",
    "sbx-crossq": "SBX CrossQ (256-wide critic)",
    "sb3-ppo-batched": "SB3 PPO, batched env (16 x 128 steps)",
}


def markdown(path: Path) -> str:
    """The docs' table of ``--output``: per env and trainer, seeds, steps per CPU second and mean [min, max] NRMSE per budget."""
    with open(path, newline="") as stream:
        rows = list(csv.DictReader(stream))
    budgets = sorted({int(r["steps"]) for r in rows})
    head = ["env", "trainer", "seeds", "steps per CPU second", *(f"NRMSE % at {b // 1000}k" for b in budgets)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for env_id in sorted({r["env"] for r in rows}):
        for trainer in (t for t in TRAINERS if any((r["env"], r["trainer"]) == (env_id, t) for r in rows)):
            mine = [r for r in rows if (r["env"], r["trainer"]) == (env_id, trainer)]
            longest = max(int(r["steps"]) for r in mine)
            speed = statistics.median(float(r["steps_per_cpu_s"]) for r in mine if int(r["steps"]) == longest)
            cells = []
            for budget in budgets:
                values = [float(r["nrmse_pct"]) for r in mine if int(r["steps"]) == budget]
                if not values:
                    cells.append("-")
                elif len(values) == 1:
                    cells.append(f"{values[0]:.2f}")
                else:
                    cells.append(f"{statistics.mean(values):.2f} [{min(values):.2f}, {max(values):.2f}]")
            seeds = len({r["seed"] for r in mine})
            lines.append(f"| {env_id} | {NAMES[trainer]} | {seeds} | {speed:.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(path: Path, figure: Path) -> None:
    """NRMSE against CPU seconds per trainer, one panel per env: mean over seeds at each budget, the seeds as dots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(path, newline="") as stream:
        rows = list(csv.DictReader(stream))
    envs = sorted({r["env"] for r in rows})
    fig, axes = plt.subplots(1, len(envs), figsize=(6.5 * len(envs), 4.5), squeeze=False)
    for ax, env_id in zip(axes[0], envs):
        for trainer in sorted({r["trainer"] for r in rows if r["env"] == env_id}):
            mine = [r for r in rows if (r["env"], r["trainer"]) == (env_id, trainer)]
            budgets = sorted({int(r["steps"]) for r in mine})
            cpu = [statistics.mean(float(r["cpu_s"]) for r in mine if int(r["steps"]) == b) / 60 for b in budgets]
            nrmse = [statistics.mean(float(r["nrmse_pct"]) for r in mine if int(r["steps"]) == b) for b in budgets]
            (line,) = ax.plot(cpu, nrmse, marker="o", label=f"{trainer} ({len({r['seed'] for r in mine})} seeds)")
            ax.scatter(
                [float(r["cpu_s"]) / 60 for r in mine],
                [float(r["nrmse_pct"]) for r in mine],
                s=8,
                color=line.get_color(),
                alpha=0.5,
            )
        from training.scoring import baseline_scores

        for (name, score), style in zip(baseline_scores(env_id).items(), ("--", ":")):
            ax.axhline(
                score["nrmse_pct"], color="black", linestyle=style, linewidth=1, label=f"{name} ({score['nrmse_pct']:.2f} %)"
            )
        ax.set(
            xscale="log", yscale="log", xlabel="CPU minutes of training (one thread)", ylabel="evaluation NRMSE %", title=env_id
        )
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Trainers at equal step budgets: lower left is better", fontsize="medium")
    fig.tight_layout()
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["DCMotor-v0"])
    parser.add_argument("--trainers", nargs="+", default=list(TRAINERS), choices=TRAINERS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--budgets", nargs="+", type=int, default=[25_000, 50_000, 100_000])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--output", default="bench/results/trainers.csv")
    parser.add_argument("--job", help=argparse.SUPPRESS)
    parser.add_argument("--table", action="store_true", help="print the table of --output and stop")
    parser.add_argument("--plot", help="also draw NRMSE against CPU time into this figure (docs/trainers.png)")
    parser.add_argument("--markdown", action="store_true", help="print the table of --output in Markdown (the docs') and stop")
    args = parser.parse_args()
    if args.job:
        env_id, trainer, seed, budgets = json.loads(args.job)
        print(json.dumps(job(env_id, trainer, seed, budgets)))
        return
    output = ROOT / args.output if not Path(args.output).is_absolute() else Path(args.output)
    if args.markdown:
        print(markdown(output))
        return
    if not args.table:
        kept = done_runs(output)
        todo = [(e, t, s) for s in args.seeds for e in args.envs for t in args.trainers if (e, t, s) not in kept]
        print(f"{len(todo)} runs to go ({len(kept)} in {output})", file=sys.stderr)
        with ThreadPoolExecutor(args.workers) as pool:
            futures = [pool.submit(run_one, e, t, s, sorted(args.budgets)) for e, t, s in todo]
            for future in as_completed(futures):  # each run's rows as soon as it ends
                rows = future.result()
                if rows:
                    append(output, rows)
                    last = rows[-1]
                    print(f"{last['env']} {last['trainer']} seed {last['seed']}: {last['steps_per_cpu_s']} steps/CPU s, "
                          f"NRMSE {[r['nrmse_pct'] for r in rows]} %", file=sys.stderr)  # fmt: skip
    print(table(output))
    if args.plot:
        plot(output, Path(args.plot))


if __name__ == "__main__":
    main()
