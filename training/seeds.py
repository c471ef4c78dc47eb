"""Several training seeds of one configuration: one run each, here or as Ray Tune trials (``train.py seeds``)."""

from __future__ import annotations

import concurrent.futures
import importlib.util
import multiprocessing
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from controllers.agents import seed_folder
from pam_envs.evaluation.backends import BACKENDS
from training.config import TrainArgs
from training.run import request, train
from training.saving import previous_best
from training.tune import fit

__all__ = ["SeedsArgs", "seed_runs", "seed_trial", "train_and_report", "train_seeds"]


@dataclass(frozen=True)
class SeedsArgs(TrainArgs):
    """Train one run per seed (each in the folder --seed would give it; with --output: OUTPUT/seed-S), and draw their learning curves."""

    seeds: tuple[int, ...] = (0, 1, 2)
    """the training seeds"""
    backend: str = "local"
    """local (--workers processes here, one thread each) or ray (one Ray Tune trial per seed; pip install "pam-envs[ray]")"""
    address: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: a local one of --workers CPUs)")] = None
    """with --backend ray: a running cluster (auto, or HOST:PORT)"""
    workers: int = 2
    """seeds trained at once: local processes, or with --backend ray and no --address the local cluster's CPUs"""


def seed_runs(args: SeedsArgs) -> list[TrainArgs]:
    """The runs of ``seeds``: one per seed, each as ``train.py run --seed S`` (into OUTPUT/seed-S with --output), checked.

    Parameters
    ----------
    args : SeedsArgs

    Returns
    -------
    list of TrainArgs

    Raises
    ------
    ValueError, FileNotFoundError
        As :func:`~training.run.request`, for any of the seeds' runs, or for ``--resume``, repeated seeds or a bad backend.
    """
    if args.backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {list(BACKENDS)}, got {args.backend!r}")
    if args.backend == "ray" and (importlib.util.find_spec("ray") is None or importlib.util.find_spec("ray.tune") is None):
        raise ValueError('--backend ray needs Ray Tune: `pip install "pam-envs[ray]"`')
    if args.address is not None and args.backend != "ray":
        raise ValueError("--address is the Ray cluster of --backend ray; give --backend ray too")
    if args.resume:
        raise ValueError("seeds starts new runs; resume each seed's run with `train.py run --resume`")
    if len(set(args.seeds)) != len(args.seeds) or not args.seeds:
        raise ValueError(f"--seeds must be one or more different seeds, got {list(args.seeds)}")
    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    runs = []
    for seed in args.seeds:
        output = None if args.output is None else str(seed_folder(args.output, seed))
        single = TrainArgs.from_saved({**asdict(args), "seed": seed, "output": output})
        runs.append(request(replace(single, progress=args.progress and args.backend == "local")))
    return runs


def train_seeds(runs: list[TrainArgs], backend: str = "local", address: str | None = None, workers: int = 2) -> list[Path]:
    """Train every run of :func:`seed_runs`, in ``workers`` local processes or as Ray Tune trials; return their folders.

    Parameters
    ----------
    runs : list of TrainArgs
    backend : {"local", "ray"}
    address : str, optional
    workers : int

    Returns
    -------
    list of Path

    Raises
    ------
    RuntimeError
        If a Tune trial failed (the first error).
    """
    if backend == "local":
        if workers == 1 or len(runs) == 1:
            return [train(run) for run in runs]
        # Fresh interpreters (spawn): each caps its own torch and BLAS threads before they start.
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(min(workers, len(runs)), mp_context=context) as pool:
            return list(pool.map(train, runs))
    from ray import tune

    # Absolute folders: a Tune trial runs in its own working directory.
    runs = [replace(run, output=str(Path(run.output).absolute())) for run in runs]  # type: ignore[arg-type]
    results = fit(seed_trial, "seeds", {"args": tune.grid_search([asdict(run) for run in runs])}, address, workers, None)
    failed = [str(error) for _, _, error in results if error is not None]
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(runs)} Tune trials failed; the first: {failed[0]}")
    return [Path(run.output) for run in runs]  # type: ignore[arg-type]


def train_and_report(args: TrainArgs, **extra: Any) -> None:
    """In a Tune trial: :func:`~training.run.train` on ``args``, then report the run's best evaluated NRMSE (1e9 without one).

    Parameters
    ----------
    args : TrainArgs
        A checked, resolved run.
    **extra
        Further metrics to report beside ``best_nrmse_pct``.
    """
    from ray import tune

    best = previous_best(train(args))
    tune.report({"best_nrmse_pct": best if np.isfinite(best) else 1e9, **extra})


def seed_trial(config: dict[str, Any]) -> None:
    """One trial of :func:`train_seeds`: a run's saved arguments trained (Tune imports it from this module in the worker).

    Parameters
    ----------
    config : dict
        ``{"args": <TrainArgs as a dict>}``.
    """
    train_and_report(TrainArgs.from_saved(config["args"]))
