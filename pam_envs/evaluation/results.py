"""Result files: atomic writes, CSV, the partial log of a running sweep, summaries and run metadata."""

from __future__ import annotations

import csv
import importlib.metadata
import io
import json
import math
import os
import platform
import re
import subprocess
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from pam_envs.evaluation.metrics import summarize, t_interval, worst_violation
from pam_envs.evaluation.scenarios import DEFAULT_SCENARIOS

__all__ = [
    "CLAIM",
    "COLUMNS",
    "KEY_COLUMNS",
    "PartialLog",
    "columns_text",
    "csv_text",
    "format_constraint_table",
    "format_mismatch_table",
    "format_table",
    "json_text",
    "prepare_folder",
    "read_partial",
    "release_folder",
    "resume_folder",
    "run_metadata",
    "seed_group",
    "seed_members",
    "summary_rows",
    "write_atomic",
]

KEY_COLUMNS = ("env", "scenario", "controller", "seed")
"""The columns that name an episode; every other column of ``episodes.csv`` is a metric or a setting."""

COLUMNS: dict[str, tuple[str, str]] = {
    "env": ("env id", ""),
    "scenario": ("scenario name", ""),
    "controller": ("controller spec", ""),
    "seed": ("episode seed (the same episode for every controller)", ""),
    "preview": ("reference preview P", "samples"),
    "axis": ("mismatch sweep: the perturbed parameter, or load", ""),
    "level": ("mismatch sweep: relative perturbation (load: fraction of the disturbance range)", "1"),
    "rmse": ("root-mean-square tracking error", "{output}"),
    "nrmse_pct": ("RMSE over the reference range", "%"),
    "iae": ("integral of the absolute tracking error", "{output} s"),
    "max_abs_error": ("largest absolute tracking error", "{output}"),
    "rise_time": ("step: 10-90 % rise time (NaN if never reached)", "s"),
    "overshoot_pct": ("step: overshoot over the step size", "%"),
    "settling_time": ("step: time to stay within 2 % of the step", "s"),
    "steady_state_error": ("step: mean error over the last 10 % after the step", "{output}"),
    "holds": ("steps scenario: held levels scored", "count"),
    "hold_error_pct": ("steps scenario: largest end-of-hold error over the reference range", "%"),
    "hold_error": ("steps scenario: largest end-of-hold error", "{output}"),
    "input_effort": ("mean |input - operating input|", "{input}"),
    "mean_abs_input_rate": ("mean |du/dt|", "{input}/s"),
    ".violating_steps": ("steps whose excess over the bound is beyond the solvers' accuracy (violation_tolerances)", "count"),
    ".violation_fraction": ("violating steps over all steps", "1"),
    ".peak": ("largest excess over the bound (0 if never exceeded; not the largest value)", "{constraint}"),
    ".integral": ("integral of the excess over the bound", "{constraint} s"),
    ".first_violation_time": ("time of the first violating step (NaN if none)", "s"),
    "predict_mean": ("mean wall time of predict", "s"),
    "predict_p99": ("99th percentile of predict's wall time", "s"),
    "predict_max": ("longest predict", "s"),
    "predict_over_dt_fraction": ("fraction of steps whose predict took longer than the sample time", "1"),
    "fallback_fraction": ("fraction of steps a fallback answered (a failed or skipped solve)", "1"),
    "intervention_rate": ("safety filter: fraction of steps it changed the action", "1"),
    "mean_action_change": ("safety filter: mean |change| of the action", "normalized action"),
    "return": ("sum of the env's rewards", "1"),
}
"""Every column of ``episodes.csv`` (and ``sweep.csv``): its meaning and unit; ``.x`` entries are per constraint
(``<constraint>.x``), ``{output}``, ``{input}`` and ``{constraint}`` stand for the env's units (:func:`columns_text`)."""


def columns_text(columns: Sequence[str], units: Mapping[str, str], output: str, input_name: str) -> str:
    """``columns.md``: a Markdown table of a run's CSV columns with meaning and unit in this env's units.

    Parameters
    ----------
    columns : sequence of str
        The CSV's columns.
    units : mapping of str to str
        Unit of every state, input and output by name (``Episode.units``); a rate constraint ``<input>_rate`` gets ``<unit>/s``.
    output, input_name : str
        The env's tracked output and its input.

    Returns
    -------
    str

    Raises
    ------
    KeyError
        For a column :data:`COLUMNS` does not document.
    """
    lines = ["| column | meaning | unit |", "|---|---|---|"]
    for column in columns:
        base, _, metric = column.rpartition(".")
        meaning, unit = COLUMNS[f".{metric}"] if base else COLUMNS[column.split("[")[0]]
        constraint = units.get(base, f"{units.get(base.removesuffix('_rate'), '')}/s" if base.endswith("_rate") else "")
        unit = unit.format(output=units.get(output, ""), input=units.get(input_name, ""), constraint=constraint)
        lines.append(f"| `{column}` | {meaning} | {unit} |")
    return "\n".join(lines) + "\n"


_PACKAGES = ("pam-envs", "numpy", "scipy", "gymnasium", "osqp", "daqp", "stable-baselines3", "torch", "matplotlib")


def write_atomic(path: Path, text: str) -> None:
    """Write a file whole or not at all: a temporary file in the same folder, then a rename.

    Parameters
    ----------
    path : Path
        The file to write.
    text : str
        Its content.
    """
    # Same folder, so the rename is atomic; hidden name, so a half-written file is never taken for a result.
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(handle, "w", newline="") as stream:
            stream.write(text)
        # mkstemp makes the file 0600; a result file gets the mode open() would give it (0644 under umask 022).
        os.chmod(temporary, 0o666 & ~_umask())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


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
"""The file that marks a run folder as taken by a running evaluate.py (removed by :func:`release_folder`)."""
PARTIAL = "episodes.partial.jsonl"
"""The finished episodes of a running (or interrupted) run: :class:`PartialLog`."""
RUN_FILE = "run.json"
"""A run's command and arguments, written before its first episode (what ``--resume`` reruns)."""


def prepare_folder(output: str | Path, run: str | None = None) -> Path:
    """Create and claim ``output/run`` (``run`` a timestamp by default) and prove it is writable.

    The claim is a file created exclusively (``O_EXCL``): two runs never write
    one folder. A timestamp whose folder exists (another run of the same
    second) gets a suffix (``-2``, ``-3``, ...); a named run whose folder is
    claimed, or holds an interrupted run's ``episodes.partial.jsonl``, is
    refused (a finished named run is replaced by a rerun of its name). Call
    :func:`release_folder` when the run ends.

    Parameters
    ----------
    output : str or Path
        The results folder.
    run : str, optional
        This run's subfolder.

    Returns
    -------
    Path
        The run folder.

    Raises
    ------
    ValueError
        If the folder is another run's, holds an interrupted run's episodes,
        or cannot be created or written to; the message says which and what to do.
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
                    f"finish it with `python evaluate.py --resume {folder}`, choose another --run, "
                    "or move that file away to start over"
                )
            _claim(folder)
        except FileExistsError:
            if run is None:
                continue  # another run took this second's name: the next suffix
            raise ValueError(
                f"another evaluate.py run is writing {folder}; wait for it or choose another --run "
                f"(if none is running, it was killed: delete {folder / CLAIM})"
            ) from None
        except OSError as err:
            raise ValueError(f"cannot write results to {folder}: {err.strerror or err}; choose another --output") from err
        return folder
    raise ValueError(f"cannot find a free run folder for {stamp} under {output}; give --run a name")


def resume_folder(folder: str | Path) -> Path:
    """Claim an interrupted run's folder again (``evaluate.py --resume``).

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
    claim = folder / CLAIM
    if claim.exists():
        text = claim.read_text().strip()
        if text.isdigit() and _alive(int(text)):
            raise ValueError(f"evaluate.py (PID {text}) is still writing {folder}; wait for it or stop it first")
        claim.unlink()  # the claim of a run that was killed
    try:
        _claim(folder)
    except FileExistsError:
        raise ValueError(f"another evaluate.py run claimed {folder} just now; wait for it") from None
    return folder


def _claim(folder: Path) -> None:
    """Create ``folder``'s claim exclusively, holding this process's PID; FileExistsError if another run holds it.

    Written before any episode runs: an unwritable folder is a bad request (exit 2), not a lost run.
    """
    handle = os.open(folder / CLAIM, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    with os.fdopen(handle, "w") as stream:
        stream.write(f"{os.getpid()}\n")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    return pid != os.getpid()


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
    """Remove a run folder's claim (:func:`prepare_folder`): the run is over.

    Parameters
    ----------
    folder : Path
    """
    (folder / CLAIM).unlink(missing_ok=True)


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


_SEED_RUN = re.compile(r"seed-(\d+)")


def seed_group(spec: str) -> tuple[str, int] | None:
    """The training-seed group of an agent spec: ``sb3:DIR/seed-S`` (``/model.zip`` optional) -> ``("sb3:DIR", S)``.

    ``train.py --seeds 0 1 2 --output DIR`` writes one run per seed into
    ``DIR/seed-S``; a spec naming one of them belongs to the group ``sb3:DIR``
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
    return [f"{prefix}sb3:{(folder / f'seed-{seed}').as_posix()}" for seed in seeds] or [spec]


def summary_rows(rows: Iterable[Mapping[str, Any]], settings: Sequence[str] = ("preview",)) -> list[dict[str, Any]]:
    """Mean and 95 % interval of every metric per env, scenario and controller, and per group of training seeds.

    Over episodes: the mean and its percentile bootstrap interval
    (:func:`~pam_envs.evaluation.metrics.summarize`). Over the training
    seeds of a group (:func:`seed_group`: agents of one ``train.py --seeds``
    folder): each seed's mean over its episodes, then their mean and
    Student's t interval (:func:`~pam_envs.evaluation.metrics.t_interval`),
    so the interval is the spread of training, with every seed scored on the
    same episodes.

    Parameters
    ----------
    rows : iterable of mapping
        ``episodes.csv`` rows.
    settings : sequence of str
        Columns that are settings, not metrics (skipped).

    Returns
    -------
    list of dict
        Long format: ``env, scenario, controller, metric, n, mean, ci_low, ci_high, over``; ``over`` is
        ``"episodes"`` or ``"training seeds"`` (then ``controller`` is the group, ``n`` its seeds).
    """
    groups: dict[tuple[str, str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["env"], row["scenario"], row["controller"])].append(row)
    out = []
    skip = {*KEY_COLUMNS, *settings}
    for (env_id, scenario, controller), members in groups.items():
        metrics = [k for k in members[0] if k not in skip]
        for metric in metrics:
            mean, low, high = summarize([m[metric] for m in members if metric in m])
            out.append(
                {
                    "env": env_id,
                    "scenario": scenario,
                    "controller": controller,
                    "metric": metric,
                    "n": len(members),
                    "mean": mean,
                    "ci_low": low,
                    "ci_high": high,
                    "over": "episodes",
                }
            )
    return out + _seed_group_rows(groups, skip)


def _seed_group_rows(groups: Mapping[tuple[str, str, str], list[Mapping[str, Any]]], skip: set[str]) -> list[dict[str, Any]]:
    """The rows of :func:`summary_rows` over training seeds."""
    by_group: dict[tuple[str, str, str], dict[int, list[Mapping[str, Any]]]] = defaultdict(dict)
    for (env_id, scenario, controller), members in groups.items():
        member = seed_group(controller)
        if member is not None:
            by_group[(env_id, scenario, member[0])][member[1]] = members
    out = []
    for (env_id, scenario, group), seeds in by_group.items():
        metrics = [k for k in next(iter(seeds.values()))[0] if k not in skip]
        for metric in metrics:
            means = []
            for episodes in seeds.values():
                values = [float(m[metric]) for m in episodes if m.get(metric, "") != "" and math.isfinite(float(m[metric]))]
                if values:
                    means.append(float(np.mean(values)))
            if not means:
                continue
            low, high = t_interval(np.array(means))
            out.append(
                {
                    "env": env_id,
                    "scenario": scenario,
                    "controller": group,
                    "metric": metric,
                    "n": len(means),
                    "mean": float(np.mean(means)),
                    "ci_low": float(low),
                    "ci_high": float(high),
                    "over": "training seeds",
                }
            )
    return out


def _cells(
    summary: Sequence[Mapping[str, Any]],
) -> tuple[dict[tuple[str, str, str, str], Mapping[str, Any]], list[tuple[str, str, str]]]:
    """The summary indexed by (env, scenario, controller, metric), and its cells in table order (scenarios as listed).

    A group of training seeds (rows ``over == "training seeds"``) stands for its members: the tables show the
    group and leave the single seeds to ``summary.csv``.
    """
    index = {(r["env"], r["scenario"], r["controller"], r["metric"]): r for r in summary}
    grouped = {(r["env"], r["scenario"], r["controller"]) for r in summary if r.get("over") == "training seeds"}

    def shown(key: tuple[str, str, str]) -> bool:
        group = seed_group(key[2])
        return group is None or (key[0], key[1], group[0]) not in grouped

    order = {name: i for i, name in enumerate(DEFAULT_SCENARIOS)}
    keys = sorted(
        {(r["env"], r["scenario"], r["controller"]) for r in summary if shown((r["env"], r["scenario"], r["controller"]))},
        key=lambda k: (k[0], order.get(k[1], 99), k[2]),
    )
    return index, keys


def _label(
    label: Callable[[str], str], index: Mapping[tuple[str, str, str, str], Mapping[str, Any]], key: tuple[str, str, str]
) -> str:
    """A cell's controller label; a group of training seeds says how many."""
    row = index[(*key, "nrmse_pct")]
    return f"{label(key[2])} ({row['n']} seeds)" if row.get("over") == "training seeds" else label(key[2])


def format_table(summary: Sequence[Mapping[str, Any]], label: Callable[[str], str] = str) -> str:
    """The evaluator's table: NRMSE [95 % CI], worst violating fraction, predict time, fallbacks and a filter's interventions per cell.

    Parameters
    ----------
    summary : sequence of mapping
        :func:`summary_rows` output.
    label : callable
        Display name of a controller spec.

    Returns
    -------
    str
        The table, one line per env, scenario and controller.
    """
    index, keys = _cells(summary)
    header = (
        f"{'env':12s} {'scenario':9s} {'controller':28s} {'NRMSE % [95% CI]':>24s} {'violating steps %':>18s} "
        f"{'predict us':>11s} {'fallbacks %':>11s} {'filter changed %':>17s}"
    )
    lines = [header, "-" * len(header)]
    for env_id, scenario, controller in keys:
        nrmse = index[(env_id, scenario, controller, "nrmse_pct")]
        fractions = {m: r["mean"] for (e, s, c, m), r in index.items() if (e, s, c) == (env_id, scenario, controller)}
        worst = worst_violation(fractions) * 100
        predict = index[(env_id, scenario, controller, "predict_mean")]["mean"] * 1e6
        fallback = index[(env_id, scenario, controller, "fallback_fraction")]["mean"] * 100
        ci = f"{nrmse['mean']:6.2f} [{nrmse['ci_low']:5.2f}, {nrmse['ci_high']:5.2f}]"
        # Only a safety filter reports interventions: the others show a dash.
        changed = index.get((env_id, scenario, controller, "intervention_rate"))
        changed_text = f"{100 * changed['mean']:.2f}" if changed is not None else "-"
        lines.append(
            f"{env_id:12s} {scenario:9s} {_label(label, index, (env_id, scenario, controller)):28s} {ci:>24s} {worst:18.2f} {predict:11.1f} {fallback:11.2f} {changed_text:>17s}"
        )
    return "\n".join(lines)


def format_constraint_table(summary: Sequence[Mapping[str, Any]], label: Callable[[str], str] = str) -> str:
    """Per constraint, the violating-step % and peak excess of every cell, as a Markdown table (``constraints.md``).

    Parameters
    ----------
    summary : sequence of mapping
        :func:`summary_rows` output.
    label : callable
        Display name of a controller spec.

    Returns
    -------
    str
        One row per env, scenario and controller; per constraint its mean violating-step % with the 95 %
        bootstrap interval and its largest mean peak excess; an env without a constraint shows "-".
    """
    index, keys = _cells(summary)
    constraints = sorted({r["metric"].rsplit(".", 1)[0] for r in summary if r["metric"].endswith(".violation_fraction")})
    header = ["env", "scenario", "controller", "n", "NRMSE % [95 % CI]"]
    for name in constraints:
        header += [f"{name}: violating steps % [95 % CI]", f"{name}: mean peak excess"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for env_id, scenario, controller in keys:
        nrmse = index[(env_id, scenario, controller, "nrmse_pct")]
        cells = [
            env_id,
            scenario,
            _label(label, index, (env_id, scenario, controller)),
            str(nrmse["n"]),
            f"{nrmse['mean']:.2f} [{nrmse['ci_low']:.2f}, {nrmse['ci_high']:.2f}]",
        ]
        for name in constraints:
            fraction = index.get((env_id, scenario, controller, f"{name}.violation_fraction"))
            peak = index.get((env_id, scenario, controller, f"{name}.peak"))
            if fraction is None or peak is None:
                cells += ["-", "-"]
                continue
            cells.append(f"{100 * fraction['mean']:.2f} [{100 * fraction['ci_low']:.2f}, {100 * fraction['ci_high']:.2f}]")
            cells.append(f"{peak['mean']:.3g}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def format_mismatch_table(
    cells: Sequence[Mapping[str, Any]], controllers: Mapping[str, Sequence[str]], label: Callable[[str], str] = str
) -> str:
    """The mismatch sweep's table: mean and worst NRMSE over the cells, and the violating steps, per env and controller.

    Parameters
    ----------
    cells : sequence of mapping
        ``sweep_cells`` output.
    controllers : mapping of str to sequence of str
        Env id -> controller specs, in table order.
    label : callable
        Display name of a controller spec.

    Returns
    -------
    str
    """
    lines = [f"{'env':12s} {'controller':16s} {'mean NRMSE %':>13s} {'worst NRMSE %':>14s} {'violating steps %':>18s}"]
    for env_id, specs in controllers.items():
        for spec in specs:
            mine = [c for c in cells if c["env"] == env_id and c["controller"] == spec]
            nrmse = [c["nrmse_pct"] for c in mine]
            violating = 100 * float(np.mean([c["violation_fraction"] for c in mine]))
            lines.append(f"{env_id:12s} {label(spec):16s} {np.mean(nrmse):13.2f} {max(nrmse):14.2f} {violating:18.2f}")
    return "\n".join(lines)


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
