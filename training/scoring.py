"""How training scores an agent: the project's own evaluator on fixed episodes no evaluation run uses, and MPC's and LQR's scores there."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from controllers.safety import SafetyFilter
from controllers.sb3 import SB3Policy
from pam_envs.evaluation import rollout, score, worst_violation

if TYPE_CHECKING:
    from training.config import TrainArgs

__all__ = ["EVAL_SEEDS", "ORACLE_LABEL", "TRAINING_REFERENCE", "baseline_scores", "evaluate_agent"]

EVAL_SEEDS = (10_000, 10_001, 10_002)
"""Seeds of the periodic evaluation episodes (never used by evaluate.py's defaults)."""

TRAINING_REFERENCE = "emg-fresh"
"""The reference agents train and are periodically evaluated on: simulated EMG made afresh every episode.

The envs' default (``"emg"``) draws each episode from one 300 s pool per
process, the one ``evaluate.py`` scores on; training on it would show the
agent the very segments it is scored on.
"""


def evaluate_agent(model: Any, normalizer: Any, args: TrainArgs) -> dict[str, float]:
    """The project's metrics of the current agent on :data:`EVAL_SEEDS`: mean NRMSE % and worst violating fraction.

    Parameters
    ----------
    model : stable_baselines3 BaseAlgorithm
    normalizer : VecNormalize
        Its observation statistics.
    args : TrainArgs
        The run (its env, preview and whether the filter is in the loop).

    Returns
    -------
    dict of str to float
        ``nrmse_pct``, ``violation_fraction``, ``return``.
    """
    options: dict[str, Any] = {"reference": TRAINING_REFERENCE, "reference_preview": args.preview}
    if args.rate_weight is not None:
        options["rate_weight"] = args.rate_weight
    env = gym.make(args.env, **options)
    policy: Any = SB3Policy(model, normalizer)
    if args.safety_filter:
        policy = SafetyFilter.from_env(env, policy, offset_free=True)
    scores = [score(rollout(env, policy, seed)) for seed in EVAL_SEEDS]
    violation = max((worst_violation(s) for s in scores), default=0.0)
    return {
        "nrmse_pct": float(np.mean([s["nrmse_pct"] for s in scores])),
        "violation_fraction": violation,
        "return": float(np.mean([s["return"] for s in scores])),
    }


ORACLE_LABEL = "oracle (least J)"
"""The oracle's line on the learning curves: the episode's optimum of the reward, its NRMSE where it gets there."""


def baseline_scores(env: str, preview: int = 1, oracle: bool = False) -> dict[str, dict[str, float]]:
    """MPC's, LQR's (and the oracle's) scores on the periodic evaluation's episodes (:data:`EVAL_SEEDS`), as :func:`evaluate_agent` scores an agent.

    Parameters
    ----------
    env : str
    preview : int
        The reference preview the agents see.
    oracle : bool
        Add the oracle (``controllers.mpc.oracle``: the whole episode's optimum of the reward's J, known plant,
        reference and disturbances) as :data:`ORACLE_LABEL`. It minimizes J, not NRMSE: a bound on the return,
        a reference line for the NRMSE. Left out where its solvers are missing (clarabel; casadi on the nonlinear
        muscle, where it takes about 40 s).

    Returns
    -------
    dict
        ``{"MPC": {"nrmse_pct": ..., "violation_fraction": ...}, "LQR": {...}}`` (and the oracle's).
    """
    from controllers.specs import ControllerSpec

    if oracle:
        try:
            ControllerSpec.parse("oracle").check(env, preview=preview)
        except ValueError:  # a light install: the lines without the oracle's
            oracle = False
    lines = (("MPC", "mpc"), ("LQR", "lqr"), *([(ORACLE_LABEL, "oracle")] if oracle else []))
    return {name: dict(baseline_line(env, preview, spec)) for name, spec in lines}


@functools.cache
def baseline_line(env: str, preview: int, spec: str) -> tuple[tuple[str, float], ...]:
    """One controller's line of :func:`baseline_scores`, computed once per process (the oracle's takes seconds).

    Parameters
    ----------
    env : str
    preview : int
    spec : str
        A controller name.

    Returns
    -------
    tuple of (str, float)
        ``("nrmse_pct", ...), ("violation_fraction", ...)``.
    """
    from controllers.registry import make_policy

    made = gym.make(env, reference=TRAINING_REFERENCE, reference_preview=preview)
    scores = [score(rollout(made, make_policy(spec, made), seed)) for seed in EVAL_SEEDS]
    return (
        ("nrmse_pct", float(np.mean([s["nrmse_pct"] for s in scores]))),
        ("violation_fraction", max(worst_violation(s) for s in scores)),
    )
