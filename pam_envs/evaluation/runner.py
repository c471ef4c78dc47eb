"""A sweep as a whole: its arguments, its checked plan and jobs, running them into a run folder, its result files.

What ``evaluate.py`` runs, as a library: :class:`EvaluateArgs` (the sweep's
options, one field each, with its docstring as the command line's help),
:func:`plan` (every check before anything runs), :func:`jobs_of`,
:func:`run_sweep` (the episodes, their log, the files and figures),
:func:`resumed` (an interrupted run's own arguments and kept rows) and
:func:`run_report`. Nothing here imports the controllers: the script passes
them in as :class:`Controllers`.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, cast

import gymnasium as gym
import numpy as np
import tyro

from pam_envs.emg import EMGChain, EMGReference
from pam_envs.evaluation import benchmark, plots, results
from pam_envs.evaluation.backends import BACKENDS
from pam_envs.evaluation.benchmark import BenchmarkArgs
from pam_envs.evaluation.report import reproduce
from pam_envs.evaluation.runs import PARTIAL, RUN_FILE, PartialLog, csv_text, json_text, read_partial, run_metadata, write_atomic
from pam_envs.evaluation.scenarios import DEFAULT_SCENARIOS, Recording, scenario
from pam_envs.evaluation.sweep import (
    MISMATCH_AXES,
    MISMATCH_LEVELS,
    Job,
    PolicyFactory,
    job_key,
    mismatch_jobs,
    paired_jobs,
    run_episodes,
    sweep_cells,
)
from pam_envs.evaluation.sweep import env_options as sweep_env_options
from pam_envs.recordings import EMGRecording
from pam_envs.references import ReferenceSpec
from pam_envs.tracking import TrackingEnv

__all__ = [
    "EMG_FLAGS",
    "BenchmarkArgs",
    "Controllers",
    "EvaluateArgs",
    "MismatchArgs",
    "ReportArgs",
    "ResumeArgs",
    "benchmark_job_list",
    "benchmark_notes",
    "benchmark_plan",
    "columns_document",
    "emg_chain",
    "env_options",
    "episode_env",
    "jobs_of",
    "plan",
    "recording_of",
    "recording_summary",
    "resumed",
    "row_key",
    "run_benchmark",
    "run_report",
    "run_sweep",
]

EMG_FLAGS = {"rate": "--emg-rate HZ", "channel": "--emg-channel K", "channels": "--emg-channel AGONIST ANTAGONIST"}
"""What the EMG file's messages ask for, in the command's flags (``load_recording``'s arguments in Python)."""


@dataclass(frozen=True)
class Controllers:
    """What a sweep needs of the controllers, from the script (``pam_envs`` never imports them).

    Parameters
    ----------
    make : PolicyFactory
        ``make(spec, env)``: the policy of a spec (``controllers.make_policy``); must pickle for worker processes.
    expand : callable
        ``expand(env_id, requested, preview=..., agents=...)``: the checked specs to run on an env
        (``controllers.registry.controllers_for``); raises ValueError naming a bad one.
    label : callable
        A spec's short name for tables and figures.
    group : callable, optional
        A spec's group of training seeds, ``(group, seed)`` or None (``controllers.agents.seed_group``).
    shipped : callable, optional
        ``shipped(env_id)``: the specs of the env's shipped agents and groups of training seeds
        (``controllers.agents.shipped_agents``, ``shipped_groups``).
    fronts : callable, optional
        ``fronts(env_id)``: the env's groups of training seeds for the trade-off fronts, each with the reward move
        weight it learned, ``[(spec, rate_weight), ...]`` (``controllers.agents.front_groups``).
    """

    make: PolicyFactory
    expand: Callable[..., list[str]]
    label: Callable[[str], str] = str
    group: Callable[[str], tuple[str, int] | None] | None = None
    shipped: Callable[[str], list[str]] | None = None
    fronts: Callable[[str], list[tuple[str, float]]] | None = None


@dataclass(frozen=True)
class EvaluateArgs:
    """Every controller on the same episodes of every env and scenario (the default)."""

    envs: tuple[str, ...] = ("DCMotor-v0", "PAM-v0")
    """env ids to evaluate"""
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    """reference scenarios (signal names of pam_envs.signals)"""
    controllers: Annotated[
        tuple[str, ...],
        tyro.conf.arg(
            help_behavior_hint="(default: lqr mpc pid, and adaptive-, scheduled- and koopman-mpc on an env with a nonlinear model)"
        ),
    ] = ()
    """controller names, sb3:PATH, or your policy class as module:Class or file.py:Class (built by Class.from_env(env))"""
    seeds: int = 5
    """episodes per env x scenario x controller (seeds first-seed, first-seed + 1, ...)"""
    first_seed: int = 0
    """first episode seed"""
    preview: int = 1
    """reference preview P given to every controller (information parity)"""
    noise: float = 0.0
    """measurement noise std as a fraction of each bounded state's bound span"""
    disturbance: str | None = None
    """load disturbance: a signal name (step, random, ...) or a constant"""
    mismatch: float = 0.0
    """relative parameter spread of the simulated plant (parameter_spread)"""
    duration: Annotated[float | None, tyro.conf.arg(help_behavior_hint="(default: each env's own)")] = None
    """episode length [s]"""
    emg_file: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: the shipped 12 s simulated sample)")] = None
    """your EMG recording for the emg-file scenario: a NinaPro-style .mat, a .csv or a .npy, samples x channels"""
    emg_channel: tuple[int, ...] | None = None
    """its channel (column) to use, or two (agonist antagonist) for an env with a signed range; needed when it has more than two"""
    emg_rate: float | None = None
    """its sampling rate [Hz], when the file does not say (a .mat's 'frequency')"""
    output: str = "results"
    """folder for the results"""
    run: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: a timestamp)")] = None
    """name of this run's subfolder"""
    overwrite: bool = False
    """replace the finished run already in --output/--run (without it, that run is kept and this one refused)"""
    workers: int = 1
    """parallel worker processes (with --backend ray: the local cluster's CPUs)"""
    batch: int = 1
    """run up to this many seeds of an env x scenario x controller as one batched rollout (the native batched env, one predict for all seeds where a policy's batched predict is exact): the same rows, faster from about 16 seeds (README); predict times are then per observation"""
    backend: str = "local"
    """where episodes run: local (this process, or a process pool with --workers) or ray (one Ray task per episode, or per batch; pip install "pam-envs[ray]")"""
    address: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: a local cluster for this run)")] = None
    """with --backend ray: a running cluster (auto, or HOST:PORT)"""
    agents: bool = True
    """add the agents shipped in agents/<env>/"""
    plots: bool = True
    """draw the figures"""
    progress: bool = True
    """show a progress bar on stderr (--no-progress: none, for logs and CI)"""


@dataclass(frozen=True)
class MismatchArgs(EvaluateArgs):
    """Controllers designed on the nominal model against perturbed plants and load steps (heat maps)."""


@dataclass(frozen=True)
class ReportArgs:
    """The report's experiments S1-S6 on the "report" presets, its figures, and its claims checked."""

    output: str = "results"
    """folder for the results"""
    run: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: a timestamp)")] = None
    """name of this run's subfolder"""
    overwrite: bool = False
    """replace the finished run already in --output/--run (without it, that run is kept and this one refused)"""
    plots: bool = True
    """draw the figures"""


@dataclass(frozen=True)
class ResumeArgs:
    """Finish an interrupted sweep, mismatch sweep or benchmark from its kept episodes, with its own arguments."""

    folder: tyro.conf.Positional[str]
    """the run's folder (or its name under --output)"""
    output: str = "results"
    """where to look for a run given by name"""
    workers: int = 1
    """parallel worker processes (with --backend ray: the local cluster's CPUs)"""
    batch: int = 1
    """seeds of a cell run as one batched rollout (as the sweep's --batch)"""
    backend: str = "local"
    """local or ray"""
    address: str | None = None
    """with --backend ray: a running cluster"""
    plots: bool = True
    """draw the figures (only if the run drew them)"""
    progress: bool = True
    """show a progress bar on stderr"""


def env_options(args: EvaluateArgs) -> dict[str, dict[str, Any]]:
    """The ``gym.make`` options of each env of the sweep (shared by every controller).

    Parameters
    ----------
    args : EvaluateArgs

    Returns
    -------
    dict of str to dict
        Per env id.
    """
    return {
        env_id: sweep_env_options(
            env_id,
            preview=args.preview,
            mismatch=args.mismatch,
            noise=args.noise,
            disturbance=args.disturbance,
            duration=args.duration,
        )
        for env_id in args.envs
    }


def recording_of(args: EvaluateArgs) -> Recording | None:
    """The ``emg-file`` scenario's recording (None: the shipped sample).

    Parameters
    ----------
    args : EvaluateArgs

    Returns
    -------
    Recording or None
    """
    if args.emg_file is None:
        return None
    return Recording(str(Path(args.emg_file).expanduser().resolve()), args.emg_channel, args.emg_rate)


def plan(args: EvaluateArgs, controllers: Controllers) -> dict[str, list[str]]:
    """Every check of a sweep before anything runs; the controllers to run on each env.

    Parameters
    ----------
    args : EvaluateArgs
    controllers : Controllers
        Whose ``expand`` checks and expands the specs of each env.

    Returns
    -------
    dict of str to list of str
        The checked specs per env id.

    Raises
    ------
    ValueError
        Naming a bad env, scenario, count, option, recording or controller, and the fix.
    """
    known = sorted(k for k, spec in gym.registry.items() if str(spec.entry_point).startswith("pam_envs"))
    for env_id in args.envs:
        if env_id not in known:
            raise ValueError(f"unknown env {env_id!r}; valid envs are {known}")
    for name in args.scenarios:
        scenario(name)
    for name, value in [("seeds", args.seeds), ("workers", args.workers), ("batch", args.batch), ("preview", args.preview)]:
        if value < 1:
            raise ValueError(f"--{name} must be >= 1, got {value}")
    if args.backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {list(BACKENDS)}, got {args.backend!r}")
    if args.backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError('--backend ray needs Ray: `pip install "pam-envs[ray]"` (or `pip install ray`)')
    if args.address is not None and args.backend != "ray":
        raise ValueError("--address is the Ray cluster of --backend ray; give --backend ray too")
    if args.first_seed < 0:
        raise ValueError(f"--first-seed must be >= 0 (Gymnasium's seeds are), got {args.first_seed}")
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise ValueError(f"--noise must be a finite fraction >= 0 of each bounded state's span, got {args.noise}")
    if not 0.0 <= args.mismatch < 1.0:
        raise ValueError(f"--mismatch must be in [0, 1) (a relative parameter spread), got {args.mismatch}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.emg_file is None and (args.emg_channel is not None or args.emg_rate is not None):
        raise ValueError("--emg-channel and --emg-rate describe the file of --emg-file; give it too")
    if args.emg_file is not None and "emg-file" not in args.scenarios:
        raise ValueError(
            f"--emg-file is the emg-file scenario's recording; add emg-file to --scenarios (got {list(args.scenarios)})"
        )
    if args.emg_rate is not None and not (math.isfinite(args.emg_rate) and args.emg_rate > 0):
        raise ValueError(f"--emg-rate must be a positive sampling rate [Hz], got {args.emg_rate}")
    recording = recording_of(args)
    if recording is not None:
        try:
            loaded = EMGReference.from_file(recording.path, channels=recording.channels, rate=recording.rate, names=EMG_FLAGS)
        except (ValueError, OSError) as err:
            raise ValueError(f"--emg-file {args.emg_file}: {err}") from None
        source = cast(EMGRecording, loaded.source)
        if args.emg_channel is None:
            for env_id in args.envs:
                low, high = cast(TrackingEnv, gym.make(env_id).unwrapped).reference_range
                signed = bool(low[0] < 0 < high[0])
                if source.emg.shape[1] == 2 and not signed:
                    print(
                        f"evaluate.py: note: {env_id} drives one muscle (a one-sided range): emg-file uses channel 0 of "
                        f"{Path(str(args.emg_file)).name} alone; {EMG_FLAGS['channel']} chooses another",
                        file=sys.stderr,
                    )
                elif source.emg.shape[1] == 1 and signed:
                    print(
                        f"evaluate.py: note: {env_id}'s range is signed: one channel drives it one way only (rest to its top); "
                        f"{EMG_FLAGS['channels']} gives both ways",
                        file=sys.stderr,
                    )
    # Every env of every scenario once, as the sweep will make it: what the envs refuse (a disturbance
    # name, a duration shorter than a sample, ...) is refused here, before the results folder exists.
    for env_id, options in env_options(args).items():
        for name in args.scenarios:
            try:
                scenario(name).make_env(env_id, recording=recording, **options).reset(seed=args.first_seed)
            except (ValueError, TypeError) as err:
                raise ValueError(f"{env_id}, scenario {name}: {err}") from None
    return {
        env_id: controllers.expand(env_id, args.controllers, preview=args.preview, agents=args.agents) for env_id in args.envs
    }


def jobs_of(args: EvaluateArgs, controllers: dict[str, list[str]]) -> list[Job]:
    """The episodes of a sweep (paired, or the mismatch grid for :class:`MismatchArgs`), in table order.

    Parameters
    ----------
    args : EvaluateArgs
    controllers : dict of str to list of str
        :func:`plan`'s specs per env.

    Returns
    -------
    list of Job
    """
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    options = env_options(args)
    if isinstance(args, MismatchArgs):
        return mismatch_jobs(controllers, args.scenarios, seeds, options, recording=recording_of(args))
    return paired_jobs(controllers, args.scenarios, seeds, options, trace_seed=args.first_seed, recording=recording_of(args))


def row_key(row: dict[str, Any]) -> tuple[Any, ...]:
    """:func:`job_key` of the job a row came from.

    Parameters
    ----------
    row : dict

    Returns
    -------
    tuple
    """
    return (row["env"], row["scenario"], row["controller"], row["seed"], *(row[k] for k in ("axis", "level") if k in row))


def resumed(args: ResumeArgs) -> tuple[Path, EvaluateArgs | BenchmarkArgs, list[dict[str, Any]]]:
    """An interrupted run's folder, its own arguments (with this call's workers, batch, backend and plots) and its kept rows.

    Parameters
    ----------
    args : ResumeArgs

    Returns
    -------
    folder : Path
    arguments : EvaluateArgs, MismatchArgs or BenchmarkArgs
    rows : list of dict

    Raises
    ------
    ValueError
        If the folder holds no run, or no interrupted one.
    """
    folder = Path(args.folder)
    if not (folder / RUN_FILE).is_file() and (Path(args.output) / folder).is_dir():
        folder = Path(args.output) / folder  # a run's name under --output
    try:
        stored = json.loads((folder / RUN_FILE).read_text())
    except FileNotFoundError:
        raise ValueError(f"{folder} holds no evaluate.py run to resume (no {RUN_FILE}); give the run's folder") from None
    kind = {"mismatch": MismatchArgs, "benchmark": BenchmarkArgs}.get(stored["command"], EvaluateArgs)
    fields = {f.name for f in dataclasses.fields(kind)}
    arguments: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in stored["arguments"].items() if k in fields}
    given = dict(
        workers=args.workers,
        batch=args.batch,
        plots=args.plots and arguments.get("plots", True),
        backend=args.backend,
        address=args.address,
        progress=args.progress,
    )
    arguments.update({k: v for k, v in given.items() if k in fields})  # a benchmark has no batch, backend or plots
    if not (folder / PARTIAL).is_file():
        raise ValueError(f"{folder} holds no interrupted run ({PARTIAL} is gone: the run finished); nothing to resume")
    return folder, kind(**arguments), read_partial(folder / PARTIAL)


def run_sweep(
    args: EvaluateArgs,
    specs: dict[str, list[str]],
    jobs: Sequence[Job],
    folder: Path,
    controllers: Controllers,
    repository: Path,
    done: Sequence[dict[str, Any]] = (),
) -> list[dict[str, Any]]:
    """Run the jobs (:func:`jobs_of`) not ``done``, log each row as it finishes, then write the result files and figures.

    Parameters
    ----------
    args : EvaluateArgs
    specs : dict of str to list of str
        :func:`plan`'s controllers per env.
    jobs : sequence of Job
    folder : Path
        The claimed run folder.
    controllers : Controllers
    repository : Path
        Whose commit the run's metadata records.
    done : sequence of dict
        Rows an interrupted run kept (``resume``).

    Returns
    -------
    list of dict
        Every row, in the jobs' order.
    """
    mismatch = isinstance(args, MismatchArgs)
    order = {job_key(j): i for i, j in enumerate(jobs)}
    kept = {row_key(row): row for row in done}
    # A kept episode of the traced seed runs again for its trace only (its row stays the kept one).
    todo = [j for j in jobs if job_key(j) not in kept or (j.keep_trace and args.plots)]
    rows, traces = list(kept.values()), []
    with PartialLog(folder / PARTIAL, append=bool(done)) as log:
        for row, episode in run_episodes(
            todo,
            controllers.make,
            args.workers,
            progress=("mismatch sweep" if mismatch else "episodes") if args.progress else None,
            label=controllers.label,
            backend=args.backend,
            address=args.address,
            batch=args.batch,
        ):
            if row_key(row) not in kept:
                log.write(row)
                rows.append(row)
            traces += [] if episode is None else [episode]
        rows.sort(key=lambda r: order[row_key(r)])
        meta = run_metadata(dataclasses.asdict(args), repository)
        if "emg-file" in args.scenarios:
            meta["recording"] = recording_summary(args)
        write_atomic(folder / "columns.md", columns_document(rows, args.batch))
        if mismatch:
            cells = sweep_cells(rows)
            write_atomic(folder / "sweep.csv", csv_text(rows))
            write_atomic(folder / "summary.json", json_text({**meta, "sweep": cells}))
            print(results.format_mismatch_table(cells, specs, label=controllers.label))
        else:
            summary = results.summary_rows(rows, group=controllers.group)
            print(results.format_table(summary, label=controllers.label))
            write_atomic(folder / "episodes.csv", csv_text(rows))
            write_atomic(folder / "summary.csv", csv_text(summary))
            write_atomic(
                folder / "constraints.md",
                results.format_constraint_table(summary, controllers.label, results.constraint_units(args.envs)),
            )
            write_atomic(folder / "summary.json", json_text({**meta, "summary": summary}))
        log.finish()
    if args.plots and mismatch:
        plots.mismatch_figures(sweep_cells(rows), specs, MISMATCH_AXES, MISMATCH_LEVELS, folder, label=controllers.label)
    elif args.plots:
        options = env_options(args)
        chains = {
            (env_id, name): emg_chain(args, env_id, name, args.first_seed, options)
            for env_id in args.envs
            for name in args.scenarios
            if name in ("emg", "emg-file")
        }
        plots.sweep_figures(rows, traces, chains, folder, label=controllers.label)
    return rows


def columns_document(rows: Sequence[dict[str, Any]], batch: int = 1) -> str:
    """``columns.md``: what every column of the run's CSV means, in each env's units (and how a batched run timed ``predict``).

    Parameters
    ----------
    rows : sequence of dict
    batch : int
        The run's ``--batch``.

    Returns
    -------
    str
    """
    parts = ["# Columns of episodes.csv / sweep.csv\n"]
    if batch > 1:
        parts.append(
            f"\nThis run batched up to {batch} seeds per rollout (`--batch {batch}`): a controller whose batched predict "
            "is exact (LQR, MPC, PID and the filters around them) predicted every seed in one call, and its `predict_*` "
            "columns are that call's wall time over the seeds, per step (the cost per observation, not one call's latency). "
            "Other policies (agents, your own) predicted one seed per call, as in an unbatched run.\n"
        )
    for env_id in dict.fromkeys(r["env"] for r in rows):
        plant = cast(TrackingEnv, gym.make(env_id).unwrapped).plant
        columns = list(dict.fromkeys(k for r in rows if r["env"] == env_id for k in r))
        parts.append(
            f"\n## {env_id}\n\n" + results.columns_text(columns, plant.units, plant.output_names[0], plant.input_names[0])
        )
    return "".join(parts)


def episode_env(
    args: EvaluateArgs, env_id: str, name: str, seed: int, options: dict[str, dict[str, Any]] | None = None
) -> tuple[TrackingEnv, ReferenceSpec]:
    """The env of a scenario reset as the sweep's episode of ``seed``, and the spec its reference was drawn on.

    Parameters
    ----------
    args : EvaluateArgs
    env_id, name : str
        The env and the scenario.
    seed : int
    options : dict, optional
        :func:`env_options` of ``args``, made here if not given.

    Returns
    -------
    env : TrackingEnv
    spec : ReferenceSpec
    """
    options = env_options(args) if options is None else options
    env = scenario(name).make_env(env_id, recording=recording_of(args), **options[env_id])
    _, info = env.reset(seed=seed)
    core = cast(TrackingEnv, env.unwrapped)
    return core, core.reference_spec(info["output"])


def emg_chain(
    args: EvaluateArgs, env_id: str, name: str, seed: int, options: dict[str, dict[str, Any]] | None = None
) -> tuple[EMGChain, str]:
    """The EMG chain of the sweep's episode of ``seed`` in an EMG scenario (its source, its reference), and its unit.

    Parameters
    ----------
    args : EvaluateArgs
    env_id, name : str
        The env and the EMG scenario.
    seed : int
    options : dict, optional
        :func:`env_options` of ``args``, made here if not given.

    Returns
    -------
    chain : EMGChain
    unit : str
        The reference's unit.
    """
    core, spec = episode_env(args, env_id, name, seed, options)
    generator = cast(EMGReference, core.reference)
    return generator.chain(spec, np.random.default_rng(core.stream_seeds["reference"])), core.plant.output_units[0]


def recording_summary(args: EvaluateArgs) -> dict[str, Any]:
    """The ``emg-file`` scenario's recording in ``summary.json``: file, channels, rate, and each episode's segment.

    Parameters
    ----------
    args : EvaluateArgs

    Returns
    -------
    dict
    """
    recording = recording_of(args) or Recording()
    source = recording.reference().source
    assert isinstance(source, EMGRecording)
    segments = []
    used = {}
    options = env_options(args)
    for env_id in args.envs:
        used[env_id] = list(emg_chain(args, env_id, "emg-file", args.first_seed, options)[0].channels)
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            core, spec = episode_env(args, env_id, "emg-file", seed, options)
            generator = cast(EMGReference, core.reference)
            start, end = cast(tuple[float, float], generator.segment(spec, np.random.default_rng(core.stream_seeds["reference"])))
            segments.append({"env": env_id, "seed": seed, "start_s": start, "end_s": end})
    return {
        "path": recording.path,
        "channels": recording.channels,
        "rate_hz": source.rate,
        "duration_s": source.duration,
        "channels_used": used,
        "segments": segments,
    }


def run_report(args: ReportArgs, folder: Path, make_policy: PolicyFactory, repository: Path) -> list[dict[str, Any]]:
    """S1-S6: print the claims, write ``claims.csv``, ``summary.json`` and the report's figures.

    Parameters
    ----------
    args : ReportArgs
    folder : Path
        The claimed run folder.
    make_policy : PolicyFactory
    repository : Path
        Whose commit the run's metadata records.

    Returns
    -------
    list of dict
        The claims, each with what was measured and whether it holds.
    """
    rows = reproduce(make_policy, folder if args.plots else None)
    width = max(len(r["claim"]) for r in rows)
    for row in rows:
        print(f"{row['experiment']:3s} {row['claim']:{width}s}  {row['holds']:13s}  {row['measured']}")
    write_atomic(folder / "claims.csv", csv_text(rows))
    write_atomic(folder / "summary.json", json_text({**run_metadata(dataclasses.asdict(args), repository), "claims": rows}))
    return rows


def benchmark_plan(args: BenchmarkArgs, controllers: Controllers) -> dict[tuple[str, str], list[str]]:
    """Every check of a benchmark run before anything runs; its methods per env and setting.

    Parameters
    ----------
    args : BenchmarkArgs
    controllers : Controllers
        Whose ``expand`` checks the specs and ``shipped`` names the agents.

    Returns
    -------
    dict of (env id, setting) to list of str

    Raises
    ------
    ValueError
        Naming a bad env, task or count and the fix.
    """
    for env_id in args.envs:
        if env_id not in benchmark.ENVS:
            raise ValueError(f"{env_id!r} is not an env of {benchmark.SUITE}; its envs are {list(benchmark.ENVS)}")
    for task in args.tasks:
        if task not in benchmark.TASKS:
            raise ValueError(f"{task!r} is not a task of {benchmark.SUITE}; its tasks are {list(benchmark.TASKS)}")
    if not 1 <= args.episodes <= len(benchmark.SEEDS):
        raise ValueError(f"--episodes must be in 1..{len(benchmark.SEEDS)} (the suite's fixed seeds), got {args.episodes}")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    shipped = controllers.shipped or (lambda env_id: [])
    agents = {env_id: shipped(env_id) for env_id in args.envs}
    plan = benchmark.plan_methods(args, controllers.expand, lambda env_id: agents[env_id])
    for (env_id, setting), methods in plan.items():
        if setting == "none" and args.agents:
            # The filtered RL row: the env's first shipped agent trained without preview, behind the safety filter.
            for agent in agents[env_id]:
                try:
                    plan[env_id, setting] = methods + controllers.expand(env_id, [f"filtered:{agent}"], agents=False)
                    break
                except ValueError:
                    continue  # trained with a preview: an agent of setting 'delay'
    return plan


def front_agents(args: BenchmarkArgs, controllers: Controllers) -> dict[str, list[tuple[str, float]]]:
    """The learned points of each env's trade-off fronts: the seeds of its fronts groups, each at its move weight.

    Parameters
    ----------
    args : BenchmarkArgs
    controllers : Controllers
        Whose ``fronts`` names the groups and ``expand`` checks their seeds (without preview: setting ``none``).

    Returns
    -------
    dict of env id to list of (spec, rate_weight)
        Empty without ``--agents`` or ``--fronts``.
    """
    if not (args.agents and args.fronts and controllers.fronts):
        return {}
    return {
        env_id: [
            (member, weight)
            for spec, weight in controllers.fronts(env_id)
            for member in controllers.expand(env_id, [spec], preview=1, agents=False)
        ]
        for env_id in args.envs
    }


def benchmark_job_list(
    args: BenchmarkArgs, plan: dict[tuple[str, str], list[str]], controllers: Controllers, done: Sequence[dict[str, Any]] = ()
) -> list[Job]:
    """A benchmark run's episodes, checked against the rows an interrupted run kept.

    Parameters
    ----------
    args : BenchmarkArgs
    plan : dict
        :func:`benchmark_plan`.
    controllers : Controllers
    done : sequence of dict
        Rows an interrupted run kept.

    Returns
    -------
    list of Job

    Raises
    ------
    ValueError
        If a kept row is not an episode of this run (agents or models changed since it was interrupted).
    """
    group = controllers.group or benchmark.no_group
    jobs = benchmark.benchmark_jobs(args, plan, benchmark.is_learned, group, front_agents(args, controllers))
    planned = {job_key(j) for j in jobs}
    strays = [benchmark.row_key(row) for row in done if benchmark.row_key(row) not in planned]
    if strays:
        raise ValueError(f"the kept episodes include {strays[0]}, which this run does not plan (were agents or models changed?)")
    return jobs


def run_benchmark(
    args: BenchmarkArgs,
    plan: dict[tuple[str, str], list[str]],
    folder: Path,
    controllers: Controllers,
    repository: Path,
    command: str = "python evaluate.py benchmark",
    done: Sequence[dict[str, Any]] = (),
) -> list[dict[str, Any]]:
    """Run the suite into ``folder``: ``episodes.csv``, ``headline.csv``, ``fronts.csv``, ``break_even.csv``, the figures,
    ``report.md``, ``report.html`` and ``summary.json``.

    Parameters
    ----------
    args : BenchmarkArgs
    plan : dict
        :func:`benchmark_plan`.
    folder : Path
        The claimed run folder.
    controllers : Controllers
    repository : Path
        Whose commit the run's metadata records.
    command : str
        The command line, for the report.
    done : sequence of dict
        Rows an interrupted run kept (``evaluate.py resume``): their episodes do not run again.

    Returns
    -------
    list of dict
        The headline table.
    """
    jobs = benchmark_job_list(args, plan, controllers, done)
    order = {job_key(j): i for i, j in enumerate(jobs)}
    kept = {benchmark.row_key(row): row for row in done}
    rows = list(kept.values())
    todo = [j for j in jobs if job_key(j) not in kept]
    with PartialLog(folder / PARTIAL, append=bool(done)) as log:
        for row, _ in run_episodes(
            todo, controllers.make, args.workers, progress="benchmark" if args.progress else None, label=controllers.label
        ):
            log.write(row)
            rows.append(row)
        rows.sort(key=lambda r: order[benchmark.row_key(r)])
        scored = benchmark.with_costs(rows)
        headline = benchmark.headline_table(scored, controllers.label, controllers.group)
        group = controllers.group or benchmark.no_group
        fronts = benchmark.fronts_table(scored, controllers.label, group)
        break_even = benchmark.break_even_table(scored, controllers.label, group)
        write_atomic(folder / "episodes.csv", csv_text(scored))
        write_atomic(folder / "headline.csv", csv_text(headline))
        write_atomic(folder / "fronts.csv", csv_text(fronts))
        write_atomic(folder / "break_even.csv", csv_text(break_even))
        figures = []
        for name, caption, figure in (
            (
                "profiles.png",
                "Performance profiles: the optimality gap's distribution per method over the linear envs' tasks",
                benchmark.profile_figure(scored, controllers.label),
            ),
            (
                "fronts.png",
                "Trade-off fronts: NRMSE against mean |du/dt|, the reward-matched MPC and the oracle swept over the move weight",
                benchmark.fronts_figure(fronts),
            ),
            (
                "break_even.png",
                "The break-even: J and NRMSE against the plant's parameter spread",
                benchmark.break_even_figure(break_even),
            ),
        ):
            if figure is not None:
                plots.save_figure(figure, folder / name)
                figures.append((name, caption))
        notes = benchmark_notes(args, plan)
        blocks = benchmark.report_blocks(headline, fronts, break_even, figures, command, notes)
        write_atomic(folder / "report.md", benchmark.markdown_text(blocks))
        write_atomic(folder / "report.html", benchmark.html_text(blocks, folder))
        meta = run_metadata(dataclasses.asdict(args), repository)
        write_atomic(folder / "summary.json", json_text({**meta, "suite": benchmark.SUITE, "headline": headline}))
        log.finish()
    return headline


def benchmark_notes(args: BenchmarkArgs, plan: dict[tuple[str, str], list[str]]) -> list[str]:
    """What a benchmark run leaves out, and why (the report's last section).

    Parameters
    ----------
    args : BenchmarkArgs
    plan : dict
        :func:`benchmark_plan`.

    Returns
    -------
    list of str
    """
    notes = []
    for env_id in args.envs:
        oracle = benchmark.ORACLE in plan[env_id, "delay"]
        if not benchmark.is_linear(env_id):
            notes.append(
                f"{env_id}'s oracle is a local optimum (an NLP, IPOPT from the best of the MPCs' episodes, at most 60 "
                f"iterations), on the first {benchmark.NONLINEAR_ORACLE_EPISODES} seeds in setting 'delay': its gaps are "
                "over those episodes, and a controller may beat it (the findings say where)."
                if oracle
                else f'{env_id} has no oracle row: its NLP needs CasADi (pip install "pam-envs[oracle]").'
            )
        learned = [m for m in plan[env_id, "delay"] if benchmark.is_learned(m)]
        if args.agents and not learned:
            notes.append(f"{env_id}: no shipped agent was trained with the delay's preview, so setting 'delay' has no RL row.")
    for env_id in (e for e in args.envs if "emg-file" in args.tasks and "emg-file" not in benchmark.env_tasks(e, args.tasks)):
        notes.append(
            f"{env_id} has no emg-file task: its patient's torque and intent need a flexor and an extensor EMG channel, "
            "and the recording has one."
        )
    if any("emg-file" in benchmark.env_tasks(e, args.tasks) for e in args.envs):
        notes.append(
            "emg-file is one person's biceps, one channel: the muscles' one-sided references come from it as the "
            "evaluator's emg-file makes them; the motor's signed range has no antagonist channel, so its references "
            "stay on the agonist's side."
        )
    if args.agents:
        notes.append(
            "A single shipped agent (sac, sac-dr, td3) is one training seed: its intervals are over episodes only. A "
            "`-seeds` group is its training seeds together: its runs are (training seed x episode) pairs; in the "
            "break-even its seeds share the suite's episodes (seed k of n runs every n-th), as many as a single agent's."
        )
    return notes
