"""What a training run writes of its agents: the best and the last as units (model, normalization, manifest), and its checkpoints' parts."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from controllers.saved import check_agent, save_agent
from controllers.sb3 import ObservationStats

__all__ = ["checkpoint_buffer", "previous_best", "previous_key", "save_model", "selection_key"]


def save_model(model: Any, normalizer: Any, folder: Path, prefix: str, record: dict[str, Any]) -> None:
    """The agent's ``<prefix>model.zip``, ``<prefix>vecnormalize.pkl`` (SB3's, to resume training) and ``.npz`` (plain
    arrays, what evaluation reads) with ``<prefix>model.json`` (``record``, each file's digest), saved as one unit.

    A kill at any point leaves the previous agent or this one, never a model beside another's normalization
    (:func:`controllers.agents.save_agent`; the loader checks the pair against the manifest).

    Parameters
    ----------
    model : stable_baselines3 BaseAlgorithm
    normalizer : VecNormalize
    folder : Path
    prefix : str
        ``""`` (the best) or ``"last_"``.
    record : dict
        What the manifest records of it (steps, evaluation).
    """
    writers = {
        "model.zip": model.save,
        "vecnormalize.pkl": normalizer.save,
        "vecnormalize.npz": ObservationStats.of(normalizer).save,
    }
    save_agent(folder, prefix, writers, record)


def previous_best(folder: Path) -> float:
    """The NRMSE % of the agent a run kept in its ``model.zip`` (its manifest's record); inf without one.

    A run saved before manifests: the best ``evaluations.csv`` recorded.

    Parameters
    ----------
    folder : Path

    Returns
    -------
    float
    """
    return previous_key(folder)[1]


def selection_key(metrics: dict[str, Any]) -> tuple[bool, float]:
    """How evaluated agents are ranked for keeping: one that kept every bound beats any that did not, then lower NRMSE.

    Parameters
    ----------
    metrics : dict
        An evaluation's ``nrmse_pct`` and ``violation_fraction`` (:func:`training.scoring.evaluate_agent`).

    Returns
    -------
    tuple of (bool, float)
        ``(violated, nrmse_pct)``: the smaller key is the better agent.
    """
    nrmse = metrics.get("nrmse_pct")
    return bool(float(metrics.get("violation_fraction") or 0.0) > 0), float(np.inf) if nrmse is None else float(nrmse)


def previous_key(folder: Path) -> tuple[bool, float]:
    """The :func:`selection_key` of the agent a run kept (``(True, inf)`` without one): what a resumed run must beat.

    Parameters
    ----------
    folder : Path

    Returns
    -------
    tuple of (bool, float)
    """
    record = check_agent(folder)
    if record is not None:
        return selection_key(record)
    # A run saved before manifests: its best NRMSE in evaluations.csv, taken as within the bounds.
    path = folder / "evaluations.csv"
    if not path.is_file() or not (folder / "model.zip").is_file():
        return (True, float(np.inf))
    with open(path, newline="") as stream:
        values = [float(row["nrmse_pct"]) for row in csv.DictReader(stream) if row.get("nrmse_pct")]
    best = min(values, default=float(np.inf))
    return (not np.isfinite(best), best)


def checkpoint_buffer(checkpoint: Path) -> Path:
    """The replay buffer saved with a checkpoint (``model_<n>_steps.zip`` -> ``model_replay_buffer_<n>_steps.pkl``).

    Parameters
    ----------
    checkpoint : Path

    Returns
    -------
    Path
    """
    steps = checkpoint.stem.removeprefix("model_").removesuffix("_steps")
    return checkpoint.parent / f"model_replay_buffer_{steps}_steps.pkl"
