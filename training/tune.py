"""Ray Tune for training: trials of one CPU each on the cluster the evaluator's backends start (:func:`fit`)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

from pam_envs.evaluation.backends import start_ray

__all__ = ["fit"]


def fit(
    trainable: Any, name: str, param_space: dict[str, Any], address: str | None, workers: int, tune_config: Any
) -> list[tuple[dict[str, Any], dict[str, Any], BaseException | None]]:
    """Run Tune trials of one CPU each on the cluster (:func:`~pam_envs.evaluation.backends.start_ray`).

    Tune's own files go to a temporary folder, removed after.

    Parameters
    ----------
    trainable : callable
        ``trainable(config)``, importable in the workers (a module-level function of this package).
    name : str
        The Tune run's name.
    param_space : dict
        Tune's parameter space (a grid or a search's distributions).
    address : str, optional
        A running cluster; None starts a local one of ``workers`` CPUs.
    workers : int
    tune_config : tune.TuneConfig or None
        A search's sampler and budget; None for a grid.

    Returns
    -------
    list of (dict, dict, BaseException or None)
        Each trial's config, last reported metrics and error.
    """
    import ray
    from ray import tune

    started = start_ray(address, workers)
    storage = Path(tempfile.mkdtemp(prefix="pam-envs-tune-"))
    try:
        tuner = tune.Tuner(
            tune.with_resources(trainable, {"cpu": 1}),
            param_space=param_space,
            tune_config=tune_config,
            run_config=tune.RunConfig(name=name, storage_path=str(storage), verbose=0),
        )
        grid = tuner.fit()
        return [(grid[i].config or {}, grid[i].metrics or {}, grid[i].error) for i in range(len(grid))]
    finally:
        shutil.rmtree(storage, ignore_errors=True)
        if started:
            ray.shutdown()
