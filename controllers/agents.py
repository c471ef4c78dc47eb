"""Agents and fitted models on disk: groups of training seeds, the shipped ones, and loading an agent once per process.

An agent's own files, written and checked as one unit, are :mod:`controllers.saved`'s. A group of training seeds is a folder of runs ``DIR/seed-S`` (:func:`seed_folder`,
:func:`seed_group`, :func:`seed_members`). The shipped agents and models live
under a root folder: ``agents/<env>/*/`` and ``models/<env>/koopman.npz``.
"""

from __future__ import annotations

import functools
import json
import os
import re
from pathlib import Path

from controllers.sb3 import SB3Policy, locate_agent

__all__ = [
    "front_groups",
    "koopman_model_path",
    "load_agent",
    "seed_folder",
    "seed_group",
    "seed_members",
    "shipped_agents",
    "shipped_groups",
]

_SEED_RUN = re.compile(r"seed-(\d+)")


def seed_folder(group: str | Path, seed: int) -> Path:
    """The run of training seed ``seed`` in a group folder: ``DIR/seed-S`` (what ``train.py seeds`` writes).

    Parameters
    ----------
    group : str or Path
    seed : int

    Returns
    -------
    Path
    """
    return Path(group) / f"seed-{seed}"


def seed_group(spec: str) -> tuple[str, int] | None:
    """The training-seed group of an agent spec: ``sb3:DIR/seed-S`` (``/model.zip`` optional) -> ``("sb3:DIR", S)``.

    A spec naming one run of a group folder (:func:`seed_folder`) belongs to the group ``sb3:DIR``
    (behind ``filtered:`` too).

    Parameters
    ----------
    spec : str

    Returns
    -------
    (str, int) or None
        None for any other spec.
    """
    prefix = "filtered:" if spec.startswith("filtered:") else ""
    inner = spec.removeprefix(prefix)
    if not inner.startswith("sb3:"):
        return None
    path = Path(inner.removeprefix("sb3:"))
    run = path.parent if path.name == "model.zip" else path
    match = _SEED_RUN.fullmatch(run.name)
    return None if match is None else (f"{prefix}sb3:{run.parent.as_posix()}", int(match.group(1)))


def seed_members(spec: str) -> list[str]:
    """A group spec's member specs: ``sb3:DIR`` whose folder holds ``seed-*/model.zip`` (and no model of its own).

    Parameters
    ----------
    spec : str

    Returns
    -------
    list of str
        ``sb3:DIR/seed-S`` per seed, by seed; ``[spec]`` for any other spec.
    """
    prefix = "filtered:" if spec.startswith("filtered:") else ""
    inner = spec.removeprefix(prefix)
    if not inner.startswith("sb3:"):
        return [spec]
    folder = Path(inner.removeprefix("sb3:"))
    if not folder.is_dir() or (folder / "model.zip").is_file():
        return [spec]
    seeds = sorted(
        int(match.group(1))
        for path in folder.glob("seed-*/model.zip")
        if (match := _SEED_RUN.fullmatch(path.parent.name)) is not None
    )
    return [f"{prefix}sb3:{seed_folder(folder, seed).as_posix()}" for seed in seeds] or [spec]


def koopman_model_path(env_id: str, root: str | Path = ".") -> Path:
    """Where ``koopman-mpc`` reads an env's Koopman model.

    Parameters
    ----------
    env_id : str
    root : str or Path
        The folder holding ``models/``.

    Returns
    -------
    Path
        ``root/models/<env_id>/koopman.npz`` (fit_koopman.py's output).
    """
    return Path(root) / "models" / env_id / "koopman.npz"


def shipped_agents(env_id: str, root: str | Path = ".") -> list[str]:
    """The specs of the agents shipped for an env.

    Parameters
    ----------
    env_id : str
    root : str or Path
        The folder holding ``agents/``.

    Returns
    -------
    list of str
        ``sb3:PATH`` of each ``root/agents/<env_id>/<name>/model.zip`` (train.py's output layout), paths relative to the working directory.
    """
    folder = Path(root) / "agents" / env_id
    return [f"sb3:{os.path.relpath(path)}" for path in sorted(folder.glob("*/model.zip"))]


def shipped_groups(env_id: str, root: str | Path = ".") -> list[str]:
    """The specs of the groups of training seeds shipped for an env (``train.py seeds`` folders).

    Parameters
    ----------
    env_id : str
    root : str or Path
        The folder holding ``agents/``.

    Returns
    -------
    list of str
        ``sb3:PATH`` of each ``root/agents/<env_id>/<name>/`` that holds ``seed-*/model.zip`` (:func:`seed_members`
        expands one into its seeds), paths relative to the working directory.
    """
    folder = Path(root) / "agents" / env_id
    groups = sorted({path.parent.parent for path in folder.glob("*/seed-*/model.zip")})
    return [f"sb3:{os.path.relpath(group)}" for group in groups if not (group / "model.zip").is_file()]


def front_groups(env_id: str, root: str | Path = ".") -> list[tuple[str, float]]:
    """The groups of training seeds shipped for an env's trade-off fronts, each with the reward move weight it learned.

    Parameters
    ----------
    env_id : str
    root : str or Path
        The folder holding ``agents/``.

    Returns
    -------
    list of (str, float)
        ``(sb3:PATH, rate_weight)`` of each group in ``root/agents/<env_id>/fronts/`` (:func:`shipped_groups`'s
        layout), the weight read from its seeds' ``args.json`` (``train.py --rate-weight``).

    Raises
    ------
    ValueError
        If a group's seeds were trained at different weights, or at the env's default (no ``rate_weight``).
    """
    groups = []
    for spec in shipped_groups(f"{env_id}/fronts", root):
        folder = Path(spec.removeprefix("sb3:"))
        weights = {json.loads(path.read_text()).get("rate_weight") for path in sorted(folder.glob("seed-*/args.json"))}
        if len(weights) != 1 or None in weights:
            raise ValueError(
                f"{folder}: a fronts group's seeds must share one --rate-weight (their args.json say {sorted(map(str, weights))})"
            )
        groups.append((spec, float(weights.pop())))
    return groups


def load_agent(path: str | Path) -> SB3Policy:
    """An SB3 agent, loaded once per process: the sweep asks for it every episode, and a load costs about 40 ms.

    The cache keys on the resolved path and the file's modification time and
    size, so an agent rewritten on disk (a training run's new best) is read
    again. An :class:`SB3Policy` keeps no memory between calls that an
    episode could leak into the next (its model's ``predict`` takes the
    recurrent state from the caller).

    Parameters
    ----------
    path : str or Path
        A ``model.zip``, a train.py run folder or an rl-zoo3 run folder.

    Returns
    -------
    SB3Policy

    Raises
    ------
    FileNotFoundError, ValueError
        As :meth:`SB3Policy.load`.
    """
    resolved = Path(path).resolve()
    try:
        model = locate_agent(resolved)[0]
        stat = model.stat()
    except OSError:  # FileNotFoundError among them
        return SB3Policy.load(path)  # raises its own clear error
    return _cached_agent(str(resolved), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=32)
def _cached_agent(path: str, mtime_ns: int, size: int) -> SB3Policy:
    return SB3Policy.load(path)
