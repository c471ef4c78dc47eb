"""Score every controller on the same episodes of every env and scenario; write files and plots.

    python evaluate.py                       # the default sweep: both linear envs, six scenarios, LQR / MPC / PID + shipped agents
    python evaluate.py --envs PAM-v0 --scenarios emg --controllers mpc pid --seeds 10   # options without a subcommand are the sweep's
    python evaluate.py mismatch --envs PAM-v0 --scenarios emg --controllers mpc mpc-of --seeds 2
    python evaluate.py reproduce-report      # the report's experiments S1-S6 and its claims
    python evaluate.py benchmark             # the versioned suite pam-bench-v2 and its report (report.md, report.html)
    python evaluate.py resume results/RUN    # finish an interrupted sweep (mismatch too) from its kept episodes

All controllers see the same seeds, hence the same references, noise and
disturbances (paired). Results go to ``results/<run>/``: ``episodes.csv``
(one row per env x scenario x controller x seed), ``summary.csv`` (mean and
95 % bootstrap interval per metric), ``constraints.md`` (per constraint:
violating steps with intervals, peak excess), ``summary.json`` (also arguments,
versions, commit) and ``*.png``. Files appear only when complete; finished
episodes are kept in ``episodes.partial.jsonl`` while a sweep runs, and
``resume`` runs only the episodes an interrupted sweep had not finished
(Ctrl-C stops a run at once, with exit code 130). A finished run is kept
unless ``--overwrite``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, cast

import tyro

import pam_envs  # noqa: F401  (registers the ids)
from controllers.agents import front_groups, seed_group, shipped_agents, shipped_groups
from controllers.registry import controllers_for, display_name, make_policy
from pam_cli._names import program_name
from pam_envs.evaluation import runner, runs
from pam_envs.evaluation.backends import limit_blas_threads
from pam_envs.evaluation.runner import BenchmarkArgs, Controllers, EvaluateArgs, MismatchArgs, ReportArgs, ResumeArgs
from pam_envs.evaluation.sweep import Job, job_key
from pam_envs.shipped import shipped_root

__all__ = ["CONTROLLERS", "EvaluateArgs", "MismatchArgs", "ReportArgs", "ResumeArgs", "cli", "main", "parse_args", "plan"]

ROOT = shipped_root()
POLICIES = functools.partial(make_policy, root=ROOT)
"""The policy factory every run uses: ``controllers.make_policy`` with the shipped ``agents/`` and ``models/`` (:func:`pam_envs.shipped.shipped_root`)."""
CONTROLLERS = Controllers(
    make=POLICIES,
    expand=functools.partial(controllers_for, root=ROOT),
    label=display_name,
    group=seed_group,
    shipped=lambda env_id: shipped_agents(env_id, ROOT) + shipped_groups(env_id, ROOT),
    fronts=lambda env_id: front_groups(env_id, ROOT),
)
"""What the sweeps need of the controllers (``pam_envs`` imports none of them)."""

Command = (
    Annotated[EvaluateArgs, tyro.conf.subcommand("sweep")]
    | Annotated[MismatchArgs, tyro.conf.subcommand("mismatch")]
    | Annotated[ResumeArgs, tyro.conf.subcommand("resume")]
    | Annotated[BenchmarkArgs, tyro.conf.subcommand("benchmark")]
    | Annotated[ReportArgs, tyro.conf.subcommand("reproduce-report")]
)


def parse_args(argv: Sequence[str] | None = None) -> EvaluateArgs | ResumeArgs | ReportArgs | BenchmarkArgs:
    """Command line -> arguments; options given without a subcommand are the sweep's."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # `python evaluate.py --envs ...` (no subcommand) means the sweep, as before the subcommands existed.
    if argv and argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
        argv.insert(0, "sweep")
    return tyro.cli(
        Command, args=argv, default=EvaluateArgs(), prog=program_name("evaluate.py", "pam-evaluate"), description=__doc__
    )


def plan(args: EvaluateArgs) -> dict[str, list[str]]:
    """The sweep's checks with this checkout's controllers (:func:`pam_envs.evaluation.runner.plan`): its specs per env."""
    return runner.plan(args, CONTROLLERS)


def _interrupted(folder: Path, error: BaseException | None) -> str:
    """What an interrupted or failed run kept, and how to finish it."""
    kept = folder / runs.PARTIAL
    if kept.exists():
        return f"; its finished episodes are kept in {kept}: finish the run with `python evaluate.py resume {folder}`"
    return "" if error is None else f"; the result files in {folder} are complete, the figures are not"


def main(argv: Sequence[str] | EvaluateArgs | ResumeArgs | ReportArgs | BenchmarkArgs | None = None) -> int:
    """Run ``evaluate.py``; return the exit code (2 for a bad request, printed to stderr before anything runs; 130 for Ctrl-C)."""
    args = argv if isinstance(argv, (EvaluateArgs, ResumeArgs, ReportArgs, BenchmarkArgs)) else parse_args(argv)
    # Here, not at import: importing evaluate.py (tests, notebooks) must not change a process's BLAS.
    limit_blas_threads()
    done: list[dict[str, Any]] = []
    specs: dict[str, list[str]] = {}
    jobs: list[Job] = []
    suite: dict[tuple[str, str], list[str]] = {}
    resuming = isinstance(args, ResumeArgs)
    try:
        if isinstance(args, ResumeArgs):
            folder, args, done = runner.resumed(args)
        if isinstance(args, BenchmarkArgs):
            suite = runner.benchmark_plan(args, CONTROLLERS)
            runner.benchmark_job_list(args, suite, CONTROLLERS, done)  # the kept rows are this run's
        if isinstance(args, EvaluateArgs):
            specs = plan(args)
            jobs = runner.jobs_of(args, specs)
            planned = {job_key(j) for j in jobs}
            strays = [runner.row_key(r) for r in done if runner.row_key(r) not in planned]
            if strays:
                raise ValueError(
                    f"the kept episodes include {strays[0]}, which this run does not plan (were agents or models changed?)"
                )
        folder = runs.resume_folder(folder) if resuming else runs.prepare_folder(args.output, args.run, overwrite=args.overwrite)
    except (ValueError, FileNotFoundError, ModuleNotFoundError) as err:
        print(f"evaluate.py: error: {err}", file=sys.stderr)
        return 2
    try:
        if isinstance(args, ReportArgs):
            runner.run_report(args, folder, POLICIES, ROOT)
        elif isinstance(args, BenchmarkArgs):
            given = sys.argv[1:] if argv is None else [] if isinstance(argv, BenchmarkArgs) else list(cast(Sequence[str], argv))
            if not resuming:
                stored = {"command": "benchmark", "arguments": dataclasses.asdict(args), "line": given or ["benchmark"]}
                runs.write_atomic(folder / runs.RUN_FILE, runs.json_text(stored))
            line = json.loads((folder / runs.RUN_FILE).read_text()).get("line", ["benchmark"])
            runner.run_benchmark(args, suite, folder, CONTROLLERS, ROOT, " ".join(["python evaluate.py", *line]), done)
        else:
            if not resuming:
                command = {
                    "command": "mismatch" if isinstance(args, MismatchArgs) else "sweep",
                    "arguments": dataclasses.asdict(args),
                }
                runs.write_atomic(folder / runs.RUN_FILE, runs.json_text(command))
            runner.run_sweep(args, specs, jobs, folder, CONTROLLERS, ROOT, done)
    except KeyboardInterrupt:
        print(f"evaluate.py: interrupted{_interrupted(folder, None)}", file=sys.stderr)
        return 130
    except OSError as err:
        # Disk full, quota, a folder removed under the run: what was finished is kept, and says how to go on.
        where = f" writing {err.filename}" if err.filename else ""
        print(
            f"evaluate.py: error{where}: {err.strerror or err}{_interrupted(folder, err)}",
            file=sys.stderr,
        )
        return 1
    finally:
        runs.release_folder(folder)
    print(f"results in {folder}")
    return 0


def cli() -> int:
    """``python evaluate.py`` (``pam-evaluate``): :func:`main` on the command line's arguments."""
    return main()


if __name__ == "__main__":
    sys.exit(cli())
