"""The versioned benchmark suite ``pam-bench-v2`` (``evaluate.py benchmark``): its tasks, episodes and report.

A task is an env and a scenario; its one objective is the episode cost ``J = -sum(reward)`` of the env's own
reward, reported beside NRMSE, mean |du/dt| and violating steps. Every task runs in two information settings:
``none`` (the next reference sample only) and ``delay`` (the preview the EMG chain's electromechanical delay makes
available, :data:`DELAY_S`: the EMG that sets the reference that far ahead has already been measured). An episode of a
seed is the same episode in both (:meth:`~pam_envs.tracking.TrackingEnv.reference_spec`).

The run has three parts, each a list of :class:`~pam_envs.evaluation.sweep.Job` rows tagged with ``part``:

- ``headline``: every method on every task, setting and suite seed (:data:`SEEDS`); the ``oracle`` row (the
  full-information optimum of the episode: a QP on the linear envs, a local NLP optimum on the nonlinear muscle and
  the elbow) gives each row its optimality gap ``J / J_oracle - 1``;
- ``fronts``: the reward-matched MPC and the oracle at each move weight of :data:`MOVE_WEIGHTS` (the env's
  ``rate_weight``), on the first :data:`FRONT_EPISODES` seeds, against the headline's other methods;
- ``break-even``: on the muscles, the methods of :data:`BREAK_EVEN_METHODS` against the plant's parameter spread
  (:data:`SPREADS`, drawn per seed and unknown to the controllers).

Statistics are rliable's (:mod:`pam_envs.evaluation.stats`): IQM and mean with stratified bootstrap 95 % intervals
over (training seed x episode) for learned policies and over episodes for the others, the probability of improvement,
and performance profiles of the optimality gap. The report (:func:`report_blocks`) is one list of blocks written as
Markdown and as a self-contained HTML page; every number in its prose is computed here from the run's tables.
"""

from __future__ import annotations

import base64
import functools
import html
import math
import re
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, cast

import gymnasium as gym
import numpy as np
import tyro
from matplotlib.figure import Figure
from numpy.typing import NDArray

from pam_envs.emg import EMGProcessing
from pam_envs.evaluation.metrics import worst_violation
from pam_envs.evaluation.scenarios import Recording
from pam_envs.evaluation.stats import iqm, mean_of_means, performance_profile, probability_of_improvement, stratified_interval
from pam_envs.evaluation.sweep import Job
from pam_envs.recordings import RECORDED_EMG
from pam_envs.simulation import LinearSimulator
from pam_envs.tracking import TrackingEnv

__all__ = [
    "BREAK_EVEN_METHODS",
    "DELAY_S",
    "ENVS",
    "FRONT_EPISODES",
    "MOVE_WEIGHTS",
    "SEEDS",
    "SETTINGS",
    "SPREADS",
    "SUITE",
    "TASKS",
    "TWO_CHANNEL_ENVS",
    "BenchmarkArgs",
    "Block",
    "Group",
    "break_even_table",
    "crossing",
    "env_tasks",
    "front_claims",
    "front_method",
    "fronts_table",
    "headline_table",
    "html_text",
    "is_learned",
    "markdown_text",
    "preview_steps",
    "recording",
    "report_blocks",
    "shared_seeds",
    "with_costs",
]

SUITE = "pam-bench-v2"
"""The suite's name and version: a change to its tasks, seeds, settings or objective is a new version."""
ENVS = ("DCMotor-v0", "PAM-v0", "PAMNonlinear-v0", "PAMExo-v0")
"""The envs of the suite (v1 had the first three; v2 adds the elbow)."""
TASKS = ("emg", "emg-file", "stress")
"""The scenarios of each env (:func:`env_tasks`: the elbow has no ``emg-file``)."""
TWO_CHANNEL_ENVS = ("PAMExo-v0",)
"""Envs whose patient and intent need a flexor and an extensor EMG channel: the recorded ``emg-file`` has one channel,
so these run ``emg`` and ``stress`` only."""
SEEDS = tuple(range(20_000, 20_020))
"""The suite's episode seeds: disjoint from every training (0-9), search (1000 on), tuning (100-104) and
training-evaluation (10 000-10 002) seed of this project."""
DELAY_S = EMGProcessing().delay
"""The EMG chain's electromechanical delay [s] (``EMGProcessing.delay``, 60 ms; 40-100 ms is the range reported for
the biceps): the preview of the ``delay`` setting."""
SETTINGS = ("none", "delay")
"""The information settings: no preview, and the delay's preview."""
MOVE_WEIGHTS = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3)
"""The reward's move weights (``rate_weight``) the fronts sweep: the reward-matched MPC and the oracle at each."""
FRONT_EPISODES = 5
"""Seeds of each front point: the suite's first five."""
SPREADS = (0.0, 0.1, 0.2, 0.3, 0.4)
"""The break-even's parameter spreads (``parameter_spread``: each physical parameter drawn per seed within +-spread)."""
BREAK_EVEN_ENVS = ("PAM-v0", "PAMNonlinear-v0")
BREAK_EVEN_TASKS = ("emg", "stress")
BREAK_EVEN_METHODS = ("mpc", "mpc-of", "adaptive-mpc", "scheduled-mpc", "koopman-mpc")
"""The model-based methods of the break-even (those an env can run), against every shipped agent and the filtered SAC."""
ORACLE = "oracle"
NONLINEAR_ORACLE_EPISODES = 5
"""Seeds of the nonlinear muscle's oracle (a local NLP optimum, about 10 s an episode): the suite's first five, in
setting ``delay`` only (an episode is the same in both settings, so its optimum bounds both)."""
REFERENCE_METHOD = "mpc"
"""What the probability of improvement compares against: the preset MPC."""


@dataclass(frozen=True)
class BenchmarkArgs:
    """The versioned benchmark suite (pam-bench-v2): every method on the same tasks, its report in the run folder."""

    envs: tuple[str, ...] = ENVS
    """env ids of the suite to run"""
    tasks: tuple[str, ...] = TASKS
    """tasks (scenarios) of the suite to run"""
    episodes: int = len(SEEDS)
    """episodes per task, setting and method: the first N of the suite's 20 fixed seeds"""
    agents: bool = True
    """add the agents shipped in agents/<env>/ (those trained with each setting's preview)"""
    fronts: bool = True
    """run the trade-off fronts (the reward-matched MPC and the oracle at six move weights)"""
    break_even: bool = True
    """run the break-even against the plant's parameter spread (PAM-v0 and PAMNonlinear-v0)"""
    workers: int = 2
    """parallel worker processes"""
    output: str = "results"
    """folder for the results"""
    run: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: a timestamp)")] = None
    """name of this run's subfolder"""
    overwrite: bool = False
    """replace the finished run already in --output/--run"""
    progress: bool = True
    """show a progress bar on stderr"""


@functools.cache
def preview_steps(env_id: str, setting: str) -> int:
    """The reference preview of a setting on an env: 1 (the next sample) or ``1 + round(DELAY_S / dt)``.

    Parameters
    ----------
    env_id : str
    setting : {"none", "delay"}

    Returns
    -------
    int

    Raises
    ------
    ValueError
        For a setting that is none of :data:`SETTINGS`.
    """
    if setting not in SETTINGS:
        raise ValueError(f"unknown information setting {setting!r}; valid are {list(SETTINGS)}")
    dt = cast(TrackingEnv, gym.make(env_id).unwrapped).dt
    return 1 if setting == "none" else 1 + round(DELAY_S / dt)


@functools.cache
def is_linear(env_id: str) -> bool:
    """Whether an env simulates a linear plant (where the oracle is one convex QP).

    Parameters
    ----------
    env_id : str

    Returns
    -------
    bool
    """
    return isinstance(cast(TrackingEnv, gym.make(env_id).unwrapped).params.simulator(), LinearSimulator)


def recording(task: str) -> Recording | None:
    """A task's EMG recording: the recorded biceps EMG (:data:`~pam_envs.recordings.RECORDED_EMG`) for ``emg-file``.

    Parameters
    ----------
    task : str

    Returns
    -------
    Recording or None
        None for a task without a file.
    """
    return Recording(str(RECORDED_EMG)) if task == "emg-file" else None


def env_tasks(env_id: str, tasks: Sequence[str]) -> list[str]:
    """The tasks of ``tasks`` an env runs: all of them, but ``emg-file`` on an env of :data:`TWO_CHANNEL_ENVS`.

    Parameters
    ----------
    env_id : str
    tasks : sequence of str

    Returns
    -------
    list of str
    """
    return [t for t in tasks if not (t == "emg-file" and env_id in TWO_CHANNEL_ENVS)]


def _options(env_id: str, setting: str, **extra: Any) -> dict[str, Any]:
    return {"reference_preview": preview_steps(env_id, setting), "parameter_spread": 0.0, **extra}


def plan_methods(
    args: BenchmarkArgs, expand: Callable[..., list[str]], shipped: Callable[[str], list[str]]
) -> dict[tuple[str, str], list[str]]:
    """The checked methods of each env and setting.

    Parameters
    ----------
    args : BenchmarkArgs
    expand : callable
        ``expand(env_id, requested, preview=..., agents=False)``: checked specs (``controllers_for``).
    shipped : callable
        ``shipped(env_id)``: the env's shipped agents' specs.

    Returns
    -------
    dict of (env id, setting) to list of str
        The defaults of the env, the offset-free and reward-matched MPCs, the oracle on a linear env, and the shipped
        agents whose observation has the setting's preview.
    """
    plan = {}
    for env_id in args.envs:
        for setting in SETTINGS:
            preview = preview_steps(env_id, setting)
            base = expand(env_id, (), preview=preview, agents=False)
            extra = ["mpc-of", "mpc-matched", "mpc-matched-of"]
            methods = expand(env_id, list(dict.fromkeys([*base, *extra])), preview=preview, agents=False)
            if is_linear(env_id) or setting == "delay":
                try:
                    methods += expand(env_id, [ORACLE], preview=preview, agents=False)
                except ValueError:
                    pass  # the nonlinear oracle's CasADi is not installed: benchmark_notes says so
            for agent in shipped(env_id) if args.agents else []:
                try:
                    methods += expand(env_id, [agent], preview=preview, agents=False)
                except ValueError:
                    continue  # trained with another preview: not an agent of this setting
            plan[env_id, setting] = methods
    return plan


Group = Callable[[str], tuple[str, int] | None]
"""``group(spec)``: ``(group spec, training seed)`` of a seed group's member, else None (``controllers.agents.seed_group``)."""


def no_group(spec: str) -> None:
    """The :data:`Group` of a run without seed groups: no spec is a member of one.

    Parameters
    ----------
    spec : str
        A method's spec (unused).
    """
    return None


def shared_seeds(specs: Sequence[str], seeds: Sequence[int], group: Group = no_group) -> dict[str, list[int]]:
    """Each method's episode seeds in the break-even: all of ``seeds``, but a seed group's members share them.

    Member ``k`` of a group of ``n`` (ordered by training seed) takes ``seeds[k::n]``, so that a group runs as many
    episodes as a single agent and its runs are still (training seed x episode) pairs.

    Parameters
    ----------
    specs : sequence of str
    seeds : sequence of int
    group : callable

    Returns
    -------
    dict of str to list of int
    """
    members: dict[str, list[tuple[int, str]]] = defaultdict(list)
    for spec in specs:
        member = group(spec)
        if member is not None:
            members[member[0]].append((member[1], spec))
    shares = {spec: list(seeds) for spec in specs}
    for runs in members.values():
        for k, (_, spec) in enumerate(sorted(runs)):
            shares[spec] = list(seeds[k :: len(runs)])
    return shares


def benchmark_jobs(
    args: BenchmarkArgs,
    plan: Mapping[tuple[str, str], Sequence[str]],
    learned: Callable[[str], bool],
    group: Group = no_group,
    front_agents: Mapping[str, Sequence[tuple[str, float]]] | None = None,
) -> list[Job]:
    """Every episode of the run: the headline, the fronts and the break-even, in table order.

    Parameters
    ----------
    args : BenchmarkArgs
    plan : mapping
        :func:`plan_methods`.
    learned : callable
        Whether a spec is a learned policy (the break-even runs every learned one the plan has without preview).
    group : callable
        :data:`Group`: a seed group's members share the break-even's episodes (:func:`shared_seeds`).
    front_agents : mapping, optional
        Per env, the learned points of its fronts: ``(spec, rate_weight)`` of agents trained at that reward move weight
        (without preview), each run at its weight in setting ``none``.

    Returns
    -------
    list of Job
    """
    seeds = SEEDS[: args.episodes]
    jobs = []
    for (env_id, setting), methods in plan.items():
        for task in env_tasks(env_id, args.tasks):
            base = {"part": "headline", "setting": setting}
            jobs += [
                Job(env_id, task, m, s, _options(env_id, setting), extra=base, recording=recording(task))
                for m in methods
                for s in (seeds if m != ORACLE or is_linear(env_id) else seeds[:NONLINEAR_ORACLE_EPISODES])
            ]
    if args.fronts:
        for (env_id, setting), methods in plan.items():
            for task in env_tasks(env_id, args.tasks):
                for weight in MOVE_WEIGHTS:
                    cell = {"part": "fronts", "setting": setting, "rate_weight": weight}
                    options = _options(env_id, setting, rate_weight=weight)
                    jobs += [
                        Job(env_id, task, m, s, options, extra=cell, recording=recording(task))
                        for m in methods
                        if m == "mpc-matched" or (m == ORACLE and is_linear(env_id))
                        for s in seeds[:FRONT_EPISODES]
                    ]
        for env_id, agents in (front_agents or {}).items():
            for task in env_tasks(env_id, args.tasks):
                for spec, weight in agents:
                    cell = {"part": "fronts", "setting": "none", "rate_weight": weight}
                    options = _options(env_id, "none", rate_weight=weight)
                    jobs += [
                        Job(env_id, task, spec, s, options, extra=cell, recording=recording(task)) for s in seeds[:FRONT_EPISODES]
                    ]
    if args.break_even:
        for env_id in (e for e in BREAK_EVEN_ENVS if e in args.envs):
            methods = [m for m in plan[env_id, "none"] if m in BREAK_EVEN_METHODS or learned(m)]
            shares = shared_seeds(methods, seeds, group)
            for task in (t for t in BREAK_EVEN_TASKS if t in args.tasks):
                for spread in SPREADS[1:]:  # spread 0 is the headline's setting "none"
                    cell = {"part": "break-even", "setting": "none", "spread": spread}
                    options = _options(env_id, "none", parameter_spread=spread)
                    jobs += [
                        Job(env_id, task, m, s, options, extra=cell, recording=recording(task))
                        for m in methods
                        for s in shares[m]
                    ]
    return jobs


def row_key(row: Mapping[str, Any]) -> tuple[Any, ...]:
    """:func:`~pam_envs.evaluation.sweep.job_key` of a row's job.

    Parameters
    ----------
    row : mapping

    Returns
    -------
    tuple
    """
    keys = ("part", "setting") + {"fronts": ("rate_weight",), "break-even": ("spread",)}.get(row["part"], ())
    return (row["env"], row["scenario"], row["controller"], row["seed"], *(row[k] for k in keys))


def with_costs(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The rows with ``J`` (``-return``), ``violating_steps`` (summed over the constraints) and ``gap``.

    ``gap = J / J_oracle - 1`` against the oracle's row of the same env, task, part, weight and seed, in either
    setting (NaN where there is none).

    Parameters
    ----------
    rows : sequence of mapping

    Returns
    -------
    list of dict
    """
    out = []
    for row in rows:
        violating = sum(float(v) for k, v in row.items() if k.endswith(".violating_steps"))
        out.append({**row, "J": -float(row["return"]), "violating_steps": violating, "worst_violation": worst_violation(row)})

    def cell(row: Mapping[str, Any]) -> tuple[Any, ...]:
        # Not the setting: an episode of a seed is the same in both, and so is its optimum.
        return (
            row["env"],
            row["scenario"],
            row["part"],
            row.get("rate_weight", ""),
            row.get("spread", ""),
            row["seed"],
        )

    best = {cell(r): r["J"] for r in out if r["controller"] == ORACLE}
    for row in out:
        bound = best.get(cell(row))
        row["gap"] = math.nan if bound is None else row["J"] / bound - 1.0
    return out


def _interval(values: NDArray, statistic: Callable[[Any], float] = iqm) -> tuple[float, float]:
    if values.shape[0] < 2:
        return math.nan, math.nan
    return stratified_interval(values, statistic)


def headline_table(
    rows: Sequence[Mapping[str, Any]], label: Callable[[str], str] = str, group: Callable[[str], Any] | None = None
) -> list[dict[str, Any]]:
    """Per env, task, setting and method: IQM J with interval, mean J, IQM gap, NRMSE, effort, violations, P(beats MPC).

    A learned method's runs are its (training seed x episode) pairs: the seeds of a ``train.py seeds`` group are one
    method (``group``); the others' runs are episodes.

    Parameters
    ----------
    rows : sequence of mapping
        :func:`with_costs` rows of the ``headline`` part.
    label : callable
        A spec's short name.
    group : callable, optional
        ``group(spec)``: ``(group spec, training seed)`` or None (``controllers.agents.seed_group``).

    Returns
    -------
    list of dict
        One per cell, in the rows' order.
    """
    cells: dict[tuple[str, str, str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for row in rows:
        if row["part"] != "headline":
            continue
        member = None if group is None else group(row["controller"])
        method = row["controller"] if member is None else member[0]
        cells[row["env"], row["scenario"], row["setting"], method].append(row)
    table = []
    for (env_id, task, setting, method), runs in cells.items():
        cost = np.array([r["J"] for r in runs])
        reference = cells.get((env_id, task, setting, REFERENCE_METHOD))
        gaps = np.array([r["gap"] for r in runs])
        low, high = _interval(cost)
        entry: dict[str, Any] = {
            "env": env_id,
            "task": task,
            "setting": setting,
            "preview_steps": preview_steps(env_id, setting),
            "method": label(method),
            "spec": method,
            "runs": len(runs),
            "training_seeds": len({r["controller"] for r in runs}),
            "J_iqm": iqm(cost),
            "J_low": low,
            "J_high": high,
            "J_mean": mean_of_means(cost),
            "gap_iqm": iqm(gaps[np.isfinite(gaps)]) if np.any(np.isfinite(gaps)) else math.nan,
            "gap_runs": int(np.sum(np.isfinite(gaps))),
            "below_oracle": int(np.sum(gaps < -1e-9)),
            "nrmse_iqm": iqm(np.array([r["nrmse_pct"] for r in runs])),
            "input_rate_mean": float(np.mean([r["mean_abs_input_rate"] for r in runs])),
            "violating_steps_mean": float(np.mean([r["violating_steps"] for r in runs])),
            "episodes_violating": int(sum(r["violating_steps"] > 0 for r in runs)),
            "p_beats_mpc": math.nan,
        }
        if np.any(np.isfinite(gaps)):
            entry["gap_low"], entry["gap_high"] = _interval(gaps[np.isfinite(gaps)])
        else:
            entry["gap_low"] = entry["gap_high"] = math.nan
        if reference is not None and method != REFERENCE_METHOD:
            entry["p_beats_mpc"] = probability_of_improvement(-cost, -np.array([r["J"] for r in reference]))
        table.append(entry)
    return table


def front_method(name: str) -> str:
    """The one method of the fronts' learned groups trained at each move weight: ``sb3:sac-rate0.01-seeds`` ->
    ``sb3:sac-rate*-seeds``.

    Parameters
    ----------
    name : str
        A group's label.

    Returns
    -------
    str
    """
    return re.sub(r"-rate[0-9.e+-]*?(?=-seeds$|$)", "-rate*", name)


def fronts_table(
    rows: Sequence[Mapping[str, Any]], label: Callable[[str], str] = str, group: Group = no_group
) -> list[dict[str, Any]]:
    """The fronts' points: per env, task, setting, method and move weight, mean NRMSE, mean |du/dt| and violating steps.

    The swept methods (``fronts`` part) at each weight: the reward-matched MPC, the oracle, and the learned groups
    trained at that weight (one method, :func:`front_method`); every other headline method at the reward's own
    weight, over the same seeds. A seed group is one point, its seeds' episodes together.

    Parameters
    ----------
    rows : sequence of mapping
        :func:`with_costs` rows.
    label : callable
    group : callable
        :data:`Group`.

    Returns
    -------
    list of dict
    """
    seeds = set(SEEDS[:FRONT_EPISODES])
    points: dict[tuple[Any, ...], list[Mapping[str, Any]]] = defaultdict(list)
    for row in rows:
        if row["seed"] not in seeds or row["part"] == "break-even":
            continue
        if row["part"] == "headline" and row["controller"] in ("mpc-matched", ORACLE):
            continue  # their points are the swept ones
        weight = row.get("rate_weight", "") if row["part"] == "fronts" else ""
        member = group(row["controller"])
        method = label(row["controller"] if member is None else member[0])
        if row["part"] == "fronts" and is_learned(row["controller"]):
            method = front_method(method)
        points[row["env"], row["scenario"], row["setting"], method, weight].append(row)
    return [
        {
            "env": env_id,
            "task": task,
            "setting": setting,
            "method": method,
            "rate_weight": weight,
            "nrmse_mean": float(np.mean([r["nrmse_pct"] for r in runs])),
            "input_rate_mean": float(np.mean([r["mean_abs_input_rate"] for r in runs])),
            "violating_pct": 100.0 * float(np.mean([r["worst_violation"] for r in runs])),
            "episodes": len(runs),
        }
        for (env_id, task, setting, method, weight), runs in points.items()
    ]


def break_even_table(
    rows: Sequence[Mapping[str, Any]], label: Callable[[str], str] = str, group: Group = no_group
) -> list[dict[str, Any]]:
    """Per env, task, method and parameter spread: IQM J and IQM NRMSE with their intervals.

    Spread 0 is the headline's ``none`` setting, on the episodes each method runs in the break-even (a seed group's
    members share them: :func:`shared_seeds`); a group is one method.

    Parameters
    ----------
    rows : sequence of mapping
        :func:`with_costs` rows.
    label : callable
    group : callable
        :data:`Group`.

    Returns
    -------
    list of dict
    """
    episodes: dict[tuple[Any, ...], set[int]] = defaultdict(set)
    for row in rows:
        if row["part"] == "break-even":
            episodes[row["env"], row["scenario"], row["controller"]].add(row["seed"])
    cells: dict[tuple[Any, ...], list[Mapping[str, Any]]] = defaultdict(list)
    for row in rows:
        if row["seed"] not in episodes.get((row["env"], row["scenario"], row["controller"]), ()):
            continue
        member = group(row["controller"])
        method = row["controller"] if member is None else member[0]
        if row["part"] == "break-even":
            cells[row["env"], row["scenario"], method, float(row["spread"])].append(row)
        elif row["part"] == "headline" and row["setting"] == "none":
            cells[row["env"], row["scenario"], method, 0.0].append(row)
    table = []
    for (env_id, task, method, spread), runs in sorted(
        cells.items(), key=lambda item: (item[0][0], item[0][1], item[0][2], item[0][3])
    ):
        cost, nrmse = np.array([r["J"] for r in runs]), np.array([r["nrmse_pct"] for r in runs])
        j_low, j_high = _interval(cost)
        n_low, n_high = _interval(nrmse)
        table.append(
            {
                "env": env_id,
                "task": task,
                "method": label(method),
                "spec": method,
                "spread": spread,
                "runs": len(runs),
                "J_iqm": iqm(cost),
                "J_low": j_low,
                "J_high": j_high,
                "nrmse_iqm": iqm(nrmse),
                "nrmse_low": n_low,
                "nrmse_high": n_high,
            }
        )
    return table


def crossing(table: Sequence[Mapping[str, Any]], env_id: str, task: str, learned: str, model_based: str) -> float | None:
    """The least spread where ``learned``'s J interval lies wholly below ``model_based``'s (None: no crossing).

    Parameters
    ----------
    table : sequence of mapping
        :func:`break_even_table`.
    env_id, task : str
    learned, model_based : str
        Methods (display names) of the table.

    Returns
    -------
    float or None
    """

    def at(method: str) -> dict[float, Mapping[str, Any]]:
        return {r["spread"]: r for r in table if r["env"] == env_id and r["task"] == task and r["method"] == method}

    mine, theirs = at(learned), at(model_based)
    for spread in sorted(set(mine) & set(theirs)):
        if mine[spread]["J_high"] < theirs[spread]["J_low"]:
            return spread
    return None


# ---------------------------------------------------------------------------------------------------- figures
def _task_title(env_id: str, task: str) -> str:
    return f"{env_id}, {task}"


def profile_figure(rows: Sequence[Mapping[str, Any]], label: Callable[[str], str] = str) -> Figure | None:
    """Performance profiles of the optimality gap over the linear envs' tasks, one panel per setting (None: no oracle rows).

    Parameters
    ----------
    rows : sequence of mapping
        :func:`with_costs` rows.
    label : callable

    Returns
    -------
    Figure or None
    """
    headline = [
        r for r in rows if r["part"] == "headline" and is_linear(r["env"]) and np.isfinite(r["gap"]) and r["controller"] != ORACLE
    ]
    if not headline:
        return None
    thresholds = np.logspace(-3, 3, 121)
    figure = Figure(figsize=(11, 4.2))
    axes = figure.subplots(1, len(SETTINGS), sharey=True)
    for ax, setting in zip(np.atleast_1d(axes), SETTINGS):
        mine = [r for r in headline if r["setting"] == setting]
        tasks = sorted({(r["env"], r["scenario"]) for r in mine})
        for method in dict.fromkeys(r["controller"] for r in mine):
            per_task = [[r["gap"] for r in mine if r["controller"] == method and (r["env"], r["scenario"]) == t] for t in tasks]
            if any(len(g) == 0 for g in per_task) or len({len(g) for g in per_task}) != 1:
                continue  # a profile needs the method on every task, with as many runs on each
            fraction, low, high = performance_profile(np.array(per_task).T, thresholds)
            (line,) = ax.plot(thresholds, fraction, label=label(method))
            ax.fill_between(thresholds, low, high, color=line.get_color(), alpha=0.15)
        ax.set(xscale="log", xlabel="optimality gap tau  (J / J_oracle - 1)", title=f"setting {setting!r}: {len(tasks)} tasks")
        ax.grid(True, which="both", alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("fraction of runs with gap <= tau")
    np.atleast_1d(axes)[-1].legend(fontsize=8, loc="lower right")
    figure.suptitle(
        "Performance profiles of the optimality gap (higher and further left is better; 95 % stratified bootstrap bands)"
    )
    figure.tight_layout()
    return figure


def _dominates(q: tuple[float, float], p: tuple[float, float]) -> bool:
    """Whether point ``q`` is another point at least as good as ``p`` on both axes (lower is better on each)."""
    return q != p and q[0] <= p[0] and q[1] <= p[1]


def _front(points: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    kept = [p for p in points if not any(_dominates(q, p) for q in points)]
    return sorted(kept, key=lambda p: p[1])


def fronts_figure(table: Sequence[Mapping[str, Any]]) -> Figure | None:
    """NRMSE against mean |du/dt| per task (rows) and setting (columns), violating steps as colour; the fronts drawn.

    Parameters
    ----------
    table : sequence of mapping
        :func:`fronts_table`.

    Returns
    -------
    Figure or None
    """
    tasks = list(dict.fromkeys((p["env"], p["task"]) for p in table))
    if not tasks:
        return None
    figure = Figure(figsize=(12, 3.8 * len(tasks)), layout="constrained")
    axes = np.atleast_2d(figure.subplots(len(tasks), len(SETTINGS)))
    top = max(1.0, max(p["violating_pct"] for p in table))
    drawn = None
    for i, (env_id, task) in enumerate(tasks):
        for j, setting in enumerate(SETTINGS):
            ax = axes[i, j]
            here = [p for p in table if (p["env"], p["task"], p["setting"]) == (env_id, task, setting)]
            for method in dict.fromkeys(p["method"] for p in here if p["rate_weight"] != ""):
                swept = sorted((p for p in here if p["method"] == method), key=lambda p: p["rate_weight"])
                style = {"mpc-matched": "-o", ORACLE: "k--x"}.get(method, "-s")
                what = "trained at each move weight" if is_learned(method) else "move weight swept"
                ax.plot([p["input_rate_mean"] for p in swept], [p["nrmse_mean"] for p in swept], style, markersize=4,
                        linewidth=1, label=f"{method} ({what})")  # fmt: skip
            points = [p for p in here if p["rate_weight"] == ""]
            if points:
                drawn = ax.scatter([p["input_rate_mean"] for p in points], [p["nrmse_mean"] for p in points],
                                   c=[p["violating_pct"] for p in points], cmap="viridis", vmin=0, vmax=top, s=36, zorder=3)  # fmt: skip
                for p in points:
                    ax.annotate(
                        p["method"],
                        (p["input_rate_mean"], p["nrmse_mean"]),
                        fontsize=7,
                        xytext=(3, 3),
                        textcoords="offset points",
                    )
            controllers = [(p["nrmse_mean"], p["input_rate_mean"]) for p in here if p["method"] != ORACLE]
            best = _front(controllers)
            ax.plot(
                [b[1] for b in best], [b[0] for b in best], color="tab:red", linewidth=0.8, alpha=0.6, label="controllers' front"
            )
            ax.set(xscale="log", yscale="log", title=f"{_task_title(env_id, task)}, setting {setting!r}")
            ax.set(xlabel="mean |du/dt| [input unit/s]", ylabel="NRMSE %")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
    if drawn is not None:
        figure.colorbar(
            drawn, ax=axes[:, -1].tolist(), label="steps violating a bound % (worst constraint)", shrink=0.5, aspect=40
        )
    figure.suptitle(f"Tracking against effort, means over {FRONT_EPISODES} seeds: lower left is better")
    return figure


def break_even_figure(table: Sequence[Mapping[str, Any]]) -> Figure | None:
    """IQM J and IQM NRMSE with 95 % intervals against the parameter spread, one row per env and task.

    Parameters
    ----------
    table : sequence of mapping
        :func:`break_even_table`.

    Returns
    -------
    Figure or None
    """
    tasks = list(dict.fromkeys((r["env"], r["task"]) for r in table))
    if not tasks:
        return None
    figure = Figure(figsize=(11, 3.4 * len(tasks)))
    axes = np.atleast_2d(figure.subplots(len(tasks), 2))
    colours = {m: f"C{i % 10}" for i, m in enumerate(dict.fromkeys(r["method"] for r in table))}
    for i, (env_id, task) in enumerate(tasks):
        here = [r for r in table if (r["env"], r["task"]) == (env_id, task)]
        for method in dict.fromkeys(r["method"] for r in here):
            line = sorted((r for r in here if r["method"] == method), key=lambda r: r["spread"])
            spread = [100 * r["spread"] for r in line]
            for ax, key in zip(axes[i], ("J", "nrmse")):
                (drawn,) = ax.plot(
                    spread, [r[f"{key}_iqm"] for r in line], "-o", markersize=3, label=method, color=colours[method]
                )
                ax.fill_between(
                    spread, [r[f"{key}_low"] for r in line], [r[f"{key}_high"] for r in line], color=drawn.get_color(), alpha=0.15
                )
        for ax, name in zip(axes[i], ("IQM episode cost J", "IQM NRMSE %")):
            ax.set(yscale="log", xlabel="parameter spread %", ylabel=name, title=_task_title(env_id, task))
            ax.grid(True, which="both", alpha=0.3)
        axes[i, 1].legend(fontsize=7, loc="upper left")
    figure.suptitle("The break-even: cost against the plant's parameter error (unknown to the controllers), 95 % intervals")
    figure.tight_layout()
    return figure


# ---------------------------------------------------------------------------------------------------- report
@dataclass(frozen=True)
class Block:
    """One block of the report: a heading, a paragraph, a list, a table or a figure; written as Markdown and as HTML.

    Parameters
    ----------
    kind : {"h1", "h2", "h3", "p", "list", "table", "figure"}
    text : str
        The heading's or paragraph's text, or a figure's caption.
    items : sequence
        A list's items, or a table's rows (the first is the header).
    path : str
        A figure's file, relative to the report.
    """

    kind: str
    text: str = ""
    items: Sequence[Any] = field(default_factory=tuple)
    path: str = ""


def number(value: float) -> str:
    """How the report writes a number: four significant digits, ``-`` for none.

    Parameters
    ----------
    value : float or None

    Returns
    -------
    str
    """
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.4g}"


def _ci(value: float, low: float, high: float) -> str:
    return number(value) if not math.isfinite(low) else f"{number(value)} [{number(low)}, {number(high)}]"


HEADLINE_COLUMNS = (
    "task",
    "setting",
    "method",
    "runs",
    "IQM J [95 % CI]",
    "IQM gap",
    "IQM NRMSE %",
    "mean |du/dt|",
    "violating steps",
    "P(beats MPC)",
)
"""The headline table's columns in the report."""


def headline_cells(entry: Mapping[str, Any]) -> list[str]:
    """A headline entry as the report's table row (:data:`HEADLINE_COLUMNS`).

    Parameters
    ----------
    entry : mapping
        A row of :func:`headline_table`.

    Returns
    -------
    list of str
    """
    return [
        entry["task"],
        f"{entry['setting']} (P={entry['preview_steps']})",
        entry["method"],
        str(entry["runs"]),
        _ci(entry["J_iqm"], entry["J_low"], entry["J_high"]),
        number(entry["gap_iqm"]) + ("" if entry["gap_runs"] in (0, entry["runs"]) else f" ({entry['gap_runs']} runs)"),
        number(entry["nrmse_iqm"]),
        number(entry["input_rate_mean"]),
        number(entry["violating_steps_mean"]),
        number(entry["p_beats_mpc"]),
    ]


def claims(headline: Sequence[Mapping[str, Any]], fronts: Sequence[Mapping[str, Any]]) -> list[str]:
    """The report's findings, each a sentence computed from the run's tables.

    Parameters
    ----------
    headline, fronts : sequence of mapping
        :func:`headline_table`, :func:`fronts_table`.

    Returns
    -------
    list of str
    """
    out = []
    for env_id, task in dict.fromkeys((e["env"], e["task"]) for e in headline):
        cell = {(e["setting"], e["spec"]): e for e in headline if (e["env"], e["task"]) == (env_id, task)}
        parts = []
        for setting in SETTINGS:
            ranked = sorted((e for (s, m), e in cell.items() if s == setting and m != ORACLE), key=lambda e: e["J_iqm"])
            if not ranked:
                continue
            best = ranked[0]
            gap = "" if not math.isfinite(best["gap_iqm"]) else f", IQM gap {number(best['gap_iqm'])}"
            parts.append(f"in setting {setting!r} the lowest IQM J is {best['method']}'s ({number(best['J_iqm'])}{gap})")
        none, delay = (cell.get((s, REFERENCE_METHOD)) for s in SETTINGS)
        if none is not None and delay is not None:
            ratio = none["J_iqm"] / delay["J_iqm"] if delay["J_iqm"] > 0 else math.nan
            parts.append(f"the delay's preview divides MPC's IQM J by {number(ratio)}")
        if parts:
            out.append(f"{_task_title(env_id, task)}: " + "; ".join(parts) + ".")
    for env_id, task in dict.fromkeys((e["env"], e["task"]) for e in headline):
        beaten = [e for e in headline if (e["env"], e["task"]) == (env_id, task) and e["below_oracle"] > 0]
        if beaten:
            listed = ", ".join(f"{e['method']} ({e['setting']}) on {e['below_oracle']} of {e['gap_runs']}" for e in beaten)
            out.append(
                f"{_task_title(env_id, task)}: the oracle is a local optimum here, and a controller's J lies below it: {listed} episodes."
            )
    for point in fronts:
        if (
            point["method"] == ORACLE
            and point["rate_weight"] == 0.01
            and point["violating_pct"] > 0
            and point["setting"] == "none"
        ):
            out.append(
                f"{_task_title(point['env'], point['task'])}: at the reward's own move weight the oracle violates a bound on "
                f"{number(point['violating_pct'])} % of steps: the reward prices violations, it does not forbid them."
            )
    out += front_claims(fronts)
    return out


def _xy(point: Mapping[str, Any]) -> tuple[float, float]:
    return point["input_rate_mean"], point["nrmse_mean"]


def front_claims(fronts: Sequence[Mapping[str, Any]]) -> list[str]:
    """Where each learned method trained at a move weight lies: on the controllers' front, or dominated, and by whom.

    Parameters
    ----------
    fronts : sequence of mapping
        :func:`fronts_table`.

    Returns
    -------
    list of str
        One sentence per task, setting and learned swept method.
    """
    out = []
    for env_id, task, setting in dict.fromkeys((p["env"], p["task"], p["setting"]) for p in fronts):
        here = [p for p in fronts if (p["env"], p["task"], p["setting"]) == (env_id, task, setting) and p["method"] != ORACLE]
        for method in dict.fromkeys(p["method"] for p in here if p["rate_weight"] != "" and is_learned(p["method"])):
            placed = []
            for point in sorted((p for p in here if p["method"] == method), key=lambda p: p["rate_weight"]):
                where = f"at weight {number(point['rate_weight'])}: {number(point['nrmse_mean'])} % at {number(point['input_rate_mean'])}/s"
                better = sorted((q for q in here if _dominates(_xy(q), _xy(point))), key=lambda q: q["nrmse_mean"])
                if better:
                    weight = "" if better[0]["rate_weight"] == "" else f" at {number(better[0]['rate_weight'])}"
                    placed.append(f"{where}, dominated by {better[0]['method']}{weight}")
                else:
                    placed.append(f"{where}, on the controllers' front")
            out.append(f"{_task_title(env_id, task)}, setting {setting!r}, the fronts: {method} " + "; ".join(placed) + ".")
    return out


def break_even_cells(break_even: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    """The break-even's table: per env, task and learned method, where its J interval falls below each MPC's.

    Parameters
    ----------
    break_even : sequence of mapping
        :func:`break_even_table`.

    Returns
    -------
    list of list of str
        A header and one row per env, task and learned method: the least spread (%) where the learned method's J
        interval lies wholly below the model-based one's, or "none up to 40 %".
    """
    learned = {r["method"] for r in break_even if is_learned(r["spec"])}
    against = [m for m in dict.fromkeys(r["method"] for r in break_even) if m not in learned]
    rows = [["env", "task", "learned method", *(f"below {m} from" for m in against)]]
    for env_id, task in dict.fromkeys((r["env"], r["task"]) for r in break_even):
        present = list(dict.fromkeys(r["method"] for r in break_even if (r["env"], r["task"]) == (env_id, task)))
        for agent in (m for m in present if m in learned):
            cells = []
            for model_based in against:
                if model_based not in present:
                    cells.append("-")
                    continue
                level = crossing(break_even, env_id, task, agent, model_based)
                cells.append(f"none up to {number(100 * max(SPREADS))} %" if level is None else f"{number(100 * level)} %")
            rows.append([env_id, task, agent, *cells])
    return rows


def is_learned(spec: str) -> bool:
    """Whether a spec is a learned policy: a trained agent (``sb3:``), maybe behind the safety filter.

    Parameters
    ----------
    spec : str

    Returns
    -------
    bool
    """
    return spec.removeprefix("filtered:").startswith("sb3:")


def summary_cells(headline: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    """The headline in one small table (the README's): per task and setting, MPC, the matched MPC, the best RL, the oracle.

    Parameters
    ----------
    headline : sequence of mapping
        :func:`headline_table`.

    Returns
    -------
    list of list of str
        A header and one row per env, task and setting: IQM J (IQM optimality gap) of each, and P(best RL beats MPC).
    """
    rows = [["env, task", "setting", "MPC", "reward-matched MPC", "best RL", "P(RL beats MPC)", "oracle"]]

    def shown(entry: Mapping[str, Any] | None, named: bool = False) -> str:
        if entry is None:
            return "-"
        gap = f" ({number(entry['gap_iqm'])})" if math.isfinite(entry["gap_iqm"]) else ""
        return (f"{entry['method']}: " if named else "") + number(entry["J_iqm"]) + gap

    for env_id, task, setting in dict.fromkeys((e["env"], e["task"], e["setting"]) for e in headline):
        cell = {e["spec"]: e for e in headline if (e["env"], e["task"], e["setting"]) == (env_id, task, setting)}
        learned = sorted((e for m, e in cell.items() if is_learned(m)), key=lambda e: e["J_iqm"])
        best = learned[0] if learned else None
        rows.append(
            [
                _task_title(env_id, task),
                f"{setting} (P={next(iter(cell.values()))['preview_steps']})",
                shown(cell.get(REFERENCE_METHOD)),
                shown(cell.get("mpc-matched")),
                shown(best, named=True),
                "-" if best is None else number(best["p_beats_mpc"]),
                "-"
                if ORACLE not in cell
                else number(cell[ORACLE]["J_iqm"])
                + ("" if cell[ORACLE]["runs"] == cell[REFERENCE_METHOD]["runs"] else f" ({cell[ORACLE]['runs']} seeds)"),
            ]
        )
    return rows


def report_blocks(
    headline: Sequence[Mapping[str, Any]],
    fronts: Sequence[Mapping[str, Any]],
    break_even: Sequence[Mapping[str, Any]],
    figures: Sequence[tuple[str, str]],
    command: str,
    notes: Sequence[str] = (),
) -> list[Block]:
    """The report as blocks (:func:`markdown_text`, :func:`html_text`).

    Parameters
    ----------
    headline, fronts, break_even : sequence of mapping
        The run's tables.
    figures : sequence of (str, str)
        Figure files (relative to the report) with their captions.
    command : str
        The command that made the run.
    notes : sequence of str
        What the run could not include, and why.

    Returns
    -------
    list of Block
    """
    seeds = sorted({e["runs"] for e in headline if e["training_seeds"] <= 1 and e["spec"] != ORACLE})
    blocks = [
        Block("h1", f"{SUITE}: MPC against RL on the same episodes"),
        Block("p", f"Made by `{command}`. Every number below is computed from this run's CSV files."),
        Block("h2", "The suite"),
        Block(
            "list",
            items=[
                f"Envs: {', '.join(dict.fromkeys(e['env'] for e in headline))}; tasks: {', '.join(dict.fromkeys(e['task'] for e in headline))}.",
                "Tasks: 'emg' is simulated EMG through the project's chain; 'emg-file' a recorded surface EMG of the "
                "biceps brachii (PLUX's 127 s sample of cyclic elbow flexion, 1 kHz, MIT; pam_envs/data/README.md), "
                "each episode a segment of it through the same chain; 'stress' steps of reference and load beyond the "
                "training ranges.",
                f"Episode seeds: {SEEDS[0]}-{SEEDS[-1]} (the first {', '.join(map(str, seeds))} of them here), disjoint from "
                "every training, search, tuning and training-evaluation seed.",
                "Objective: the episode cost J = -sum(reward) of the env's own reward (squared normalized tracking error, "
                "move weight times squared normalized input change, normalized violations); lower is better.",
                f"Information settings: 'none' (the next reference sample, P=1) and 'delay' (the preview the EMG chain's "
                f"{number(1000 * DELAY_S)} ms electromechanical delay makes available: P = 1 + delay/dt); an episode of a "
                "seed is the same episode in both.",
                "Optimality gap: J / J_oracle - 1 against the full-information optimum of the same episode: on the linear "
                "envs one QP over the episode with the reward's own terms (a global optimum); on the nonlinear muscle "
                "and the elbow an NLP on the env's own RK4 step (IPOPT from the best of the MPCs' episodes: a local "
                "optimum, on the "
                f"first {NONLINEAR_ORACLE_EPISODES} seeds, in setting 'delay', whose episodes are those of 'none').",
                "Statistics (Agarwal et al., NeurIPS 2021, rliable's definitions): IQM with stratified bootstrap 95 % "
                "intervals over episodes (x training seeds for learned policies); P(beats MPC) = P(J_method < J_MPC) "
                "over pairs of runs.",
            ],
        ),
        Block("h2", "Findings"),
        Block("list", items=claims(headline, fronts)),
        Block("h2", "Headline table"),
    ]
    for env_id in dict.fromkeys(e["env"] for e in headline):
        blocks.append(Block("h3", env_id))
        blocks.append(
            Block("table", items=[list(HEADLINE_COLUMNS), *(headline_cells(e) for e in headline if e["env"] == env_id)])
        )
    for path, caption in figures:
        blocks.append(Block("h2", caption.split(":")[0]))
        blocks.append(Block("figure", caption, path=path))
        if path == "break_even.png":
            blocks.append(Block("p", "Where a learned policy's 95 % interval of IQM J lies wholly below a model-based one's:"))
            blocks.append(Block("table", items=break_even_cells(break_even)))
    if notes:
        blocks += [Block("h2", "Not in this run"), Block("list", items=list(notes))]
    return blocks


def markdown_text(blocks: Sequence[Block]) -> str:
    """The report as Markdown.

    Parameters
    ----------
    blocks : sequence of Block

    Returns
    -------
    str
    """
    parts = []
    for block in blocks:
        if block.kind in ("h1", "h2", "h3"):
            parts.append("#" * int(block.kind[1]) + " " + block.text)
        elif block.kind == "p":
            parts.append(block.text)
        elif block.kind == "list":
            parts.append("\n".join(f"- {item}" for item in block.items))
        elif block.kind == "table":
            header, *rows = block.items
            lines = ["| " + " | ".join(cell.replace("|", "\\|") for cell in header) + " |", "|" + "---|" * len(header)]
            lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
            parts.append("\n".join(lines))
        elif block.kind == "figure":
            parts.append(f"![{block.text}]({block.path})\n\n{block.text}")
    return "\n\n".join(parts) + "\n"


def _inline(text: str) -> str:
    """Escape for HTML, with the Markdown's `code` spans as <code>."""
    pieces = html.escape(text).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(pieces))


def html_text(blocks: Sequence[Block], folder: Path) -> str:
    """The report as one self-contained HTML page: the figures embedded as data URIs.

    Parameters
    ----------
    blocks : sequence of Block
    folder : Path
        Where the figures' files are.

    Returns
    -------
    str
    """
    body = []
    for block in blocks:
        if block.kind in ("h1", "h2", "h3"):
            body.append(f"<{block.kind}>{_inline(block.text)}</{block.kind}>")
        elif block.kind == "p":
            body.append(f"<p>{_inline(block.text)}</p>")
        elif block.kind == "list":
            body.append("<ul>" + "".join(f"<li>{_inline(i)}</li>" for i in block.items) + "</ul>")
        elif block.kind == "table":
            header, *rows = block.items
            head = "".join(f"<th>{_inline(h)}</th>" for h in header)
            cells = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row) + "</tr>" for row in rows)
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{cells}</tbody></table>")
        elif block.kind == "figure":
            data = base64.b64encode((folder / block.path).read_bytes()).decode("ascii")
            body.append(f'<figure><img alt="{html.escape(block.text)}" src="data:image/png;base64,{data}">'
                        f"<figcaption>{_inline(block.text)}</figcaption></figure>")  # fmt: skip
    style = (
        "body{font-family:system-ui,sans-serif;max-width:72rem;margin:2rem auto;padding:0 1rem;line-height:1.45}"
        "table{border-collapse:collapse;font-size:.85rem;margin:1rem 0}td,th{border:1px solid #ccc;padding:.2rem .5rem}"
        "th{background:#f3f3f3}img{max-width:100%}code{background:#f3f3f3;padding:0 .2rem}"
    )
    title = html.escape(blocks[0].text if blocks else SUITE)
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{title}</title><style>{style}</style></head>\n<body>\n'
        + "\n".join(body)
        + "\n</body></html>\n"
    )
