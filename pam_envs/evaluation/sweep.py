"""Paired sweeps: every controller on the same episodes, and the mismatch grid; rows and episodes, no drawing.

A sweep takes a policy factory ``make_policy(spec, env) -> policy`` (the
scripts pass ``controllers.make_policy``), so this package never imports the
controllers. Jobs run in this process or in a local process pool; either way
they yield rows as they finish, so a caller can log each one at once.
"""

from __future__ import annotations

import functools
import sys
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from pam_envs.evaluation.backends import execute
from pam_envs.evaluation.episode import Episode, rollout, rollout_batch
from pam_envs.evaluation.metrics import score, step_of, worst_violation
from pam_envs.evaluation.scenarios import Recording
from pam_envs.evaluation.scenarios import scenario as lookup_scenario
from pam_envs.references import Step

if TYPE_CHECKING:
    from stable_baselines3.common.type_aliases import PolicyPredictor

__all__ = [
    "MISMATCH_AXES",
    "MISMATCH_LEVELS",
    "Job",
    "PolicyFactory",
    "batch_jobs",
    "env_options",
    "job_key",
    "mismatch_jobs",
    "mismatch_options",
    "paired_jobs",
    "run_batch",
    "run_episode",
    "run_episodes",
    "sweep_cells",
]

MISMATCH_LEVELS = (-0.3, -0.15, 0.0, 0.15, 0.3)
"""Relative perturbations of the mismatch sweep."""
MISMATCH_AXES = {
    "DCMotor-v0": ("inertia", "resistance", "inductance", "load"),
    "PAM-v0": ("mass", "stiffness", "time_constant", "load"),
    "PAMNonlinear-v0": ("mass", "spring", "time_constant", "load"),
}
"""Parameters the mismatch sweep perturbs per env; ``load`` is a load-disturbance step of that fraction of the disturbance range."""


class PolicyFactory(Protocol):
    """``make_policy(spec, env)``: a policy with SB3's ``predict`` for a controller spec on an env."""

    def __call__(self, spec: str, env: gym.Env) -> PolicyPredictor:
        """Build the policy ``spec`` names for ``env``."""


@dataclass(frozen=True)
class Job:
    """One paired episode to run.

    Parameters
    ----------
    env_id, scenario, controller : str
        What to run: an env id, a scenario name and a controller spec.
    seed : int
        The episode seed (the same for every controller: paired).
    options : mapping
        Keyword arguments of ``gym.make`` besides the reference.
    keep_trace : bool
        Return the recorded :class:`Episode` too (for plots).
    extra : mapping
        Columns added to the row (e.g. the mismatch cell).
    recording : Recording, optional
        The EMG recording of a recorded scenario (``"emg-file"``; the shipped sample if None).
    """

    env_id: str
    scenario: str
    controller: str
    seed: int
    options: Mapping[str, Any] = field(default_factory=dict)
    keep_trace: bool = False
    extra: Mapping[str, Any] = field(default_factory=dict)
    recording: Recording | None = None


def job_key(job: Job) -> tuple[Any, ...]:
    """What names a job's episode: env, scenario, controller, seed and its mismatch cell.

    Parameters
    ----------
    job : Job

    Returns
    -------
    tuple
    """
    return (job.env_id, job.scenario, job.controller, job.seed, *job.extra.values())


def env_options(
    env_id: str,
    *,
    preview: int = 1,
    mismatch: float = 0.0,
    noise: float = 0.0,
    disturbance: str | float | None = None,
    duration: float | None = None,
) -> dict[str, Any]:
    """Keyword arguments of ``gym.make`` that every controller of a sweep shares.

    Parameters
    ----------
    env_id : str
    preview : int
        Reference preview P (the same for every controller: information parity).
    mismatch : float
        ``parameter_spread`` of the simulated plant.
    noise : float
        Measurement noise std as a fraction of each bounded state's bound span.
    disturbance : str or float, optional
        A signal name (``"step"``, ``"random"``, ...), a number string, or a constant load.
    duration : float, optional
        Episode length [s]; the env's default if None.

    Returns
    -------
    dict
    """
    options: dict[str, Any] = {"reference_preview": preview, "parameter_spread": mismatch}
    if duration is not None:
        options["duration"] = duration
    if disturbance is not None:
        try:
            options["disturbance"] = float(disturbance)
        except ValueError:
            options["disturbance"] = disturbance
    if noise > 0:
        limits = gym.make(env_id).unwrapped.limits  # type: ignore[attr-defined]
        span = limits.state_upper - limits.state_lower
        options["measurement_noise"] = {n: noise * s for n, s in zip(limits.state_names, span) if np.isfinite(s)}
    return options


def paired_jobs(
    plan: Mapping[str, Sequence[str]],
    scenarios: Sequence[str],
    seeds: Sequence[int],
    options: Mapping[str, Mapping[str, Any]],
    trace_seed: int | None = None,
    recording: Recording | None = None,
) -> list[Job]:
    """Every env x scenario x controller x seed, in that order.

    Parameters
    ----------
    plan : mapping of str to sequence of str
        Env id -> controller specs.
    scenarios : sequence of str
    seeds : sequence of int
    options : mapping of str to mapping
        Env id -> its ``gym.make`` options.
    trace_seed : int, optional
        Keep the recorded episodes of this seed (for plots).
    recording : Recording, optional
        The EMG recording of the ``"emg-file"`` scenario.

    Returns
    -------
    list of Job
    """
    return [
        Job(env_id, name, controller, seed, options[env_id], keep_trace=seed == trace_seed, recording=recording)
        for env_id, controllers in plan.items()
        for name in scenarios
        for controller in controllers
        for seed in seeds
    ]


def mismatch_options(env_id: str, axis: str, level: float, base: Mapping[str, Any]) -> dict[str, Any]:
    """The env options of one mismatch cell: the simulated plant's ``axis`` scaled by ``1 + level``, or a load step.

    Parameters
    ----------
    env_id : str
    axis : str
        A physical parameter of the env's params, or ``"load"``.
    level : float
        Relative perturbation (for ``"load"``: the step's fraction of the disturbance range, at a quarter of the episode).
    base : mapping
        The options every cell shares.

    Returns
    -------
    dict
    """
    options = dict(base)
    params = gym.make(env_id).unwrapped.params  # type: ignore[attr-defined]
    if axis == "load":
        high = params.disturbance_range[1]
        # The load steps in after a quarter of the episode, once every controller has settled on the reference.
        options["disturbance"] = Step(level=level * high, time=0.25 * params.duration, initial=0.0)
    else:
        options["simulated_params"] = replace(params, **{axis: getattr(params, axis) * (1 + level)})
    return options


def mismatch_jobs(
    plan: Mapping[str, Sequence[str]],
    scenarios: Sequence[str],
    seeds: Sequence[int],
    options: Mapping[str, Mapping[str, Any]],
    recording: Recording | None = None,
) -> list[Job]:
    """Every env x axis x level x scenario x controller x seed of the mismatch grid.

    Parameters
    ----------
    plan : mapping of str to sequence of str
        Env id -> controller specs (designed on the nominal model).
    scenarios : sequence of str
    seeds : sequence of int
    options : mapping of str to mapping
        Env id -> the options every cell of it shares.
    recording : Recording, optional
        The EMG recording of the ``"emg-file"`` scenario.

    Returns
    -------
    list of Job
        Each with ``extra = {"axis": ..., "level": ...}``.
    """
    jobs = []
    for env_id, controllers in plan.items():
        for axis in MISMATCH_AXES[env_id]:
            for level in MISMATCH_LEVELS:
                cell = mismatch_options(env_id, axis, level, options[env_id])
                for name in scenarios:
                    for controller in controllers:
                        for seed in seeds:
                            jobs.append(
                                Job(
                                    env_id,
                                    name,
                                    controller,
                                    seed,
                                    cell,
                                    extra={"axis": axis, "level": level},
                                    recording=recording,
                                )
                            )
    return jobs


def run_episode(job: Job, make_policy: PolicyFactory) -> tuple[dict[str, Any], Episode | None]:
    """Run one job.

    Parameters
    ----------
    job : Job
    make_policy : PolicyFactory

    Returns
    -------
    row : dict
        ``env, scenario, controller, seed``, the settings (``preview`` and ``extra``), then :func:`~pam_envs.evaluation.metrics.score`'s metrics.
    episode : Episode or None
        The recording, if ``job.keep_trace``.
    """
    chosen = lookup_scenario(job.scenario)
    # A fresh env and policy per episode: nothing carries over between jobs, so workers need no shared state.
    env = chosen.make_env(job.env_id, recording=job.recording, **job.options)
    policy = make_policy(job.controller, env)
    episode = rollout(env, policy, job.seed, metadata=_metadata(job))
    return _result(job, episode, env.unwrapped.reference_preview)  # type: ignore[attr-defined]


def batch_jobs(jobs: Sequence[Job], size: int) -> list[list[Job]]:
    """The jobs in runs of at most ``size`` consecutive ones that differ only in their seed (and trace): :func:`run_batch`'s.

    Jobs share a cell when they share env, scenario, controller, extra
    columns, recording and the very same ``options`` object (as
    :func:`paired_jobs` and :func:`mismatch_jobs` make them).

    Parameters
    ----------
    jobs : sequence of Job
    size : int
        Largest batch (1: every job alone).

    Returns
    -------
    list of list of Job
        In the jobs' order.

    Raises
    ------
    ValueError
        For ``size < 1``.
    """
    if size < 1:
        raise ValueError(f"batch size must be >= 1, got {size}")
    batches: list[list[Job]] = []
    for job in jobs:
        last = batches[-1][-1] if batches else None
        same = (
            last is not None
            and len(batches[-1]) < size
            and (job.env_id, job.scenario, job.controller, job.recording)
            == (last.env_id, last.scenario, last.controller, last.recording)
            and job.options is last.options
            and dict(job.extra) == dict(last.extra)
        )
        if same:
            batches[-1].append(job)
        else:
            batches.append([job])
    return batches


def run_batch(jobs: Sequence[Job], make_policy: PolicyFactory) -> list[tuple[dict[str, Any], Episode | None]]:
    """Run jobs of one cell (:func:`batch_jobs`) at once on the native batched env: rows equal to :func:`run_episode`'s.

    One policy predicts for every seed at once when its batched ``predict``
    is exact (``policy.batch_exact``: the controllers here); any other policy
    (SB3 agents, whose batched forward changes the last float32 bits, and
    your own) gets one instance per seed, each predicting its row alone. The
    envs step together either way (sub-env ``i`` equals the single env seeded
    ``seeds[i]`` bit for bit), so every row but its ``predict_*`` times is
    :func:`run_episode`'s. A batched policy's ``predict_*`` times are the
    batch's wall time over N per step: the cost per observation, not one
    call's latency. An env whose episodes may end apart
    (``terminate_on_violation``) runs its jobs one by one.

    Parameters
    ----------
    jobs : sequence of Job
        Of one cell (as :func:`batch_jobs` groups them).
    make_policy : PolicyFactory

    Returns
    -------
    list of (row, episode or None)
        One per job, in order.
    """
    if len(jobs) == 1:
        return [run_episode(jobs[0], make_policy)]
    first = jobs[0]
    chosen = lookup_scenario(first.scenario)
    env = chosen.make_env(first.env_id, recording=first.recording, **first.options)
    if env.unwrapped.terminate_on_violation:  # type: ignore[attr-defined]
        return [run_episode(job, make_policy) for job in jobs]
    policy = make_policy(first.controller, env)
    policies: PolicyPredictor | list[PolicyPredictor] = policy
    if not getattr(policy, "batch_exact", False):
        # One instance per further seed, each made on its own env as run_episode makes it (a cell shares env and options).
        others = [
            make_policy(first.controller, chosen.make_env(first.env_id, recording=first.recording, **first.options))
            for _ in jobs[1:]
        ]
        policies = [policy, *others]
    vector = chosen.make_vec_env(first.env_id, len(jobs), recording=first.recording, **first.options)
    episodes = rollout_batch(vector, policies, [job.seed for job in jobs], metadata=[_metadata(job) for job in jobs])
    preview = env.unwrapped.reference_preview  # type: ignore[attr-defined]
    return [_result(job, episode, preview) for job, episode in zip(jobs, episodes)]


def _metadata(job: Job) -> dict[str, Any]:
    return {"env": job.env_id, "scenario": job.scenario, "controller": job.controller, "seed": job.seed}


def _result(job: Job, episode: Episode, preview: int) -> tuple[dict[str, Any], Episode | None]:
    """A job's row (:func:`run_episode`) and its episode, if it keeps its trace."""
    chosen = lookup_scenario(job.scenario)
    metrics = score(episode, step=step_of(episode) if chosen.step_metrics else None, holds=chosen.hold_metrics)
    settings = {"preview": preview, **job.extra}
    return {**_metadata(job), **settings, **metrics}, (episode if job.keep_trace else None)


def run_episodes(
    jobs: Sequence[Job],
    make_policy: PolicyFactory,
    workers: int = 1,
    progress: str | None = None,
    label: Callable[[str], str] = str,
    backend: str = "local",
    address: str | None = None,
    batch: int = 1,
) -> Iterator[tuple[dict[str, Any], Episode | None]]:
    """:func:`run_episode` for every job, here, in ``workers`` processes or as Ray tasks; yields each result as it finishes.

    Parameters
    ----------
    jobs : sequence of Job
    make_policy : PolicyFactory
        Must pickle (a module-level function, or a ``functools.partial`` of one) when ``workers > 1``.
    workers : int
        Processes; 1 runs in this process.
    progress : str, optional
        Label of a progress bar on stderr; none if None.
    label : callable
        Display name of a controller spec, for the progress bar.
    backend : {"local", "ray"}
        Where the work runs (:func:`~pam_envs.evaluation.backends.execute`): ``"ray"``, one Ray task per batch of
        ``batch`` episodes (retried if its worker dies), on the cluster at ``address`` or a local one of ``workers`` CPUs.
    address : str, optional
        A running Ray cluster (``"auto"``, ``"HOST:PORT"``); None starts a local one for the sweep.
    batch : int
        Up to this many seeds of one cell run as one :func:`run_batch`; 1 runs every episode alone. The rows are
        the same either way (``predict_*`` times aside).

    Yields
    ------
    row : dict
    episode : Episode or None
    """
    bar = (
        None
        if progress is None
        else tqdm(total=len(jobs), desc=progress, unit="ep", file=sys.stderr, dynamic_ncols=True, mininterval=0.5)
    )
    # Episodes are independent and seeded by their job: any order, any worker, the same rows.
    work = functools.partial(run_batch, make_policy=make_policy)
    try:
        for results in execute(batch_jobs(jobs, batch), work, backend=backend, workers=workers, address=address):
            for result in results:
                _advance(bar, result[0], label)
                yield result
    finally:
        if bar is not None:
            bar.close()


def _advance(bar: tqdm[Any] | None, row: Mapping[str, Any], label: Callable[[str], str]) -> None:
    if bar is not None:
        bar.set_postfix_str(f"{row['env']} {row['scenario']} {label(row['controller'])} seed {row['seed']}", refresh=False)
        bar.update()


def sweep_cells(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Mean NRMSE and violating fraction per env, controller, axis and level of a mismatch sweep (over scenarios and seeds).

    Parameters
    ----------
    rows : sequence of mapping
        Rows of :func:`mismatch_jobs`' episodes.

    Returns
    -------
    list of dict
        ``env, controller, axis, level, n, nrmse_pct, violation_fraction``.
    """
    groups: dict[tuple[Any, ...], list[Mapping[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["env"], row["controller"], row["axis"], row["level"])].append(row)
    cells = []
    for (env_id, controller, axis, level), members in groups.items():
        cells.append({
            "env": env_id, "controller": controller, "axis": axis, "level": level, "n": len(members),
            "nrmse_pct": float(np.mean([m["nrmse_pct"] for m in members])),
            "violation_fraction": float(np.mean([worst_violation(m) for m in members])),
        })  # fmt: skip
    return cells
