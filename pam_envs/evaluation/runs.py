"""Run folders: a run's claim, its log of finished episodes, resume, the one atomic write, and what a run records.

A run folder (``results/<run>/``) is claimed by one process at a time
(:func:`claim_folder`, an ``flock``); a sweep logs each finished episode as it
comes (:class:`PartialLog`) so that an interrupted run can be finished
(:func:`resume_folder`, :func:`read_partial`); every result file is written
whole or not at all (:func:`save_atomic`, :func:`write_atomic`), and carries
the versions, arguments and commit it came from (:func:`run_metadata`).
"""

from __future__ import annotations

import csv
import importlib.metadata
import io
import json
import math
import os
import platform
import subprocess
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "CLAIM",
    "FINISHED",
    "PARTIAL",
    "RUN_FILE",
    "PartialLog",
    "claim_folder",
    "csv_text",
    "json_text",
    "prepare_folder",
    "read_partial",
    "release_folder",
    "resume_folder",
    "run_metadata",
    "save_atomic",
    "write_atomic",
]


def save_atomic(path: Path, save: Callable[[Path], Any]) -> None:
    """Write a file whole or not at all: ``save(temporary)`` into a hidden file beside it, then a rename over ``path``.

    The one atomic write of the project: results, run records, training's
    arguments and searches. A kill during the save leaves the previous file
    (or none) in place, never half a file under the real name.

    Parameters
    ----------
    path : Path
        The file to write.
    save : callable
        ``save(path)`` writes the content to the path it is given (``model.save``, ``Path.write_text``, ...).
    """
    # Same folder, so the rename is atomic; hidden name, so a half-written file is never taken for a result.
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".partial")
    os.close(handle)
    try:
        save(Path(temporary))
        # mkstemp makes the file 0600; a result file gets the mode open() would give it (0644 under umask 022).
        os.chmod(temporary, 0o666 & ~_umask())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_atomic(path: Path, text: str) -> None:
    """:func:`save_atomic` of a text.

    Parameters
    ----------
    path : Path
        The file to write.
    text : str
        Its content (written as it is: no newline translation).
    """
    save_atomic(path, lambda temporary: temporary.write_text(text, newline=""))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _strict(value: Any) -> Any:
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {key: _strict(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(item) for item in value]
    if isinstance(value, np.ndarray):
        return [_strict(item) for item in value.tolist()]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def json_text(value: Any, *, indent: int | None = 1) -> str:
    """Strict JSON (RFC 8259): NaN and inf become ``null``, numpy scalars and arrays plain numbers and lists.

    Python's ``json`` writes bare ``NaN`` tokens, which strict parsers (browsers, ``jq``, most languages) reject.

    Parameters
    ----------
    value : object
    indent : int or None

    Returns
    -------
    str
    """
    return json.dumps(_strict(value), indent=indent, allow_nan=False, default=str)


def csv_text(rows: Sequence[Mapping[str, Any]]) -> str:
    """Rows as CSV text, with the union of their keys as columns (in first-seen order).

    Parameters
    ----------
    rows : sequence of mapping
        One dict per row; a missing key is an empty cell.

    Returns
    -------
    str
    """
    columns = list(dict.fromkeys(key for row in rows for key in row))
    buffer = io.StringIO(newline="")
    writer = csv.DictWriter(buffer, fieldnames=columns, restval="")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


CLAIM = ".claim"
"""The file whose lock marks a run folder as taken by a running evaluate.py (:func:`claim_folder`)."""
PARTIAL = "episodes.partial.jsonl"
"""The finished episodes of a running (or interrupted) run: :class:`PartialLog`."""
RUN_FILE = "run.json"
"""A run's command and arguments, written before its first episode (what ``evaluate.py resume`` reruns)."""


FINISHED = ("summary.json", RUN_FILE)
"""Files that mark a folder as holding a run (finished, when no :data:`PARTIAL` is beside them)."""

_CLAIMS: dict[Path, int] = {}
"""The claims this process holds: run folder -> the open, locked file descriptor of its :data:`CLAIM`."""


def prepare_folder(output: str | Path, run: str | None = None, *, overwrite: bool = False) -> Path:
    """Create and claim ``output/run`` (``run`` a timestamp by default) and prove it is writable.

    The claim is an exclusive lock on the folder's :data:`CLAIM` file
    (:func:`claim_folder`): two runs never write one folder, and a killed
    run's claim is free at once. A timestamp whose folder exists (another
    run of the same second) gets a suffix (``-2``, ``-3``, ...). A named run
    whose folder is claimed, or holds an interrupted run's
    ``episodes.partial.jsonl``, is refused; one whose folder holds a finished
    run is refused unless ``overwrite`` (which removes that run's files
    first). Call :func:`release_folder` when the run ends.

    Parameters
    ----------
    output : str or Path
        The results folder.
    run : str, optional
        This run's subfolder.
    overwrite : bool
        Replace a finished run of the same name (``--overwrite``).

    Returns
    -------
    Path
        The run folder.

    Raises
    ------
    ValueError
        If the folder is another run's, holds an interrupted run's episodes or (without ``overwrite``)
        a finished run, or cannot be created or written to; the message says which and what to do.
    """
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for attempt in range(1, 100):
        folder = Path(output) / (run or (stamp if attempt == 1 else f"{stamp}-{attempt}"))
        try:
            # A timestamp names a new folder (another run of this second has its own); a named run may reuse its folder.
            folder.mkdir(parents=True, exist_ok=run is not None)
            if (folder / PARTIAL).exists() and run is not None:
                raise ValueError(
                    f"{folder} holds the finished episodes of an interrupted run ({PARTIAL}); "
                    f"finish it with `python evaluate.py resume {folder}`, choose another --run, "
                    "or move that file away to start over"
                )
            claim_folder(folder)
        except FileExistsError:
            if run is None:
                continue  # another run took this second's name: the next suffix
            raise ValueError(
                f"another evaluate.py run{_holder(folder)} is writing {folder}; wait for it or choose another --run"
            ) from None
        except OSError as err:
            raise ValueError(f"cannot write results to {folder}: {err.strerror or err}; choose another --output") from err
        finished = [name for name in FINISHED if (folder / name).exists()]
        if finished and not overwrite:
            release_folder(folder)
            raise ValueError(
                f"{folder} holds a finished run ({finished[0]}); pass --overwrite to replace it, or choose another --run"
            )
        if finished:
            for path in folder.iterdir():
                if path.is_file() and path.name != CLAIM:
                    path.unlink()
        return folder
    raise ValueError(f"cannot find a free run folder for {stamp} under {output}; give --run a name")


def resume_folder(folder: str | Path) -> Path:
    """Claim an interrupted run's folder again (``evaluate.py resume``).

    Parameters
    ----------
    folder : str or Path
        The run folder: it holds ``run.json`` and ``episodes.partial.jsonl``.

    Returns
    -------
    Path

    Raises
    ------
    ValueError
        If the folder holds no interrupted run, or a live process still claims it.
    """
    folder = Path(folder)
    if not (folder / RUN_FILE).is_file():
        raise ValueError(f"{folder} holds no evaluate.py run to resume (no {RUN_FILE}); give the run's folder")
    if not (folder / PARTIAL).is_file():
        raise ValueError(f"{folder} holds no interrupted run ({PARTIAL} is gone: the run finished); nothing to resume")
    try:
        claim_folder(folder)
    except FileExistsError:
        raise ValueError(f"evaluate.py{_holder(folder)} is still writing {folder}; wait for it or stop it first") from None
    return folder


def claim_folder(folder: Path) -> None:
    """Take ``folder``'s claim, or raise FileExistsError if a live process holds it.

    The claim is an exclusive ``flock`` on :data:`CLAIM` (which holds the
    PID, for messages), kept until :func:`release_folder`: the kernel drops
    it when the process ends, so a killed run's claim is free at once, and
    taking it is one atomic step however many processes race for it. (Where
    ``fcntl`` is missing, Windows, the claim is the file itself, created
    with ``O_EXCL``; a killed run's must then be deleted by hand.)

    Parameters
    ----------
    folder : Path

    Raises
    ------
    FileExistsError
        If another live process holds the claim.
    """
    path = folder / CLAIM
    pid = f"{os.getpid()}\n".encode()
    if fcntl is None:  # pragma: no cover - Windows
        handle = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        os.write(handle, pid)
    else:
        while True:
            handle = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(handle)
                raise FileExistsError(path) from None
            # The holder may have released (unlinked) the file between this open and this lock: then the lock is
            # on a file nobody else sees, and the claim is the one at the path now.
            try:
                if os.fstat(handle).st_ino == os.stat(path).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(handle)
        # Over the dead holder's PID, then cut to length: a refused racer reading the file for the holder's PID
        # (_holder) never finds it empty, as it did between a truncation and the write.
        os.pwrite(handle, pid, 0)
        os.ftruncate(handle, len(pid))
    _CLAIMS[folder.absolute()] = handle


def _holder(folder: Path) -> str:
    """`` (PID n)`` of the claim's holder, as far as its file says."""
    try:
        words = (folder / CLAIM).read_text().split()
    except OSError:
        return ""
    # The first line: while a new holder writes its PID over a longer one, the old one's tail may follow it.
    return f" (PID {words[0]})" if words and words[0].isdigit() else ""


def read_partial(path: Path) -> list[dict[str, Any]]:
    """The rows a :class:`PartialLog` kept, ``null`` read back as NaN; a last line cut by a kill is dropped.

    Parameters
    ----------
    path : Path

    Returns
    -------
    list of dict

    Raises
    ------
    ValueError
        For a line other than the last that is not a JSON row (the file is not a partial log).
    """
    lines = path.read_text().splitlines()
    rows = []
    for number, line in enumerate(lines, start=1):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if number == len(lines):
                break  # killed while writing it: that episode runs again
            raise ValueError(f"{path}, line {number}, is not a JSON row: {line[:60]!r}") from None
        rows.append({key: math.nan if value is None else value for key, value in row.items()})
    return rows


def release_folder(folder: Path) -> None:
    """Give up a run folder's claim (:func:`claim_folder`): the run is over.

    Parameters
    ----------
    folder : Path
    """
    handle = _CLAIMS.pop(folder.absolute(), None)
    if handle is None:
        return
    # Unlinked while still locked: a racer that opened the file just before sees its lock on a removed file (claim_folder).
    (folder / CLAIM).unlink(missing_ok=True)
    os.close(handle)


class PartialLog:
    """The episodes a running sweep has finished, one JSON line each, flushed as they come.

    Use as a context manager; :meth:`finish` removes the file once the
    complete results are written, so a file that remains means the run was
    interrupted and holds what it had done.

    Parameters
    ----------
    path : Path
        The ``.jsonl`` file.
    append : bool
        Keep what the file holds (a resumed run) instead of starting it empty.
    """

    def __init__(self, path: Path, append: bool = False) -> None:
        self.path = path
        if append:
            _drop_cut_line(path)
        self._stream = open(path, "a" if append else "w")

    def write(self, row: Mapping[str, Any]) -> None:
        """Append one row and flush it to disk.

        Parameters
        ----------
        row : mapping
            One episode's row.
        """
        self._stream.write(json_text(row, indent=None) + "\n")
        # Flushed per row: a killed run keeps every finished episode.
        self._stream.flush()

    def finish(self) -> None:
        """Close and remove the log: the complete results are written."""
        self._stream.close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> PartialLog:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None) -> None:
        self._stream.close()


def _drop_cut_line(path: Path) -> None:
    """Cut a last line a kill left unfinished (no newline), so appended rows start on a line of their own."""
    data = path.read_bytes() if path.exists() else b""
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as stream:
            stream.truncate(data.rfind(b"\n") + 1)


_PACKAGES = ("pam-envs", "numpy", "scipy", "gymnasium", "osqp", "daqp", "stable-baselines3", "torch", "matplotlib")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _commit(repository: Path) -> str | None:
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repository, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def run_metadata(arguments: Mapping[str, Any], repository: Path) -> dict[str, Any]:
    """What ``summary.json`` records of a run besides its results.

    Parameters
    ----------
    arguments : mapping
        The run's arguments.
    repository : Path
        The git checkout the code came from.

    Returns
    -------
    dict
        ``arguments``, ``versions`` (Python and the main packages) and ``commit`` (None outside git).
    """
    return {"arguments": dict(arguments), "versions": _versions(), "commit": _commit(repository)}
