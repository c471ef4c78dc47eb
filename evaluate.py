"""Score every controller on the same episodes of every env and scenario; write files and plots.

    python evaluate.py                      # default sweep: both envs, five scenarios, LQR / MPC / PID (+ shipped agents)
    python evaluate.py --envs PAM-v0 --scenarios emg --controllers mpc sb3:agents/PAM-v0/sac.zip --seeds 10
    python evaluate.py --reproduce-seed     # the report's experiments S1-S6 and its claims
    python evaluate.py --envs PAMNonlinear-v0 --scenarios emg --seeds 10   # linear vs adaptive, scheduled, Koopman MPC and RL

All controllers see the same seeds, hence the same references, noise and
disturbances (paired). Results go to ``results/<run>/``: ``episodes.csv`` (one
row per env x scenario x controller x seed), ``summary.csv`` (mean and 95 %
bootstrap interval per metric), ``summary.json`` (also arguments, versions,
commit) and ``*.png``. Files appear only when complete; episodes finished so
far are kept in ``episodes.partial.jsonl`` while the sweep runs.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

# The matrices here are at most a few dozen wide, so BLAS threads only contend: with --workers, or
# anything else busy, a 5x5 expm took 7.7 ms with two OpenBLAS threads against 41 us with one.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from pam_envs import EMGReference, Sine, Step, Steps
from pam_envs.cli import parse_dataclass
from pam_envs.evaluation import Episode, rollout, score, summarize

ROOT = Path(__file__).resolve().parent
CONTROLLERS = ("lqr", "mpc", "pid", "mpc-of", "lqr-of", "adaptive-mpc", "scheduled-mpc", "koopman-mpc")
"""Controller names; ``-of``: offset-free (Kalman estimate of state and output disturbance). The default run uses the first three.
``adaptive-mpc`` and ``scheduled-mpc`` need an env with a nonlinear model (``PAMNonlinear-v0``); ``koopman-mpc``
the env's model from fit_koopman.py in ``models/<env>/koopman.npz``."""
NONLINEAR_CONTROLLERS = ("adaptive-mpc", "scheduled-mpc")
DEFAULT_CONTROLLERS = ("lqr", "mpc", "pid")
MISMATCH_LEVELS = (-0.3, -0.15, 0.0, 0.15, 0.3)
"""Relative perturbations of the mismatch sweep."""
MISMATCH_AXES = {
    "DCMotor-v0": ("inertia", "resistance", "inductance", "load"),
    "PAM-v0": ("mass", "stiffness", "time_constant", "load"),
    "PAMNonlinear-v0": ("mass", "spring", "time_constant", "load"),
}
"""Parameters the sweep perturbs; ``load`` is a load-disturbance step of that fraction of the disturbance range."""
SCENARIOS = {
    "step": lambda: Step(),
    "steps": lambda: Steps(),
    "sine": lambda: Sine(),
    "emg": lambda: EMGReference(),
    "emg-file": lambda: EMGReference.from_file(),
}


class EvaluationError(ValueError):
    """A bad request (unknown name, missing file, unwritable folder): reported with exit code 2."""


@dataclass(frozen=True)
class EvaluateArgs:
    """Arguments of ``evaluate.py``; each field is a command-line option of the same name."""

    envs: tuple[str, ...] = field(default=("DCMotor-v0", "PAM-v0"), metadata={"help": "env ids to evaluate"})
    scenarios: tuple[str, ...] = field(default=tuple(SCENARIOS), metadata={"help": f"reference scenarios, from {list(SCENARIOS)}"})
    controllers: tuple[str, ...] = field(default=DEFAULT_CONTROLLERS, metadata={"help": f"from {list(CONTROLLERS)} or sb3:PATH (a model.zip of train.py); agents shipped in agents/<env>/*/ are added unless --no-agents, and by default adaptive-, scheduled- and koopman-mpc on envs with a nonlinear model"})
    seeds: int = field(default=5, metadata={"help": "episodes per env x scenario x controller (seeds first_seed, first_seed + 1, ...)"})
    first_seed: int = field(default=0, metadata={"help": "first episode seed"})
    preview: int = field(default=1, metadata={"help": "reference preview P given to every controller (information parity)"})
    noise: float = field(default=0.0, metadata={"help": "measurement noise std as a fraction of each bounded state's bound span"})
    disturbance: str | None = field(default=None, metadata={"help": "load disturbance: a reference name (step, random, ...) or a constant"})
    mismatch: float = field(default=0.0, metadata={"help": "relative parameter spread of the simulated plant (parameter_spread)"})
    output: str = field(default="results", metadata={"help": "folder for the results"})
    run: str | None = field(default=None, metadata={"help": "name of this run's subfolder (default: a timestamp)"})
    workers: int = field(default=1, metadata={"help": "parallel worker processes"})
    no_agents: bool = field(default=False, metadata={"help": "do not add the agents shipped in agents/"})
    no_plots: bool = field(default=False, metadata={"help": "write no figures"})
    reproduce_seed: bool = field(default=False, metadata={"help": "run the report's experiments S1-S6 instead of the sweep"})
    sweep: str | None = field(default=None, metadata={"help": "'mismatch': controllers designed on the nominal model against perturbed plants (heat maps)"})


def parse_args(argv: Sequence[str] | None = None) -> EvaluateArgs:
    """Command line -> :class:`EvaluateArgs` (one option per field)."""
    return parse_dataclass(EvaluateArgs, argv, "evaluate.py", __doc__)


# ---------------------------------------------------------------- controllers and envs
def shipped_agents(env_id: str) -> list[str]:
    """``sb3:PATH`` specs of the agents shipped in ``agents/<env_id>/<name>/model.zip`` (train.py's output layout)."""
    folder = ROOT / "agents" / env_id
    return [f"sb3:{os.path.relpath(path)}" for path in sorted(folder.glob("*/model.zip"))]


def display_name(spec: str) -> str:
    """Short name of a controller spec for tables and legends: ``sb3:agents/PAM-v0/sac/model.zip`` -> ``sb3:sac``."""
    if not spec.startswith("sb3:"):
        return spec
    path = Path(spec.removeprefix("sb3:"))
    return f"sb3:{path.parent.name if path.name == 'model.zip' else path.stem}"


def load_agent(path: str) -> Any:
    """An agent saved by train.py (``model.zip``, with ``vecnormalize.pkl`` and ``args.json`` beside it when present)."""
    from controllers.sb3 import SB3Policy

    try:
        return SB3Policy.load(path)
    except (FileNotFoundError, ValueError) as err:
        raise EvaluationError(str(err)) from err


def koopman_model_path(env_id: str) -> Path:
    """Where ``koopman-mpc`` reads the env's Koopman model (fit_koopman.py's output)."""
    return ROOT / "models" / env_id / "koopman.npz"


def make_controller(spec: str, env: gym.Env) -> Any:
    """A policy with SB3's predict for a controller spec."""
    from controllers import LQRPolicy, MPCPolicy, PIDPolicy
    from controllers.adaptive import AdaptiveMPCPolicy
    from controllers.koopman import KoopmanMPCPolicy
    from controllers.scheduled import ScheduledMPCPolicy

    if spec in ("lqr", "lqr-of"):
        return LQRPolicy.from_env(env, offset_free=spec.endswith("-of"))
    if spec in ("mpc", "mpc-of"):
        return MPCPolicy.from_env(env, offset_free=spec.endswith("-of"))
    if spec == "pid":
        return PIDPolicy.from_env(env)
    if spec == "adaptive-mpc":
        return AdaptiveMPCPolicy.from_env(env)
    if spec == "scheduled-mpc":
        return ScheduledMPCPolicy.from_env(env)
    if spec == "koopman-mpc":
        return KoopmanMPCPolicy.from_env(env, koopman_model_path(env.spec.id if env.spec else ""))
    return load_agent(spec.removeprefix("sb3:"))


def env_options(args: EvaluateArgs, env_id: str) -> dict[str, Any]:
    """Keyword arguments of ``gym.make`` shared by every controller of a sweep."""
    options: dict[str, Any] = {"reference_preview": args.preview, "parameter_spread": args.mismatch}
    if args.disturbance is not None:
        try:
            options["disturbance"] = float(args.disturbance)
        except ValueError:
            options["disturbance"] = args.disturbance
    if args.noise > 0:
        limits = gym.make(env_id).unwrapped.limits
        span = limits.state_upper - limits.state_lower
        options["measurement_noise"] = {n: args.noise * s for n, s in zip(limits.state_names, span) if np.isfinite(s)}
    return options


def validate(args: EvaluateArgs) -> dict[str, list[str]]:
    """Check every name and file before anything runs; return the controllers of each env."""
    known = sorted(k for k, spec in gym.registry.items() if str(spec.entry_point).startswith("pam_envs"))
    for env_id in args.envs:
        if env_id not in known:
            raise EvaluationError(f"unknown env {env_id!r}; valid envs are {known}")
    for scenario in args.scenarios:
        if scenario not in SCENARIOS:
            raise EvaluationError(f"unknown scenario {scenario!r}; valid scenarios are {list(SCENARIOS)}")
    for name, value in [("seeds", args.seeds), ("workers", args.workers), ("preview", args.preview)]:
        if value < 1:
            raise EvaluationError(f"--{name} must be >= 1, got {value}")
    plan = {}
    for env_id in args.envs:
        nonlinear = hasattr(gym.make(env_id).unwrapped, "linearize")
        specs = list(args.controllers)
        if args.controllers == DEFAULT_CONTROLLERS and nonlinear:
            specs += [*NONLINEAR_CONTROLLERS, "koopman-mpc"]
        specs += [] if args.no_agents else shipped_agents(env_id)
        for spec in specs:
            if spec in NONLINEAR_CONTROLLERS and not nonlinear:
                raise EvaluationError(f"{spec} re-linearizes a nonlinear model; {env_id} has none (use PAMNonlinear-v0, or drop {spec})")
            if spec == "koopman-mpc" and not koopman_model_path(env_id).is_file():
                path = os.path.relpath(koopman_model_path(env_id))
                raise EvaluationError(f"koopman-mpc needs a Koopman model of {env_id} at {path}; fit one with `python fit_koopman.py --env {env_id} --output {path}`")
            if spec in CONTROLLERS:
                continue
            if not spec.startswith("sb3:"):
                raise EvaluationError(f"unknown controller {spec!r}; valid are {list(CONTROLLERS)} or sb3:PATH")
            path = Path(spec.removeprefix("sb3:"))
            if not path.is_file():
                raise EvaluationError(f"agent file {path} does not exist; train one with train.py or give the path of a model.zip")
            trained = path.parent / "args.json"
            if trained.is_file():
                saved = json.loads(trained.read_text())
                if saved.get("env", env_id) != env_id:
                    raise EvaluationError(f"agent {path} was trained on {saved['env']}, not {env_id}")
                if saved.get("preview", 1) != args.preview:
                    raise EvaluationError(f"agent {path} was trained with reference preview {saved['preview']}; evaluate with --preview {saved['preview']} so every controller sees the same observation")
        plan[env_id] = list(dict.fromkeys(specs))
    return plan


def prepare_folder(args: EvaluateArgs) -> Path:
    """Create ``output/run`` and prove it is writable."""
    run = args.run or time.strftime("%Y%m%d-%H%M%S")
    folder = Path(args.output) / run
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder):
            pass
    except OSError as err:
        raise EvaluationError(f"cannot write results to {folder}: {err.strerror or err}; choose another --output") from err
    return folder


# ---------------------------------------------------------------- episodes
def step_of(episode: Episode) -> tuple[float, float, float] | None:
    """``(initial, final, step_time)`` of a single-step reference, read off the episode."""
    reference = episode.reference[:, 0]
    changed = np.flatnonzero(np.abs(reference - episode.initial_reference[0]) > 1e-12)
    if changed.size == 0:
        return None
    return float(episode.initial_output[0]), float(reference[-1]), float(episode.time[changed[0]] - episode.dt)


def run_episode(task: tuple[str, str, str, int], options: dict[str, Any], keep_trace: bool, extra: dict[str, Any] | None = None) -> tuple[dict[str, Any], Episode | None]:
    """One paired episode: the row for ``episodes.csv`` (with ``extra`` columns) and, if asked, the recorded episode."""
    env_id, scenario, controller, seed = task
    env = gym.make(env_id, reference=SCENARIOS[scenario](), **options)
    policy = make_controller(controller, env)
    episode = rollout(env, policy, seed, metadata={"env": env_id, "scenario": scenario, "controller": controller, "seed": seed})
    metrics = score(episode, step=step_of(episode) if scenario == "step" else None)
    given = {"preview": env.unwrapped.reference_preview, **(extra or {})}
    return {"env": env_id, "scenario": scenario, "controller": controller, "seed": seed, **given, **metrics}, (episode if keep_trace else None)


def run_episodes(jobs: Sequence[tuple[Any, ...]], workers: int) -> Iterable[tuple[dict[str, Any], Episode | None]]:
    """``run_episode(*job)`` for every job, in this process or in ``workers`` processes; yields as they finish."""
    if workers == 1:
        for job in jobs:
            yield run_episode(*job)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for future in as_completed([pool.submit(run_episode, *job) for job in jobs]):
            yield future.result()


def write_atomic(path: Path, text: str) -> None:
    """Write a file whole or not at all (a temporary file in the same folder, then a rename)."""
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(handle, "w", newline="") as stream:
            stream.write(text)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def csv_text(rows: Sequence[dict[str, Any]]) -> str:
    columns = list(dict.fromkeys(key for row in rows for key in row))
    with tempfile.SpooledTemporaryFile(mode="w+", newline="") as buffer:
        writer = csv.DictWriter(buffer, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
        buffer.seek(0)
        return buffer.read()


def summary_rows(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Long format: env, scenario, controller, metric, n, mean, ci_low, ci_high."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["env"], row["scenario"], row["controller"])].append(row)
    out = []
    for (env_id, scenario, controller), members in groups.items():
        metrics = [k for k in members[0] if k not in ("env", "scenario", "controller", "seed", "preview")]
        for metric in metrics:
            mean, low, high = summarize([m[metric] for m in members if metric in m])
            out.append({"env": env_id, "scenario": scenario, "controller": controller, "metric": metric, "n": len(members), "mean": mean, "ci_low": low, "ci_high": high})
    return out


def versions() -> dict[str, str]:
    import importlib.metadata as metadata

    out = {"python": platform.python_version()}
    for name in ("pam-envs", "numpy", "scipy", "gymnasium", "osqp", "daqp", "stable-baselines3", "torch", "matplotlib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def print_table(rows: Sequence[dict[str, Any]], out: Any = None) -> None:
    """Mean [95 % CI] of tracking NRMSE, constraint violations and predict time per env, scenario and controller."""
    out = out or sys.stdout
    index = {(r["env"], r["scenario"], r["controller"], r["metric"]): r for r in rows}
    keys = sorted({(r["env"], r["scenario"], r["controller"]) for r in rows}, key=lambda k: (k[0], list(SCENARIOS).index(k[1]) if k[1] in SCENARIOS else 99, k[2]))
    header = f"{'env':12s} {'scenario':9s} {'controller':28s} {'NRMSE % [95% CI]':>24s} {'violating steps %':>18s} {'predict us':>11s} {'fallbacks %':>11s}"
    print(header, file=out)
    print("-" * len(header), file=out)
    for env_id, scenario, controller in keys:
        nrmse = index[(env_id, scenario, controller, "nrmse_pct")]
        violating = [r for (e, s, c, m), r in index.items() if (e, s, c) == (env_id, scenario, controller) and m.endswith(".violation_fraction")]
        worst = max((r["mean"] for r in violating), default=0.0) * 100
        predict = index[(env_id, scenario, controller, "predict_mean")]["mean"] * 1e6
        fallback = index[(env_id, scenario, controller, "fallback_fraction")]["mean"] * 100
        ci = f"{nrmse['mean']:6.2f} [{nrmse['ci_low']:5.2f}, {nrmse['ci_high']:5.2f}]"
        print(f"{env_id:12s} {scenario:9s} {display_name(controller):28s} {ci:>24s} {worst:18.2f} {predict:11.1f} {fallback:11.2f}", file=out)


# ---------------------------------------------------------------- plots
def save_figure(figure: Any, path: Path) -> None:
    figure.savefig(path.with_suffix(".tmp.png"), dpi=80)
    os.replace(path.with_suffix(".tmp.png"), path)


def plot_traces(episodes: Sequence[Episode], path: Path, title: str) -> None:
    """Output vs reference and input of every controller on the same episode."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(9, 6))
    top, bottom = figure.subplots(2, 1, sharex=True)
    first = episodes[0]
    top.plot(first.time, first.reference[:, 0], "k--", linewidth=1, label="reference")
    for episode in episodes:
        label = display_name(episode.metadata["controller"])
        top.plot(episode.time, episode.output[:, 0], linewidth=1.2, label=label)
        bottom.step(episode.time, episode.input[:, 0], where="pre", linewidth=1, label=label)
    top.set_ylabel(first.output_names[0])
    bottom.set_ylabel("input")
    bottom.set_xlabel("time [s]")
    top.legend(fontsize="small")
    figure.suptitle(title)
    figure.tight_layout()
    save_figure(figure, path)


def plot_violations(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """Fraction of steps violating any constraint, per env x scenario, one bar per controller."""
    from matplotlib.figure import Figure

    envs = sorted({r["env"] for r in rows})
    figure = Figure(figsize=(10, 3.5 * len(envs)))
    axes = np.atleast_1d(figure.subplots(len(envs), 1))
    for ax, env_id in zip(axes, envs):
        scenarios = [s for s in SCENARIOS if any(r["env"] == env_id and r["scenario"] == s for r in rows)]
        controllers = list(dict.fromkeys(r["controller"] for r in rows if r["env"] == env_id))
        width = 0.8 / max(1, len(controllers))
        for c, controller in enumerate(controllers):
            heights = []
            for scenario in scenarios:
                members = [r for r in rows if (r["env"], r["scenario"], r["controller"]) == (env_id, scenario, controller)]
                fractions = [max((v for k, v in m.items() if k.endswith(".violation_fraction")), default=0.0) for m in members]
                heights.append(100 * float(np.mean(fractions)) if fractions else 0.0)
            ax.bar(np.arange(len(scenarios)) + c * width, heights, width, label=display_name(controller))
        ax.set_xticks(np.arange(len(scenarios)) + 0.4 - width / 2, scenarios)
        ax.set_ylabel("steps violating a constraint [%]")
        ax.set_title(env_id)
        ax.legend(fontsize="small")
    figure.tight_layout()
    save_figure(figure, path)


def plot_predict_times(episodes: Sequence[Episode], path: Path) -> None:
    """Distribution of predict wall time per controller, against the env's dt."""
    from matplotlib.figure import Figure

    envs = sorted({e.metadata["env"] for e in episodes})
    figure = Figure(figsize=(9, 3.5 * len(envs)))
    axes = np.atleast_1d(figure.subplots(len(envs), 1))
    for ax, env_id in zip(axes, envs):
        mine = [e for e in episodes if e.metadata["env"] == env_id]
        controllers = list(dict.fromkeys(e.metadata["controller"] for e in mine))
        data = [np.concatenate([e.predict_time for e in mine if e.metadata["controller"] == c]) * 1e6 for c in controllers]
        ax.boxplot(data, showfliers=True, whis=(1, 99))
        ax.set_xticks(range(1, len(controllers) + 1), [display_name(c) for c in controllers])
        ax.axhline(mine[0].dt * 1e6, color="tab:red", linestyle=":", label=f"dt = {mine[0].dt * 1e3:g} ms")
        ax.set_yscale("log")
        ax.set_ylabel("predict time [us]")
        ax.set_title(env_id)
        ax.legend(fontsize="small")
    figure.tight_layout()
    save_figure(figure, path)


def plot_emg_chains(args: EvaluateArgs, folder: Path) -> None:
    from pam_envs.emg import plot_emg_chain

    for env_id in args.envs:
        core = gym.make(env_id).unwrapped
        chain = EMGReference().chain(core.reference_spec(), np.random.default_rng(args.first_seed))
        save_figure(plot_emg_chain(chain, units=core.plant.output_units[0], title=f"EMG chain -> {env_id} reference"), folder / f"emg_chain_{env_id}.png")


# ---------------------------------------------------------------- the sweep
def sweep(args: EvaluateArgs, plan: dict[str, list[str]], folder: Path) -> list[dict[str, Any]]:
    tasks = [(env_id, scenario, controller, seed) for env_id in args.envs for scenario in args.scenarios for controller in plan[env_id] for seed in range(args.first_seed, args.first_seed + args.seeds)]
    options = {env_id: env_options(args, env_id) for env_id in args.envs}
    partial = folder / "episodes.partial.jsonl"
    rows: list[dict[str, Any]] = []
    traces: list[Episode] = []
    progress = tqdm(total=len(tasks), desc="episodes", unit="ep", file=sys.stderr, dynamic_ncols=True, mininterval=0.5)
    with open(partial, "w") as log:

        def record(row: dict[str, Any], episode: Episode | None) -> None:
            rows.append(row)
            log.write(json.dumps(row, default=float) + "\n")
            log.flush()
            if episode is not None:
                traces.append(episode)
            progress.set_postfix_str(f"{row['env']} {row['scenario']} {display_name(row['controller'])} seed {row['seed']}")
            progress.update()

        for row, episode in run_episodes([(task, options[task[0]], task[3] == args.first_seed) for task in tasks], args.workers):
            record(row, episode)
    progress.close()
    order = {task: i for i, task in enumerate(tasks)}
    rows.sort(key=lambda r: order[(r["env"], r["scenario"], r["controller"], r["seed"])])
    summary = summary_rows(rows)
    print_table(summary)
    write_atomic(folder / "episodes.csv", csv_text(rows))
    write_atomic(folder / "summary.csv", csv_text(summary))
    write_atomic(folder / "summary.json", json.dumps({"arguments": asdict(args), "versions": versions(), "commit": commit(), "summary": summary}, indent=1, default=float))
    partial.unlink()
    if not args.no_plots:
        for env_id in args.envs:
            for scenario in args.scenarios:
                mine = [e for e in traces if (e.metadata["env"], e.metadata["scenario"]) == (env_id, scenario)]
                if mine:
                    plot_traces(mine, folder / f"tracking_{env_id}_{scenario}.png", f"{env_id}, {scenario} reference, seed {args.first_seed}")
        plot_violations(rows, folder / "violations.png")
        plot_predict_times(traces, folder / "predict_time.png")
        plot_emg_chains(args, folder)
    return rows


# ---------------------------------------------------------------- the report's experiments
S5_LEVELS = (1.0, 0.25, 0.7, 0.0, -0.5, -1.0, -0.25, -0.75, 0.5, 0.0)


def seed_pair(env_id: str, reference: Any, limits: dict[str, float] | None = None, options: dict[str, Any] | None = None, mpc_q: Sequence[float] | None = None) -> dict[str, Episode]:
    """LQR and MPC (the preset's weights and horizons, or MPC's Q replaced) on one ``"seed"``-preset episode."""
    from controllers import LQRPolicy, MPCPolicy

    episodes = {}
    for name, policy_class in (("LQR", LQRPolicy), ("MPC", MPCPolicy)):
        env = gym.make(env_id, params="seed", reference=reference, limits=limits)
        extra = {"q": mpc_q} if name == "MPC" and mpc_q is not None else {}
        episodes[name] = rollout(env, policy_class.from_env(env, **extra), seed=0, options=options, metadata={"controller": name})
    return episodes


def tracking_claim(rows: list[dict[str, Any]], experiment: str, text: str, episodes: dict[str, Episode]) -> None:
    """Holds when MPC's RMSE is at most 10 % of the reference's span."""
    span = float(np.ptp(episodes["MPC"].reference[:, 0]))
    rmse = {name: float(np.sqrt(np.mean((e.output[:, 0] - e.reference[:, 0]) ** 2))) for name, e in episodes.items()}
    claim(rows, experiment, text, f"RMSE {rmse['MPC']:.4f} = {100 * rmse['MPC'] / span:.1f} % of the reference's span (10 % allowed); LQR {rmse['LQR']:.4f}", rmse["MPC"] <= 0.1 * span)


def plot_pair(episodes: dict[str, Episode], states: Sequence[tuple[int, str]], path: Path, title: str, bounds: dict[int, float] | None = None) -> None:
    """One panel per state (and the input), LQR and MPC overlaid; bounds dotted."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(9, 2.3 * (len(states) + 1)))
    axes = figure.subplots(len(states) + 1, 1, sharex=True)
    for ax, (index, label) in zip(axes, states):
        first = next(iter(episodes.values()))
        if index == 0 and first.reference.shape[1] and label.startswith("x1"):
            ax.plot(first.time, first.reference[:, 0], "k--", linewidth=1, label="reference")
        for name, episode in episodes.items():
            ax.plot(episode.time, episode.state[:, index], linewidth=1.3, label=name)
        if bounds and index in bounds:
            for value in (bounds[index], -bounds[index]):
                ax.axhline(value, color="tab:red", linestyle=":", linewidth=1)
        ax.set_ylabel(label)
        ax.legend(fontsize="small")
    for name, episode in episodes.items():
        axes[-1].step(episode.time, episode.input[:, 0], where="pre", linewidth=1, label=name)
    axes[-1].set_ylabel("input")
    axes[-1].set_xlabel("time [s]")
    figure.suptitle(title)
    figure.tight_layout()
    save_figure(figure, path)


def claim(rows: list[dict[str, Any]], experiment: str, text: str, measured: str, holds: bool) -> None:
    rows.append({"experiment": experiment, "claim": text, "measured": measured, "holds": "holds" if holds else "does not hold"})


def reproduce(folder: Path, plots: bool = True) -> list[dict[str, Any]]:
    """Experiments S1-S6 of DESIGN.md on the ``"seed"`` presets: figures, and the report's claims against the measurements."""
    rows: list[dict[str, Any]] = []
    dc_states = [(0, "current [A]"), (1, "speed [rad/s]")]
    pam_states = [(0, "x1 contraction"), (1, "x2 velocity"), (2, "x3")]

    s1 = seed_pair("DCMotor-v0", [0.0], options={"x0": [0.0, 50.0]})
    speed_gap = float(np.abs(s1["LQR"].state[:, 1] - s1["MPC"].state[:, 1]).max())
    current_gap = float(np.abs(s1["LQR"].state[:, 0] - s1["MPC"].state[:, 0]).max())
    peak = float(np.abs(s1["LQR"].state[:, 0]).max())
    claim(rows, "S1", "MPC (p 10, m 3) matches LQR from (0 A, 50 rad/s), constraints off",
          f"max |speed difference| {speed_gap:.3f} rad/s (1 % of 50 allowed), max |current difference| {current_gap:.2f} A of a {peak:.0f} A peak", speed_gap <= 0.5 and current_gap <= 0.02 * peak)

    s2 = seed_pair("DCMotor-v0", Step(level=91.0, time=0.02), limits={"current": 1000.0})
    lqr_peak, mpc_peak = float(s2["LQR"].state[:, 0].max()), float(s2["MPC"].state[:, 0].max())
    claim(rows, "S2", "LQR's current peaks near 1960 A on the 0 -> 91 rad/s step", f"{lqr_peak:.1f} A", abs(lqr_peak - 1960.0) <= 0.01 * 1960.0)
    claim(rows, "S2", "MPC keeps |i| <= 1000 A", f"peak {mpc_peak:.5f} A (solver tolerance 1 mA allowed)", mpc_peak <= 1000.0 + 1e-3)
    final = float(s2["MPC"].state[-1, 1])
    claim(rows, "S2", "MPC still reaches 91 rad/s", f"{final:.3f} rad/s at 0.2 s", abs(final - 91.0) <= 0.1)

    s3 = seed_pair("DCMotor-v0", Step(level=91.0, time=0.02), limits={"current": 1000.0, "speed": 50.0})
    peak_i, peak_w = float(s3["MPC"].state[:, 0].max()), float(s3["MPC"].state[:, 1].max())
    claim(rows, "S3", "MPC holds |i| <= 1000 A and |omega| <= 50 rad/s", f"peaks {peak_i:.4f} A and {peak_w:.5f} rad/s", peak_i <= 1000.0 + 1e-3 and peak_w <= 50.0 + 1e-4)

    s4 = seed_pair("PAM-v0", Step(level=1.0, time=1.0))
    errors = {name: e.output[:, 0] - e.reference[:, 0] for name, e in s4.items()}
    rmse = {name: float(np.sqrt(np.mean(e**2))) for name, e in errors.items()}
    settled = {name: float(np.abs(e[s4[name].time > 2.0]).max()) for name, e in errors.items()}
    claim(rows, "S4", "MPC (p 35, m 6) tracks the step to 1 at 1 s like LQR",
          f"max |x1 - r| after 2 s: MPC {settled['MPC']:.2e}, LQR {settled['LQR']:.2e}; RMSE MPC {rmse['MPC']:.4f} vs LQR {rmse['LQR']:.4f}",
          settled["MPC"] <= 0.01 and abs(rmse["MPC"] - rmse["LQR"]) <= 0.05 * rmse["LQR"])

    s5_reference = Steps(levels=S5_LEVELS, interval=0.14, start_time=1.0)
    s5 = seed_pair("PAM-v0", s5_reference)
    tracking_claim(rows, "S5", "MPC tracks steps every 0.14 s (ten levels from 1 s)", s5)
    s6 = seed_pair("PAM-v0", EMGReference(source="seed"))
    tracking_claim(rows, "S6", "MPC tracks the report-style EMG reference (three sinc bursts + noise, filtered, smoothed)", s6)
    # The report put the raw reference on every state; with steady-state targets (DESIGN.md) its
    # weights on x2 and x3 hold those states near equilibrium and slow the response down.
    without = (8000.0, 0.0, 0.0)
    tracking_claim(rows, "S5*", "as S5, MPC with the report's Q less its x2 and x3 weights: diag(8000, 0, 0)", seed_pair("PAM-v0", s5_reference, mpc_q=without))
    tracking_claim(rows, "S6*", "as S6, MPC with Q = diag(8000, 0, 0)", seed_pair("PAM-v0", EMGReference(source="seed"), mpc_q=without))

    if plots:
        plot_pair(s1, dc_states, folder / "fig3_1_3_2_S1_lqr_vs_mpc.png", "S1 (figures 3.1/3.2): from 50 rad/s to rest, constraints off")
        plot_pair(s2, dc_states, folder / "fig3_3_3_4_S2_current_limit.png", "S2 (figures 3.3/3.4): step to 91 rad/s, |i| <= 1000 A for MPC", bounds={0: 1000.0})
        plot_pair(s3, dc_states, folder / "fig3_5_S3_current_and_speed_limits.png", "S3 (figure 3.5): |i| <= 1000 A and |omega| <= 50 rad/s for MPC", bounds={0: 1000.0, 1: 50.0})
        plot_pair(s4, pam_states, folder / "fig4_2_S4_pam_step.png", "S4 (figure 4.2): PAM, step to 1 at 1 s")
        plot_pair(s5, pam_states, folder / "fig4_3_S5_pam_steps.png", "S5 (figure 4.3): PAM, steps every 0.14 s")
        plot_pair(s6, pam_states, folder / "fig4_5_S6_pam_emg.png", "S6 (figure 4.5): PAM, report-style EMG reference")
    return rows


def run_reproduce(folder: Path, args: EvaluateArgs) -> list[dict[str, Any]]:
    rows = reproduce(folder, plots=not args.no_plots)
    width = max(len(r["claim"]) for r in rows)
    for row in rows:
        print(f"{row['experiment']:3s} {row['claim']:{width}s}  {row['holds']:13s}  {row['measured']}")
    write_atomic(folder / "claims.csv", csv_text(rows))
    write_atomic(folder / "summary.json", json.dumps({"arguments": asdict(args), "versions": versions(), "commit": commit(), "claims": rows}, indent=1))
    return rows


# ---------------------------------------------------------------- the mismatch sweep
def mismatch_options(env_id: str, axis: str, level: float, base: dict[str, Any]) -> dict[str, Any]:
    """Env options of one sweep cell: the simulated plant's ``axis`` scaled by ``1 + level``, or a load step."""
    from dataclasses import replace as replace_field

    options = dict(base)
    params = gym.make(env_id).unwrapped.params
    if axis == "load":
        high = params.disturbance_range[1]
        options["disturbance"] = Step(level=level * high, time=0.25 * params.duration, initial=0.0)
    else:
        options["simulated_params"] = replace_field(params, **{axis: getattr(params, axis) * (1 + level)})
    return options


def mismatch_sweep(args: EvaluateArgs, plan: dict[str, list[str]], folder: Path) -> list[dict[str, Any]]:
    """Every controller, designed on the nominal model, against each perturbed plant; heat maps of NRMSE and violations."""
    jobs = []
    for env_id in args.envs:
        base = env_options(args, env_id)
        for axis in MISMATCH_AXES[env_id]:
            for level in MISMATCH_LEVELS:
                options = mismatch_options(env_id, axis, level, base)
                for scenario in args.scenarios:
                    for controller in plan[env_id]:
                        for seed in range(args.first_seed, args.first_seed + args.seeds):
                            jobs.append(((env_id, scenario, controller, seed), options, False, {"axis": axis, "level": level}))
    rows: list[dict[str, Any]] = []
    with tqdm(total=len(jobs), desc="mismatch sweep", unit="ep", file=sys.stderr, dynamic_ncols=True, mininterval=0.5) as progress:
        for row, _ in run_episodes(jobs, args.workers):
            rows.append(row)
            progress.update()
    rows.sort(key=lambda r: (r["env"], MISMATCH_AXES[r["env"]].index(r["axis"]), r["level"], r["controller"], r["scenario"], r["seed"]))
    write_atomic(folder / "sweep.csv", csv_text(rows))
    cells = sweep_cells(rows)
    write_atomic(folder / "summary.json", json.dumps({"arguments": asdict(args), "versions": versions(), "commit": commit(), "sweep": cells}, indent=1, default=float))
    print(f"{'env':12s} {'controller':16s} {'mean NRMSE %':>13s} {'worst NRMSE %':>14s} {'violating steps %':>18s}")
    for env_id in args.envs:
        for controller in plan[env_id]:
            mine = [c for c in cells if c["env"] == env_id and c["controller"] == controller]
            print(f"{env_id:12s} {display_name(controller):16s} {np.mean([c['nrmse_pct'] for c in mine]):13.2f} {max(c['nrmse_pct'] for c in mine):14.2f} {100 * np.mean([c['violation_fraction'] for c in mine]):18.2f}")
    if not args.no_plots:
        for env_id in args.envs:
            plot_heat_maps([c for c in cells if c["env"] == env_id], plan[env_id], env_id, folder / f"sweep_{env_id}.png")
    return rows


def sweep_cells(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean NRMSE and violating fraction per env, controller, axis and level (over scenarios and seeds)."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["env"], row["controller"], row["axis"], row["level"])].append(row)
    cells = []
    for (env_id, controller, axis, level), members in groups.items():
        violation = [max((v for k, v in m.items() if k.endswith(".violation_fraction")), default=0.0) for m in members]
        cells.append({"env": env_id, "controller": controller, "axis": axis, "level": level, "n": len(members),
                      "nrmse_pct": float(np.mean([m["nrmse_pct"] for m in members])), "violation_fraction": float(np.mean(violation))})
    return cells


def plot_heat_maps(cells: Sequence[dict[str, Any]], controllers: Sequence[str], env_id: str, path: Path) -> None:
    """NRMSE (top row) and violating-step percentage (bottom row) per parameter x perturbation, one column per controller."""
    from matplotlib.figure import Figure

    axes_names = MISMATCH_AXES[env_id]
    figure = Figure(figsize=(3.1 * len(controllers), 6.4))
    grid = np.atleast_2d(figure.subplots(2, len(controllers), squeeze=False))
    for column, controller in enumerate(controllers):
        for row, (key, label, scale) in enumerate((("nrmse_pct", "NRMSE %", 1.0), ("violation_fraction", "violating %", 100.0))):
            values = np.full((len(axes_names), len(MISMATCH_LEVELS)), np.nan)
            for cell in cells:
                if cell["controller"] == controller:
                    values[axes_names.index(cell["axis"]), MISMATCH_LEVELS.index(cell["level"])] = scale * cell[key]
            ax = grid[row, column]
            image = ax.imshow(values, cmap="viridis" if row == 0 else "magma", aspect="auto")
            for (i, j), value in np.ndenumerate(values):
                ax.text(j, i, f"{value:.1f}", ha="center", va="center", fontsize=7, color="white" if value < np.nanmax(values) * 0.6 else "black")
            ax.set_xticks(range(len(MISMATCH_LEVELS)), [f"{100 * v:+.0f}%" for v in MISMATCH_LEVELS], fontsize=7)
            ax.set_yticks(range(len(axes_names)), axes_names if column == 0 else [""] * len(axes_names), fontsize=8)
            ax.set_title(f"{display_name(controller)}: {label}", fontsize=9)
            figure.colorbar(image, ax=ax, fraction=0.046)
    figure.suptitle(f"{env_id}: controllers on the nominal model vs perturbed plants")
    figure.tight_layout()
    save_figure(figure, path)


def main(argv: EvaluateArgs | Sequence[str] | None = None) -> int:
    """Run ``evaluate.py``; return the exit code (2 for a bad request, printed to stderr)."""
    try:
        args = argv if isinstance(argv, EvaluateArgs) else parse_args(argv)
        if args.reproduce_seed:
            folder = prepare_folder(args)
            run_reproduce(folder, args)
            print(f"results in {folder}")
            return 0
        plan = validate(args)
        if args.sweep not in (None, "mismatch"):
            raise EvaluationError(f"unknown sweep {args.sweep!r}; valid sweeps are ['mismatch']")
        folder = prepare_folder(args)
        if args.sweep == "mismatch":
            mismatch_sweep(args, plan, folder)
        else:
            sweep(args, plan, folder)
        print(f"results in {folder}")
        return 0
    except EvaluationError as err:
        print(f"evaluate.py: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
