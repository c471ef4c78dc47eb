"""Train a Stable-Baselines3 agent (PPO, SAC, TD3, or SBX's SAC and TQC) on a pam_envs env.

    python train.py --env PAM-v0 --algo sac              # options without a subcommand are run's
    python train.py run --env DCMotor-v0 --algo sac --timesteps 200000 --n-envs 4 --output agents/DCMotor-v0/sac --overwrite
    python train.py run --resume runs/PAM-v0-sac-0/checkpoints/model_50000_steps.zip
    python train.py run --env DCMotor-v0 --algo sac --safety-filter   # the safety filter in the loop
    python train.py seeds --env PAM-v0 --algo sac --seeds 0 1 2 --backend ray   # three seeds as Ray Tune trials, learning curves
    python train.py search --env PAM-v0 --algo sac --trials 30 --timesteps 30000   # Optuna: TPE, median pruner; resumes
    python train.py curves runs/sac runs/ppo             # learning curves of seeds folders, without training
    python train.py export-zoo agents/PAM-v0/sac --folder logs   # a run in rl-zoo3's layout, for rl_zoo3.enjoy

Observations and rewards go through VecNormalize. Every ``--eval-freq`` steps
the agent is scored by the project's own evaluator (NRMSE, constraint
violations) on fixed seeds and the best model is kept (the lowest NRMSE of those that kept every bound). The output folder gets
``model.zip`` + ``vecnormalize.pkl`` + ``vecnormalize.npz`` + ``model.json`` (the best evaluated agent, one unit;
``SB3Policy.load`` and ``evaluate.py sb3:PATH`` read the ``.npz``, plain arrays), the same with ``last_``,
``args.json`` (the resolved arguments), ``evaluations.csv`` and ``checkpoints/``. The work is the
``training`` package's: this script parses and hands over.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import tyro

import pam_envs  # noqa: F401  (registers the ids)
from pam_cli._names import program_name
from training.config import TrainArgs
from training.curves import CurvesArgs, draw_curves, seed_curves
from training.run import request, train
from training.search import SearchArgs, check_search, search
from training.seeds import SeedsArgs, seed_runs, train_seeds
from training.zoo_export import ZooExportArgs, check_run, export_to_zoo

__all__ = ["CurvesArgs", "SearchArgs", "SeedsArgs", "TrainArgs", "check", "cli", "do", "main", "parse_args"]

Command = (
    Annotated[TrainArgs, tyro.conf.subcommand("run")]
    | Annotated[SeedsArgs, tyro.conf.subcommand("seeds")]
    | Annotated[SearchArgs, tyro.conf.subcommand("search")]
    | Annotated[CurvesArgs, tyro.conf.subcommand("curves")]
    | Annotated[ZooExportArgs, tyro.conf.subcommand("export-zoo")]
)
Args = TrainArgs | SeedsArgs | SearchArgs | CurvesArgs | ZooExportArgs


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """Command line -> arguments; options given without a subcommand are run's."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
        argv.insert(0, "run")
    return tyro.cli(Command, args=argv, default=TrainArgs(), prog=program_name("train.py", "pam-train"), description=__doc__)


def check(args: Args) -> list[TrainArgs]:
    """Every check of a command before anything is created or trained; the runs it will train (none for curves, search).

    Raises
    ------
    ValueError, FileNotFoundError
        For a request that cannot run; the message names the value and the fix.
    """
    if isinstance(args, ZooExportArgs):
        check_run(args.run)
        return []
    if isinstance(args, CurvesArgs):
        for folder in args.folders:
            if not any(Path(folder).glob("seed-*/evaluations.csv")):
                raise ValueError(f"{folder} holds no seed-*/evaluations.csv; give train.py seeds output folders")
        return []
    if isinstance(args, SearchArgs):
        check_search(args)
        return []
    if isinstance(args, SeedsArgs):
        return seed_runs(args)
    return [request(args)]


def do(args: Args, runs: list[TrainArgs]) -> Path | list[Path]:
    """Do a checked request (:func:`check`'s runs): a run's folder, the seeds' folders, the search's ``best.json`` or the figures."""
    if isinstance(args, ZooExportArgs):
        return export_to_zoo(args.run, args.folder, args.exp_id)
    if isinstance(args, CurvesArgs):
        return draw_curves(args.folders, args.output)
    if isinstance(args, SearchArgs):
        return search(args)
    if isinstance(args, SeedsArgs):
        folders = train_seeds(runs, args.backend, args.address, args.workers)
        figure = seed_curves(args.env, args.algo, args.preview, folders, args.output)
        print(f"learning curves in {figure}" if figure else "no learning curves: the runs have no evaluations", file=sys.stderr)
        return folders
    return train(runs[0])


def main(argv: Args | Sequence[str] | None = None) -> Path | list[Path]:
    """Check the request (:func:`check`), then do it (:func:`do`)."""
    args = argv if isinstance(argv, (TrainArgs, SeedsArgs, SearchArgs, CurvesArgs, ZooExportArgs)) else parse_args(argv)
    return do(args, check(args))


def cli(argv: Sequence[str] | None = None) -> int:
    """``python train.py``: do the request and return 0, or print a bad request's error and return 2 before anything runs."""
    args = parse_args(argv)
    try:
        if not isinstance(args, (CurvesArgs, ZooExportArgs)) and importlib.util.find_spec("stable_baselines3") is None:
            raise ValueError(
                "training needs Stable-Baselines3 and torch, which the light install leaves out: "
                'pip install "pam-envs[rl]" (README: a CPU torch first)'
            )
        runs = check(args)
    except (ValueError, FileNotFoundError) as err:
        print(f"train.py: error: {err}", file=sys.stderr)
        return 2
    done = do(args, runs)
    if isinstance(args, (CurvesArgs, SearchArgs)):
        print(f"{'learning curves in' if isinstance(args, CurvesArgs) else 'best hyperparameters in'} {done}")
    if isinstance(args, ZooExportArgs) and isinstance(done, Path):
        print(
            f"rl-zoo3's layout in {done}: python -m rl_zoo3.enjoy --algo {done.parent.name} --env {done.name.rsplit('_', 1)[0]} "
            f"--gym-packages pam_envs -f {args.folder} --exp-id {args.exp_id} --no-render"
        )
    return 0


if __name__ == "__main__":
    sys.exit(cli())
