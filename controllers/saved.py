"""An agent's files as one saved unit: model, normalization and manifest, written whole (:func:`save_agent`) and checked on load.

An agent saved by training is ``<prefix>model.zip``, ``<prefix>vecnormalize.pkl``
and ``<prefix>vecnormalize.npz`` with ``<prefix>model.json`` (:func:`agent_manifest`):
a kill at any point of the save leaves the previous agent or this one
(:func:`finish_save`), and a loader refuses files that are not the
manifest's (:func:`check_agent`).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["AGENT_FILES", "agent_manifest", "check_agent", "finish_save", "save_agent"]


AGENT_FILES = ("model.zip", "vecnormalize.pkl", "vecnormalize.npz")
"""What one saved agent is, under a prefix (``""`` for the best, ``"last_"`` for the last): written and checked as one."""


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _partial(folder: Path, name: str) -> Path:
    return folder / f".{name}.partial"


def agent_manifest(folder: str | Path, prefix: str = "") -> Path:
    """Where the manifest of an agent saved under ``prefix`` is: ``<prefix>model.json``.

    Parameters
    ----------
    folder : str or Path
    prefix : str

    Returns
    -------
    Path
    """
    return Path(folder) / f"{prefix}model.json"


def save_agent(
    folder: str | Path,
    prefix: str,
    writers: Mapping[str, Callable[[Path], Any]],
    record: Mapping[str, Any],
) -> None:
    """Save an agent's files and its manifest as one unit: after a kill at any point, all of them are old or all new.

    Every file is written whole beside its place (``.<name>.partial``); then
    the manifest's partial (``record`` and each file's SHA-256) is written,
    and from then on the save counts: the files are renamed into place and
    the manifest last. :func:`finish_save` completes a save a kill
    interrupted after its manifest was written, and drops one interrupted
    before. :func:`check_agent` refuses files that are not the manifest's.

    Parameters
    ----------
    folder : str or Path
    prefix : str
        ``""`` (``model.zip``, ``vecnormalize.*``, ``model.json``) or ``"last_"``, ...
    writers : mapping of str to callable
        Per file name of :data:`AGENT_FILES` (without the prefix), ``write(path)``.
    record : mapping
        What the manifest records of this agent (timesteps, its evaluation), JSON-serializable.
    """
    folder = Path(folder)
    finish_save(folder, prefix)
    names = [prefix + name for name in writers]
    try:
        for name, write in zip(names, writers.values()):
            write(_partial(folder, name))
        manifest = {"record": dict(record), "files": {name: _digest(_partial(folder, name)) for name in names}}
        staged = folder / f".{agent_manifest(folder, prefix).name}.staged"
        staged.write_text(json.dumps(manifest, indent=1))
        # The save counts from this rename on: finish_save completes it.
        os.replace(staged, _partial(folder, agent_manifest(folder, prefix).name))
    except BaseException:
        for name in names:
            _partial(folder, name).unlink(missing_ok=True)
        raise
    finish_save(folder, prefix)


def finish_save(folder: str | Path, prefix: str = "") -> None:
    """Complete an agent's save that a kill interrupted after its manifest was written; drop one interrupted before.

    Idempotent (a rename already done is skipped), so a trainer and a loader may both call it.

    Parameters
    ----------
    folder : str or Path
    prefix : str
    """
    folder = Path(folder)
    manifest = agent_manifest(folder, prefix)
    pending = _partial(folder, manifest.name)
    names = [prefix + name for name in AGENT_FILES]
    if pending.is_file():
        files = json.loads(pending.read_text())["files"]
        for name in files:
            try:
                os.replace(_partial(folder, name), folder / name)
            except FileNotFoundError:
                pass  # renamed already (by this save before the kill, or by another process finishing it)
        try:
            os.replace(pending, manifest)
        except FileNotFoundError:
            pass
    else:
        for name in names:
            _partial(folder, name).unlink(missing_ok=True)


def check_agent(folder: str | Path, prefix: str = "") -> dict[str, Any] | None:
    """The manifest's record of an agent, once its files are checked against the manifest (None without one).

    A pending save is completed first (:func:`finish_save`) where the folder can be written.

    Parameters
    ----------
    folder : str or Path
    prefix : str

    Returns
    -------
    dict or None
        The record :func:`save_agent` wrote (None for a folder saved without a manifest: nothing to check).

    Raises
    ------
    ValueError
        If a file differs from the one the manifest recorded (a save interrupted where no manifest could
        say so, or files copied in from another run): the message names them.
    """
    folder = Path(folder)
    try:
        finish_save(folder, prefix)
    except OSError:
        pass  # a read-only folder (shipped agents): checked as it is
    manifest = agent_manifest(folder, prefix)
    if not manifest.is_file():
        return None
    saved = json.loads(manifest.read_text())
    differ = [name for name, digest in saved["files"].items() if (folder / name).is_file() and _digest(folder / name) != digest]
    missing = [name for name in saved["files"] if not (folder / name).is_file()]
    if differ or missing:
        raise ValueError(
            f"{folder}: {', '.join(differ + missing)} {'is' if len(differ + missing) == 1 else 'are'} not the "
            f"{'file' if len(differ + missing) == 1 else 'files'} {manifest.name} recorded"
            f"{' (missing: ' + ', '.join(missing) + ')' if missing else ''}: the model and its normalization are not one save. "
            "Retrain, resume from a checkpoint (train.py run --resume), or delete the folder's "
            f"{manifest.name} to use the files as they are"
        )
    return dict(saved["record"])
