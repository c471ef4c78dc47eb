"""A hyperparameter search on Ray Tune with Optuna's sampler (``train.py search``): the spaces, the trials, the record of what won."""

from __future__ import annotations

import csv
import importlib.util
import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Annotated, Any

import tyro

from pam_envs.evaluation.runs import write_atomic
from training.config import TrainArgs
from training.run import check
from training.scoring import EVAL_SEEDS
from training.seeds import train_and_report
from training.tune import fit

__all__ = ["SEARCH_SEEDS", "SEARCH_SPACE", "SearchArgs", "check_search", "search", "search_output", "search_trial"]

SEARCH_SEEDS = 1000
"""Trial i of a search trains with seed SEARCH_SEEDS + i (and evaluates on EVAL_SEEDS): none is an evaluation seed of evaluate.py."""
SEARCH_SPACE = {
    # gamma up to 0.999: its horizon 1 / (1 - gamma) must span the plant's slow mode, 77 steps on the DC motor
    # (1 ms steps) and 8 on the muscle (10 ms); 0.98, the hand-set value, sees 50.
    "sac": {
        "learning_rate": (1e-4, 3e-3),
        "gamma": [0.98, 0.99, 0.995, 0.999],
        "batch_size": [64, 128, 256],
        "net_width": [64, 128, 256],
    },
    "td3": {
        "learning_rate": (1e-4, 3e-3),
        "gamma": [0.98, 0.99, 0.995, 0.999],
        "batch_size": [64, 128, 256],
        "net_width": [64, 128, 256],
    },
    "ppo": {
        "learning_rate": (1e-4, 3e-3),
        "gamma": [0.98, 0.99, 0.995, 0.999],
        "n_steps": [256, 512, 1024],
        "net_width": [64, 128, 256],
    },
}
"""What a search varies per algorithm: (low, high) log-uniform, or a list to choose from."""


@dataclass(frozen=True)
class SearchArgs(TrainArgs):
    """A hyperparameter search: --trials runs of --timesteps, each on its own seed (SEARCH_SEEDS + i), Optuna's TPE sampler choosing; writes search.csv and best.json."""

    trials: int = 20
    """how many runs the search trains"""
    address: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: a local one of --workers CPUs)")] = None
    """a running Ray cluster (auto, or HOST:PORT)"""
    workers: int = 2
    """with no --address: the local cluster's CPUs (trials at once)"""


def search_output(args: SearchArgs) -> str:
    """The search's folder: ``--output``, or ``runs/<env>-<algo>-search``.

    Parameters
    ----------
    args : SearchArgs

    Returns
    -------
    str
    """
    return args.output or f"runs/{args.env}-{args.algo}-search"


def check_search(args: SearchArgs) -> None:
    """Refuse a search that cannot run, before anything is trained.

    Parameters
    ----------
    args : SearchArgs

    Raises
    ------
    ValueError
        Without Ray Tune and Optuna, for fewer than one trial, or as :func:`~training.run.check`.
    """
    if importlib.util.find_spec("ray") is None or importlib.util.find_spec("optuna") is None:
        raise ValueError('search needs Ray Tune and Optuna: `pip install "pam-envs[ray]"`')
    if args.trials < 1:
        raise ValueError(f"--trials must be at least 1, got {args.trials}")
    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    check(replace(TrainArgs.from_saved(asdict(args)), output=search_output(args)))


def search(args: SearchArgs) -> Path:
    """A hyperparameter search on Ray Tune with Optuna's sampler; writes ``search.csv`` and ``best.json``.

    Each trial trains a run of ``--timesteps`` with seed ``SEARCH_SEEDS + i`` into ``OUTPUT/trial-i`` and
    reports its best evaluated NRMSE (on ``EVAL_SEEDS``); Optuna minimizes it over :data:`SEARCH_SPACE`.

    Parameters
    ----------
    args : SearchArgs
        Checked by :func:`check_search`.

    Returns
    -------
    Path
        ``best.json``: the best trial's values, its NRMSE, and the search's budget and seeds.

    Raises
    ------
    RuntimeError
        If every trial failed.
    """
    from ray import tune
    from ray.tune.search.optuna import OptunaSearch

    base = TrainArgs.from_saved(asdict(args)).resolved()
    root = Path(search_output(args)).absolute()
    space = {
        name: tune.loguniform(*bounds) if isinstance(bounds, tuple) else tune.choice(bounds)
        for name, bounds in SEARCH_SPACE[args.algo].items()
    }
    template = replace(base, progress=False, output=str(root))
    optuna = tune.TuneConfig(search_alg=OptunaSearch(seed=0), metric="best_nrmse_pct", mode="min", num_samples=args.trials)
    results = fit(search_trial, "search", {**space, "base": asdict(template)}, args.address, args.workers, optuna)
    rows = [
        {"trial": metrics["trial"], **{name: config[name] for name in space}, "best_nrmse_pct": metrics["best_nrmse_pct"]}
        for config, metrics, error in results
        if error is None and "trial" in metrics
    ]
    if not rows:
        raise RuntimeError("every search trial failed")
    rows.sort(key=lambda row: row["trial"])
    with open(root / "search.csv", "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    best = min(rows, key=lambda row: row["best_nrmse_pct"])
    record = {
        "env": args.env,
        "algo": args.algo,
        "best": {name: best[name] for name in space},
        "best_nrmse_pct": best["best_nrmse_pct"],
        "trial": best["trial"],
        "trials": len(rows),
        "timesteps_per_trial": base.timesteps,
        "seeds": [SEARCH_SEEDS + row["trial"] for row in rows],
        "evaluation_seeds": list(EVAL_SEEDS),
        "space": {name: list(bounds) for name, bounds in SEARCH_SPACE[args.algo].items()},
        "use": f"python train.py run --env {args.env} --algo {args.algo} --hyperparameters '{json.dumps({n: best[n] for n in space})}'",
    }
    write_atomic(root / "best.json", json.dumps(record, indent=1))
    return root / "best.json"


def search_trial(config: dict[str, Any]) -> None:
    """One search trial: a run with the sampled hyperparameters on its own seed; reports its best NRMSE and number.

    Parameters
    ----------
    config : dict
        The sampled values and ``"base"``, the search's run as a dict.
    """
    from ray import tune

    context = tune.get_context()
    # Tune numbers a run's trials 1, 2, ... in the trial folder's name: "<trainable>_<id>_<number>_<config>_<time>".
    trial = int(Path(context.get_trial_dir()).name.split(f"{context.get_trial_id()}_", 1)[1].split("_", 1)[0]) - 1
    args = TrainArgs.from_saved(config["base"])
    args = replace(
        args,
        seed=SEARCH_SEEDS + trial,
        output=str(Path(args.output) / f"trial-{trial}"),  # type: ignore[arg-type]
        hyperparameters=json.dumps({k: v for k, v in config.items() if k != "base"}),
    )
    train_and_report(args, trial=trial)
