"""Score every controller on the same episodes of every env and scenario; write files and plots.

    python evaluate.py                       # the default sweep: both linear envs, six scenarios, LQR / MPC / PID + shipped agents
    python evaluate.py --envs PAM-v0 --scenarios emg --controllers mpc pid --seeds 10   # options without a subcommand are the sweep's
    python evaluate.py mismatch --envs PAM-v0 --scenarios emg --controllers mpc mpc-of --seeds 2
    python evaluate.py reproduce-report      # the report's experiments S1-S6 and its claims
    python evaluate.py --resume results/RUN  # finish an interrupted sweep (mismatch too) from its kept episodes

All controllers see the same seeds, hence the same references, noise and
disturbances (paired). Results go to ``results/<run>/``: ``episodes.csv``
(one row per env x scenario x controller x seed), ``summary.csv`` (mean and
95 % bootstrap interval per metric), ``constraints.md`` (per constraint:
violating steps with intervals, peak excess), ``summary.json`` (also arguments,
versions, commit) and ``*.png``. Files appear only when complete; finished
episodes are kept in ``episodes.partial.jsonl`` while a sweep runs, and
``--resume`` runs only the episodes an interrupted sweep had not finished
(Ctrl-C stops a run at once, with exit code 130).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, cast

import gymnasium as gym
import numpy as np
import tyro

import pam_envs  # noqa: F401  (registers the ids)
from controllers.registry import DEFAULT_CONTROLLERS, controllers_for, display_name, make_policy
from pam_envs.emg import EMGChain, EMGReference
from pam_envs.evaluation import DEFAULT_SCENARIOS, plots, results, scenario, sweep
from pam_envs.evaluation.report import reproduce
from pam_envs.evaluation.scenarios import Recording
from pam_envs.recordings import EMGRecording
from pam_envs.references import ReferenceSpec
from pam_envs.tracking import TrackingEnv

ROOT = Path(__file__).resolve().parent
POLICIES = functools.partial(make_policy, root=ROOT)
"""The policy factory every run uses: ``controllers.make_policy`` with this checkout's ``models/``."""


@dataclass(frozen=True)
class EvaluateArgs:
    """Every controller on the same episodes of every env and scenario (the default)."""

    envs: tuple[str, ...] = ("DCMotor-v0", "PAM-v0")
    """env ids to evaluate"""
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    """reference scenarios (signal names of pam_envs.signals)"""
    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS
    """controller names, sb3:PATH, or your policy class as module:Class or file.py:Class (built by Class.from_env(env)); the default gains adaptive-, scheduled- and koopman-mpc on envs with a nonlinear model"""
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
    duration: float | None = None
    """episode length [s] (default: each env's own)"""
    emg_file: str | None = None
    """your EMG recording for the emg-file scenario: a NinaPro-style .mat, a .csv or a .npy, samples x channels (default: the shipped 12 s sample)"""
    emg_channel: tuple[int, ...] | None = None
    """its channel (column) to use, or two (agonist antagonist) for an env with a signed range; needed when it has more than two"""
    emg_rate: float | None = None
    """its sampling rate [Hz], when the file does not say (a .mat's 'frequency')"""
    output: str = "results"
    """folder for the results"""
    run: str | None = None
    """name of this run's subfolder (default: a timestamp)"""
    workers: int = 1
    """parallel worker processes (with --backend ray: the local cluster's CPUs)"""
    batch: int = 1
    """run up to this many seeds of an env x scenario x controller as one batched rollout (the native batched env, one predict for all seeds where a policy's batched predict is exact): the same rows, faster from about 16 seeds (README); predict times are then per observation"""
    backend: str = "local"
    """where episodes run: local (this process, or a process pool with --workers) or ray (one Ray task per episode, or per batch; pip install "pam-envs[ray]")"""
    address: str | None = None
    """with --backend ray: a running cluster (auto, or HOST:PORT); default: a local cluster for this run"""
    agents: bool = True
    """add the agents shipped in agents/<env>/"""
    plots: bool = True
    """draw the figures"""
    resume: str | None = None
    """finish the interrupted run in this folder (or this run name under --output) with its own arguments; only --workers, --batch, --backend, --address, --no-plots and --output may be given with it"""


@dataclass(frozen=True)
class MismatchArgs(EvaluateArgs):
    """Controllers designed on the nominal model against perturbed plants and load steps (heat maps)."""


@dataclass(frozen=True)
class ReportArgs:
    """The report's experiments S1-S6 on the "report" presets, its figures, and its claims checked."""

    output: str = "results"
    """folder for the results"""
    run: str | None = None
    """name of this run's subfolder (default: a timestamp)"""
    plots: bool = True
    """draw the figures"""


Command = (
    Annotated[EvaluateArgs, tyro.conf.subcommand("sweep")]
    | Annotated[MismatchArgs, tyro.conf.subcommand("mismatch")]
    | Annotated[ReportArgs, tyro.conf.subcommand("reproduce-report")]
)


def parse_args(argv: Sequence[str] | None = None) -> EvaluateArgs | ReportArgs:
    """Command line -> arguments; options given without a subcommand are the sweep's."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # `python evaluate.py --envs ...` (no subcommand) means the sweep, as before the subcommands existed.
    if argv and argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
        argv.insert(0, "sweep")
    return tyro.cli(Command, args=argv, default=EvaluateArgs(), prog="evaluate.py", description=__doc__)


def env_options(args: EvaluateArgs) -> dict[str, dict[str, Any]]:
    """The ``gym.make`` options of each env of the sweep (shared by every controller)."""
    return {
        env_id: sweep.env_options(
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
    """The ``emg-file`` scenario's recording (None: the shipped sample)."""
    if args.emg_file is None:
        return None
    return Recording(str(Path(args.emg_file).expanduser().resolve()), args.emg_channel, args.emg_rate)


def plan(args: EvaluateArgs) -> dict[str, list[str]]:
    """The checked controllers of every env; raises ValueError naming a bad env, scenario, count or controller."""
    known = sorted(k for k, spec in gym.registry.items() if str(spec.entry_point).startswith("pam_envs"))
    for env_id in args.envs:
        if env_id not in known:
            raise ValueError(f"unknown env {env_id!r}; valid envs are {known}")
    for name in args.scenarios:
        scenario(name)
    for name, value in [("seeds", args.seeds), ("workers", args.workers), ("batch", args.batch), ("preview", args.preview)]:
        if value < 1:
            raise ValueError(f"--{name} must be >= 1, got {value}")
    if args.backend not in ("local", "ray"):
        raise ValueError(f"--backend must be local or ray, got {args.backend!r}")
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
            recording.reference()
        except (ValueError, OSError, IndexError) as err:
            raise ValueError(f"--emg-file {args.emg_file}: {err}") from None
    # Every env of every scenario once, as the sweep will make it: what the envs refuse (a disturbance
    # name, a duration shorter than a sample, ...) is refused here, before the results folder exists.
    for env_id, options in env_options(args).items():
        for name in args.scenarios:
            try:
                scenario(name).make_env(env_id, recording=recording, **options).reset(seed=args.first_seed)
            except (ValueError, TypeError) as err:
                raise ValueError(f"{env_id}, scenario {name}: {err}") from None
    return {
        env_id: controllers_for(env_id, args.controllers, preview=args.preview, agents=args.agents, root=ROOT)
        for env_id in args.envs
    }


def jobs_of(args: EvaluateArgs, controllers: dict[str, list[str]]) -> list[sweep.Job]:
    """The episodes of a sweep (paired, or the mismatch grid for :class:`MismatchArgs`), in table order."""
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    options = env_options(args)
    if isinstance(args, MismatchArgs):
        return sweep.mismatch_jobs(controllers, args.scenarios, seeds, options, recording=recording_of(args))
    return sweep.paired_jobs(
        controllers, args.scenarios, seeds, options, trace_seed=args.first_seed, recording=recording_of(args)
    )


def job_key(job: sweep.Job) -> tuple[Any, ...]:
    """What names a job's episode: env, scenario, controller, seed and its mismatch cell."""
    return (job.env_id, job.scenario, job.controller, job.seed, *job.extra.values())


def row_key(row: dict[str, Any]) -> tuple[Any, ...]:
    """:func:`job_key` of the job a row came from."""
    return (row["env"], row["scenario"], row["controller"], row["seed"], *(row[k] for k in ("axis", "level") if k in row))


def resume(args: EvaluateArgs) -> tuple[EvaluateArgs, list[dict[str, Any]]]:
    """An interrupted run's own arguments (with this call's ``--workers`` and ``--no-plots``) and its kept rows."""
    folder = Path(cast(str, args.resume))
    if not (folder / results.RUN_FILE).is_file() and (Path(args.output) / folder).is_dir():
        folder = Path(args.output) / folder  # a run's name under --output
    given = {
        f.name
        for f in dataclasses.fields(EvaluateArgs)
        if getattr(args, f.name) != f.default
        and f.name not in ("resume", "workers", "batch", "plots", "output", "backend", "address")
    }
    if given:
        raise ValueError(f"--resume reruns the run's own arguments; drop {sorted('--' + g.replace('_', '-') for g in given)}")
    try:
        stored = json.loads((folder / results.RUN_FILE).read_text())
    except FileNotFoundError:
        raise ValueError(f"{folder} holds no evaluate.py run to resume (no {results.RUN_FILE}); give the run's folder") from None
    kind = MismatchArgs if stored["command"] == "mismatch" else EvaluateArgs
    fields = {f.name: f for f in dataclasses.fields(kind)}
    arguments: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in stored["arguments"].items() if k in fields}
    arguments.update(
        workers=args.workers,
        batch=args.batch,
        plots=args.plots and arguments.get("plots", True),
        resume=str(folder),
        backend=args.backend,
        address=args.address,
    )
    if not (folder / results.PARTIAL).is_file():
        raise ValueError(f"{folder} holds no interrupted run ({results.PARTIAL} is gone: the run finished); nothing to resume")
    return kind(**arguments), results.read_partial(folder / results.PARTIAL)


def run_sweep(
    args: EvaluateArgs,
    controllers: dict[str, list[str]],
    jobs: Sequence[sweep.Job],
    folder: Path,
    done: Sequence[dict[str, Any]] = (),
) -> list[dict[str, Any]]:
    """Run the jobs (:func:`jobs_of`) not ``done``, log each row as it finishes, then write the result files and figures."""
    mismatch = isinstance(args, MismatchArgs)
    order = {job_key(j): i for i, j in enumerate(jobs)}
    kept = {row_key(row): row for row in done}
    # A kept episode of the traced seed runs again for its trace only (its row stays the kept one).
    todo = [j for j in jobs if job_key(j) not in kept or (j.keep_trace and args.plots)]
    rows, traces = list(kept.values()), []
    with results.PartialLog(folder / results.PARTIAL, append=bool(done)) as log:
        for row, episode in sweep.run_episodes(
            todo,
            POLICIES,
            args.workers,
            progress="mismatch sweep" if mismatch else "episodes",
            label=display_name,
            backend=args.backend,
            address=args.address,
            batch=args.batch,
        ):
            if row_key(row) not in kept:
                log.write(row)
                rows.append(row)
            traces += [] if episode is None else [episode]
        rows.sort(key=lambda r: order[row_key(r)])
        meta = results.run_metadata(dataclasses.asdict(args), ROOT)
        if "emg-file" in args.scenarios:
            meta["recording"] = recording_summary(args)
        results.write_atomic(folder / "columns.md", columns_document(rows, args.batch))
        if mismatch:
            cells = sweep.sweep_cells(rows)
            results.write_atomic(folder / "sweep.csv", results.csv_text(rows))
            results.write_atomic(folder / "summary.json", results.json_text({**meta, "sweep": cells}))
            print(results.format_mismatch_table(cells, controllers, label=display_name))
        else:
            summary = results.summary_rows(rows)
            print(results.format_table(summary, label=display_name))
            results.write_atomic(folder / "episodes.csv", results.csv_text(rows))
            results.write_atomic(folder / "summary.csv", results.csv_text(summary))
            results.write_atomic(folder / "constraints.md", results.format_constraint_table(summary, label=display_name))
            results.write_atomic(folder / "summary.json", results.json_text({**meta, "summary": summary}))
        log.finish()
    if args.plots and mismatch:
        plots.mismatch_figures(
            sweep.sweep_cells(rows), controllers, sweep.MISMATCH_AXES, sweep.MISMATCH_LEVELS, folder, label=display_name
        )
    elif args.plots:
        options = env_options(args)
        chains = {
            (env_id, name): emg_chain(args, env_id, name, args.first_seed, options)
            for env_id in args.envs
            for name in args.scenarios
            if name in ("emg", "emg-file")
        }
        plots.sweep_figures(rows, traces, chains, folder, label=display_name)
    return rows


def columns_document(rows: Sequence[dict[str, Any]], batch: int = 1) -> str:
    """``columns.md``: what every column of the run's CSV means, in each env's units (and how a batched run timed ``predict``)."""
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


def _episode_env(
    args: EvaluateArgs, env_id: str, name: str, seed: int, options: dict[str, dict[str, Any]] | None = None
) -> tuple[TrackingEnv, ReferenceSpec]:
    """The env of a scenario reset as the sweep's episode of ``seed``, and the spec its reference was drawn on.

    ``options`` is :func:`env_options` of ``args``, made here if not given.
    """
    options = env_options(args) if options is None else options
    env = scenario(name).make_env(env_id, recording=recording_of(args), **options[env_id])
    _, info = env.reset(seed=seed)
    core = cast(TrackingEnv, env.unwrapped)
    return core, core.reference_spec(info["output"])


def emg_chain(
    args: EvaluateArgs, env_id: str, name: str, seed: int, options: dict[str, dict[str, Any]] | None = None
) -> tuple[EMGChain, str]:
    """The EMG chain of the sweep's episode of ``seed`` in an EMG scenario (its source, its reference), and its unit."""
    core, spec = _episode_env(args, env_id, name, seed, options)
    generator = cast(EMGReference, core.reference)
    return generator.chain(spec, np.random.default_rng(core.stream_seeds["reference"])), core.plant.output_units[0]


def recording_summary(args: EvaluateArgs) -> dict[str, Any]:
    """The ``emg-file`` scenario's recording in ``summary.json``: file, channels, rate, and each episode's segment."""
    recording = recording_of(args) or Recording()
    source = recording.reference().source
    assert isinstance(source, EMGRecording)
    segments = []
    options = env_options(args)
    for env_id in args.envs:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            core, spec = _episode_env(args, env_id, "emg-file", seed, options)
            generator = cast(EMGReference, core.reference)
            start, end = cast(tuple[float, float], generator.segment(spec, np.random.default_rng(core.stream_seeds["reference"])))
            segments.append({"env": env_id, "seed": seed, "start_s": start, "end_s": end})
    return {
        "path": recording.path,
        "channels": recording.channels,
        "rate_hz": source.rate,
        "duration_s": source.duration,
        "channels_used": source.emg.shape[1],
        "segments": segments,
    }


def run_report(args: ReportArgs, folder: Path) -> list[dict[str, Any]]:
    """S1-S6: print the claims, write ``claims.csv``, ``summary.json`` and the report's figures."""
    rows = reproduce(POLICIES, folder if args.plots else None)
    width = max(len(r["claim"]) for r in rows)
    for row in rows:
        print(f"{row['experiment']:3s} {row['claim']:{width}s}  {row['holds']:13s}  {row['measured']}")
    results.write_atomic(folder / "claims.csv", results.csv_text(rows))
    results.write_atomic(
        folder / "summary.json", results.json_text({**results.run_metadata(dataclasses.asdict(args), ROOT), "claims": rows})
    )
    return rows


def main(argv: Sequence[str] | EvaluateArgs | ReportArgs | None = None) -> int:
    """Run ``evaluate.py``; return the exit code (2 for a bad request, printed to stderr before anything runs; 130 for Ctrl-C)."""
    args = argv if isinstance(argv, (EvaluateArgs, ReportArgs)) else parse_args(argv)
    # Here, not at import: importing evaluate.py (tests, notebooks) must not change a process's BLAS.
    sweep.limit_blas_threads()
    done: list[dict[str, Any]] = []
    try:
        if isinstance(args, EvaluateArgs) and args.resume is not None:
            args, done = resume(args)
        controllers = plan(args) if isinstance(args, EvaluateArgs) else {}
        jobs = jobs_of(args, controllers) if isinstance(args, EvaluateArgs) else []
        if isinstance(args, EvaluateArgs):
            planned = {job_key(j) for j in jobs}
            strays = [row_key(r) for r in done if row_key(r) not in planned]
            if strays:
                raise ValueError(
                    f"the kept episodes include {strays[0]}, which this run does not plan (were agents or models changed?)"
                )
        resumed = isinstance(args, EvaluateArgs) and args.resume is not None
        folder = (
            results.resume_folder(cast(EvaluateArgs, args).resume or "")
            if resumed
            else results.prepare_folder(args.output, args.run)
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"evaluate.py: error: {err}", file=sys.stderr)
        return 2
    try:
        if isinstance(args, ReportArgs):
            run_report(args, folder)
        else:
            if not resumed:
                command = "mismatch" if isinstance(args, MismatchArgs) else "sweep"
                results.write_atomic(
                    folder / results.RUN_FILE, results.json_text({"command": command, "arguments": dataclasses.asdict(args)})
                )
            run_sweep(args, controllers, jobs, folder, done)
    except KeyboardInterrupt:
        kept = folder / results.PARTIAL
        hint = (
            f"; its finished episodes are in {kept}: finish it with `python evaluate.py --resume {folder}`"
            if kept.exists()
            else ""
        )
        print(f"evaluate.py: interrupted{hint}", file=sys.stderr)
        return 130
    finally:
        results.release_folder(folder)
    print(f"results in {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
