"""The evaluator as a library: run episodes of any policy, score them, sweep controllers, write and draw results.

``episode`` (:func:`rollout`, :func:`rollout_batch`, :class:`Episode`), ``metrics`` (:func:`score`,
:func:`summarize`, ...) and ``scenarios`` are imported here; ``sweep``,
``results``, ``plots`` and ``report`` are submodules to import by name (they
bring in process pools, files and matplotlib). Nothing here imports the
controllers: sweeps and the report take a policy factory ``make_policy(spec, env)``.
"""

from pam_envs.evaluation.episode import Episode, rollout, rollout_batch
from pam_envs.evaluation.metrics import (
    SOLVER_ACCURACY,
    VIOLATION_TOLERANCE,
    hold_errors,
    score,
    step_of,
    step_response,
    summarize,
    violation_tolerances,
    worst_violation,
)
from pam_envs.evaluation.scenarios import DEFAULT_SCENARIOS, SCENARIOS, Scenario, scenario

__all__ = [
    "DEFAULT_SCENARIOS",
    "SCENARIOS",
    "SOLVER_ACCURACY",
    "VIOLATION_TOLERANCE",
    "Episode",
    "Scenario",
    "hold_errors",
    "rollout",
    "rollout_batch",
    "scenario",
    "score",
    "step_of",
    "step_response",
    "summarize",
    "violation_tolerances",
    "worst_violation",
]
