"""The RL hyperparameters: rl-zoo3's files ``hyperparams/<algo>.yml`` (one entry per env), the single source of them."""

from __future__ import annotations

import functools
import json
from typing import Any

from controllers.sb3 import ALGORITHMS
from pam_envs.shipped import shipped_root

__all__ = ["HYPERPARAMETER_FILES", "ZOO_ALGORITHM", "ZOO_ONLY", "hyperparameters", "zoo_entry", "zoo_file"]

ZOO_ALGORITHM = {"sbx-sac": "sac", "sbx-tqc": "sac"}
"""Algorithms that read another's file: SBX's SAC is SB3's SAC on JAX, and TQC takes SAC's settings (its quantile
critics keep SBX's defaults)."""

HYPERPARAMETER_FILES = shipped_root() / "hyperparams"
"""rl-zoo3 hyperparameter files, one per algorithm (``<algo>.yml``, an entry per env): the single source of the settings
(in the shipped folder, :func:`pam_envs.shipped.shipped_root`)."""
ZOO_ONLY = ("n_timesteps", "policy", "normalize", "noise_type", "noise_std", "n_envs")
"""Keys of a zoo entry that are not SB3 keyword arguments (train.py reads them itself)."""


@functools.cache
def zoo_file(algo: str) -> dict[str, dict[str, Any]]:
    """The entries of ``hyperparams/<algo>.yml`` by env id (read once).

    Parameters
    ----------
    algo : str

    Returns
    -------
    dict

    Raises
    ------
    ValueError
        If there is no file for the algorithm.
    """
    import yaml

    path = HYPERPARAMETER_FILES / f"{ZOO_ALGORITHM.get(algo, algo)}.yml"
    if not path.is_file():
        raise ValueError(f"no hyperparameter file {path} for --algo {algo}; valid algorithms are {list(ALGORITHMS)}")
    with open(path) as stream:
        return dict(yaml.safe_load(stream))


def zoo_entry(env: str, algo: str) -> dict[str, Any]:
    """The zoo entry of (env, algorithm), a deep copy.

    Parameters
    ----------
    env, algo : str

    Returns
    -------
    dict

    Raises
    ------
    ValueError
        If the file has no entry for the env.
    """
    entries = zoo_file(algo)
    if env not in entries:
        raise ValueError(
            f"{HYPERPARAMETER_FILES / f'{ZOO_ALGORITHM.get(algo, algo)}.yml'} has no entry for {env}; it has {sorted(entries)}"
        )
    return json.loads(json.dumps(entries[env]))


def hyperparameters(env: str, algo: str, overrides: str | None = None) -> dict[str, Any]:
    """The SB3 keyword arguments of a run: its zoo entry (``hyperparams/<algo>.yml``), with ``--hyperparameters`` over it.

    Parameters
    ----------
    env, algo : str
    overrides : str, optional
        A JSON object of SB3 keyword arguments (``net_width`` sets both hidden layers).

    Returns
    -------
    dict

    Raises
    ------
    ValueError
        For overrides that are not a JSON object, or an env the file has no entry for.
    """
    entry = zoo_entry(env, algo)
    options = {key: value for key, value in entry.items() if key not in ZOO_ONLY}
    if overrides:
        try:
            given = json.loads(overrides)
        except json.JSONDecodeError as err:
            raise ValueError(f"--hyperparameters must be a JSON object, got {overrides!r} ({err.msg})") from None
        if not isinstance(given, dict):
            raise ValueError(f"--hyperparameters must be a JSON object, got {overrides!r}")
        width = given.pop("net_width", None)
        if width is not None:
            options["policy_kwargs"] = {**options.get("policy_kwargs", {}), "net_arch": [int(width), int(width)]}
        options.update(given)
    return options
