"""Result files: atomic writes, CSV, the partial log of a running sweep, summaries and run metadata."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, cast

import numpy as np

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

import gymnasium as gym

from pam_envs._render import display
from pam_envs.evaluation.metrics import summarize, t_interval, worst_violation
from pam_envs.evaluation.scenarios import DEFAULT_SCENARIOS
from pam_envs.tracking import TrackingEnv

__all__ = [
    "COLUMNS",
    "KEY_COLUMNS",
    "columns_text",
    "constraint_units",
    "format_constraint_table",
    "format_mismatch_table",
    "format_table",
    "summary_rows",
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


def summary_rows(
    rows: Iterable[Mapping[str, Any]],
    settings: Sequence[str] = ("preview",),
    group: Callable[[str], tuple[str, int] | None] | None = None,
) -> list[dict[str, Any]]:
    """Mean and 95 % interval of every metric per env, scenario and controller, and per group of training seeds.

    Over episodes: the mean and its percentile bootstrap interval
    (:func:`~pam_envs.evaluation.metrics.summarize`). Over the training
    seeds of a group (``group(controller)``: the agents of one training-seed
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
    group : callable, optional
        ``group(controller) -> (group, training seed)``, or None for a controller in no group
        (the scripts pass ``controllers.agents.seed_group``); no groups if None.

    Returns
    -------
    list of dict
        Long format: ``env, scenario, controller, metric, n, mean, ci_low, ci_high, over``; ``over`` is
        ``"episodes"`` or ``"training seeds"`` (then ``controller`` is the group, ``n`` its seeds). A group's
        member rows name it in ``group``.
    """
    groups: dict[tuple[str, str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["env"], row["scenario"], row["controller"])].append(row)
    out = []
    skip = {*KEY_COLUMNS, *settings}
    for (env_id, scenario, controller), members in groups.items():
        metrics = [k for k in members[0] if k not in skip]
        member = None if group is None else group(controller)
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
                    **({} if member is None else {"group": member[0]}),
                }
            )
    return out + ([] if group is None else _seed_group_rows(groups, skip, group))


def _seed_group_rows(
    groups: Mapping[tuple[str, str, str], list[Mapping[str, Any]]],
    skip: set[str],
    group: Callable[[str], tuple[str, int] | None],
) -> list[dict[str, Any]]:
    """The rows of :func:`summary_rows` over training seeds."""
    by_group: dict[tuple[str, str, str], dict[int, list[Mapping[str, Any]]]] = defaultdict(dict)
    for (env_id, scenario, controller), members in groups.items():
        member = group(controller)
        if member is not None:
            by_group[(env_id, scenario, member[0])][member[1]] = members
    out = []
    for (env_id, scenario, name), seeds in by_group.items():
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
                    "controller": name,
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
    order = {name: i for i, name in enumerate(DEFAULT_SCENARIOS)}
    keys = sorted(
        {
            (r["env"], r["scenario"], r["controller"])
            for r in summary
            if not r.get("group") or (r["env"], r["scenario"], r["group"]) not in grouped
        },
        key=lambda k: (k[0], order.get(k[1], 99), k[2]),
    )
    return index, keys


def _label(
    label: Callable[[str], str], index: Mapping[tuple[str, str, str, str], Mapping[str, Any]], key: tuple[str, str, str]
) -> str:
    """A cell's controller label; a group of training seeds says how many."""
    row = index[(*key, "nrmse_pct")]
    return f"{label(key[2])} ({row['n']} seeds)" if row.get("over") == "training seeds" else label(key[2])


def _interval(row: Mapping[str, Any], scale: float = 1.0, width: int = 0, digits: int = 2) -> str:
    """``mean [low, high]``, or for one sample ``mean (n=1, no CI)``: one value has no interval to show."""
    mean = f"{scale * row['mean']:{width}.{digits}f}"
    if row.get("n", 2) < 2:
        return f"{mean} (n=1, no CI)"
    low, high = (f"{scale * row[k]:{max(width - 1, 0)}.{digits}f}" for k in ("ci_low", "ci_high"))
    return f"{mean} [{low}, {high}]"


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
        ci = _interval(nrmse, width=6)
        # Only a safety filter reports interventions: the others show a dash.
        changed = index.get((env_id, scenario, controller, "intervention_rate"))
        changed_text = f"{100 * changed['mean']:.2f}" if changed is not None else "-"
        lines.append(
            f"{env_id:12s} {scenario:9s} {_label(label, index, (env_id, scenario, controller)):28s} {ci:>24s} {worst:18.2f} {predict:11.1f} {fallback:11.2f} {changed_text:>17s}"
        )
    return "\n".join(lines)


def constraint_units(env_ids: Iterable[str]) -> dict[str, str]:
    """The SI unit of each constrained quantity of the envs, by name (the plants' own units).

    Parameters
    ----------
    env_ids : iterable of str
        Registered env ids.

    Returns
    -------
    dict of str to str
        ``{"current": "A", "speed": "rad/s", "contraction": "m", "pressure": "bar", ...}``.
    """
    units: dict[str, str] = {}
    for env_id in env_ids:
        env = gym.make(env_id)
        units.update(cast(TrackingEnv, env.unwrapped).plant.units)
        env.close()
    return units


def format_constraint_table(
    summary: Sequence[Mapping[str, Any]], label: Callable[[str], str] = str, units: Mapping[str, str] | None = None
) -> str:
    """Per constraint, the violating-step % and peak excess of every cell, as a Markdown table (``constraints.md``).

    Parameters
    ----------
    summary : sequence of mapping
        :func:`summary_rows` output.
    label : callable
        Display name of a controller spec.
    units : mapping of str to str, optional
        Each constraint's SI unit (``{"current": "A", "contraction": "m"}``, :func:`constraint_units`): its peak
        column names the unit, in the unit the figures draw it in (the contraction in mm).

    Returns
    -------
    str
        One row per env, scenario and controller; per constraint its mean violating-step % with the 95 %
        bootstrap interval and its largest mean peak excess; an env without a constraint shows "-".
    """
    index, keys = _cells(summary)
    constraints = sorted({r["metric"].rsplit(".", 1)[0] for r in summary if r["metric"].endswith(".violation_fraction")})
    header = ["env", "scenario", "controller", "n", "NRMSE % [95 % CI]"]
    scales = {name: display((units or {}).get(name, "")) for name in constraints}
    for name in constraints:
        unit = f" [{scales[name][1]}]" if scales[name][1] else ""
        header += [f"{name}: violating steps % [95 % CI]", f"{name}: mean peak excess{unit}"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for env_id, scenario, controller in keys:
        nrmse = index[(env_id, scenario, controller, "nrmse_pct")]
        cells = [
            env_id,
            scenario,
            _label(label, index, (env_id, scenario, controller)),
            str(nrmse["n"]),
            _interval(nrmse),
        ]
        for name in constraints:
            fraction = index.get((env_id, scenario, controller, f"{name}.violation_fraction"))
            peak = index.get((env_id, scenario, controller, f"{name}.peak"))
            if fraction is None or peak is None:
                cells += ["-", "-"]
                continue
            cells.append(_interval(fraction, scale=100))
            cells.append(f"{scales[name][0] * peak['mean']:.3g}")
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
