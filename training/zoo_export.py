"""A train.py run in rl-zoo3's layout, so that ``python -m rl_zoo3.enjoy`` plays it (``train.py export-zoo``)."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import tyro

from training.scoring import TRAINING_REFERENCE
from training.zoo import zoo_entry

__all__ = ["ZooExportArgs", "check_run", "export_to_zoo"]


@dataclass(frozen=True)
class ZooExportArgs:
    """Write a train.py run (a shipped agent among them) in rl-zoo3's layout, for `python -m rl_zoo3.enjoy`."""

    run: tyro.conf.Positional[str]
    """a train.py run folder (agents/PAM-v0/sac, runs/PAM-v0-sac-0)"""
    folder: str = "logs"
    """rl-zoo3's log folder (enjoy's -f)"""
    exp_id: int = 1
    """the experiment id of the copy (enjoy's --exp-id)"""


def check_run(run: str | Path) -> None:
    """Refuse a folder that is no train.py run (what :func:`export_to_zoo` copies).

    Parameters
    ----------
    run : str or Path

    Raises
    ------
    FileNotFoundError
        Naming the files it lacks.
    """
    missing = [name for name in ("args.json", "model.zip", "vecnormalize.pkl") if not (Path(run) / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{run} is no train.py run: it has no {', '.join(missing)}")


def export_to_zoo(run: str | Path, folder: str | Path = "logs", exp_id: int = 1) -> Path:
    """Copy a train.py run into rl-zoo3's layout: ``FOLDER/<algo>/<env>_<id>/<env>.zip`` and ``<env>/`` with the
    zoo's ``config.yml``, ``args.yml`` (the env's keyword arguments) and the run's ``vecnormalize.pkl``.

    ``python -m rl_zoo3.enjoy --algo ALGO --env ENV --gym-packages pam_envs -f FOLDER --exp-id ID`` then plays the
    agent with the normalization it learned, on the references it trained on.

    Parameters
    ----------
    run : str or Path
        A train.py run folder (``args.json``, ``model.zip``, ``vecnormalize.pkl``).
    folder : str or Path
        The zoo's log folder.
    exp_id : int
        The experiment id (at least 1).

    Returns
    -------
    Path
        The experiment folder written.

    Raises
    ------
    FileNotFoundError
        If the run lacks one of its files.
    ValueError
        For an ``exp_id`` below 1.
    """
    import yaml

    run = Path(run)
    if exp_id < 1:
        raise ValueError(f"--exp-id must be at least 1 (rl-zoo3 reads folders <env>_<id>), got {exp_id}")
    check_run(run)
    arguments = json.loads((run / "args.json").read_text())
    env, algo = arguments["env"], arguments["algo"]
    target = Path(folder) / algo / f"{env}_{exp_id}"
    stats = target / env
    stats.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(run / "model.zip", target / f"{env}.zip")
    shutil.copyfile(run / "vecnormalize.pkl", stats / "vecnormalize.pkl")
    (stats / "config.yml").write_text(yaml.safe_dump(zoo_entry(env, algo)))
    env_kwargs = {
        "reference": TRAINING_REFERENCE,
        "reference_preview": int(arguments.get("preview", 1)),
        "parameter_spread": float(arguments.get("spread", 0.0)),
    }
    (stats / "args.yml").write_text(yaml.safe_dump({"env_kwargs": env_kwargs, "algo": algo, "env": env}))
    return target
