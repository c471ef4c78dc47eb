"""Controllers by name: :func:`make_policy` (the evaluator's policy factory), the defaults, display names.

A spec is a name of :data:`CONTROLLERS`, ``"sb3:PATH"`` (a ``model.zip``
written by ``train.py``, or any SB3 zip), or a user's policy class,
``"module:Class"`` or ``"path/file.py:Class"`` (:func:`user_policy`). ``-of`` means offset-free (a
Kalman estimate of the state and of a constant disturbance, on the preset's
disturbance model; ``"mpc-of:output"`` names another of
``controllers.estimation.DISTURBANCE_MODELS``). ``"filtered:<spec>"`` puts
any of them behind the predictive safety filter
(:class:`~controllers.safety.SafetyFilter`, offset-free on the preset's
disturbance model, on the env's nominal linear model; on a nonlinear env,
:class:`~controllers.safety.NonlinearSafetyFilter`, corrected by the env's own simulator), and
``"c:<spec>"`` runs it as exported, compiled C. The grammar and its one
parser are :class:`~controllers.specs.ControllerSpec`. Agents and fitted
models live beside the code, under a root folder: ``agents/<env>/*/`` and
``models/<env>/koopman.npz``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from controllers.agents import koopman_model_path, seed_members, shipped_agents
from controllers.specs import (
    CONTROLLER_NAMES,
    FILTERED,
    ControllerSpec,
    has_muscle_model,
    has_nonlinear_model,
    n_inputs,
    user_policy,
)

if TYPE_CHECKING:
    from stable_baselines3.common.type_aliases import PolicyPredictor

__all__ = [
    "CONTROLLERS",
    "DEFAULT_CONTROLLERS",
    "FILTERED",
    "NONLINEAR_CONTROLLERS",
    "ControllerSpec",
    "controllers_for",
    "display_name",
    "has_nonlinear_model",
    "make_policy",
    "user_policy",
]

CONTROLLERS = CONTROLLER_NAMES
"""Controller names. ``adaptive-mpc`` and ``scheduled-mpc`` need an env with a nonlinear model
(``PAMNonlinear-v0``); ``koopman-mpc`` the env's model from fit_koopman.py in ``models/<env>/koopman.npz``."""
DEFAULT_CONTROLLERS = ("lqr", "mpc", "pid")
"""What ``evaluate.py`` runs by default, with the shipped agents and, on an env with a nonlinear model, :data:`NONLINEAR_CONTROLLERS`."""
NONLINEAR_CONTROLLERS = ("adaptive-mpc", "scheduled-mpc", "koopman-mpc")
"""The MPCs built for a nonlinear model (each also as ``-of``, offset-free)."""


def display_name(spec: str) -> str:
    """A controller spec's short name for tables and legends (:attr:`ControllerSpec.label`).

    Parameters
    ----------
    spec : str

    Returns
    -------
    str
        The spec itself, or for an agent ``sb3:<run folder>`` (``sb3:agents/PAM-v0/sac/model.zip`` -> ``sb3:sac``;
        a seed of a ``seeds`` folder ``sb3:runs/sac/seed-1`` -> ``sb3:sac/seed-1``), behind ``filtered:`` when
        filtered; a text that is no spec, as given.
    """
    try:
        return ControllerSpec.parse(spec).label
    except ValueError:  # a name read back from an old results file: shown as it was written
        return spec


def controllers_for(
    env_id: str, requested: Sequence[str], *, preview: int = 1, agents: bool = True, root: str | Path = "."
) -> list[str]:
    """The checked controller specs to run on an env.

    No request means :data:`DEFAULT_CONTROLLERS`, and
    :data:`NONLINEAR_CONTROLLERS` on an env with a nonlinear model (those
    that model it: on the elbow, adaptive MPC); the shipped agents are added
    unless ``agents`` is False.

    Parameters
    ----------
    env_id : str
        A registered env id.
    requested : sequence of str
        Specs asked for (none: the defaults).
    preview : int
        The reference preview every controller will see (an agent must have been trained with it).
    agents : bool
        Add :func:`~controllers.agents.shipped_agents`.
    root : str or Path
        The folder holding ``agents/`` and ``models/``.

    Returns
    -------
    list of str
        Without duplicates, in order.

    Raises
    ------
    ValueError
        For an unknown name, a controller the env cannot run, a missing model
        or agent file, an agent file that does not load, or an agent trained
        on another env or preview; the message says how to fix it.
    """
    env = gym.make(env_id)
    nonlinear = has_nonlinear_model(env)
    # Only the default request (none given) grows: an explicit list is run as given. On the elbow (a nonlinear
    # model of two muscles, two valves) the defaults leave out PID, what models one muscle, and Koopman MPC without
    # its model file.
    runs = {
        "adaptive-mpc": True,
        "scheduled-mpc": has_muscle_model(env),
        "koopman-mpc": has_muscle_model(env) or koopman_model_path(env_id, root).is_file(),
    }
    defaults = [c for c in DEFAULT_CONTROLLERS if c != "pid" or n_inputs(env) == 1]
    specs = list(requested) or [*defaults, *(c for c in NONLINEAR_CONTROLLERS if nonlinear and runs[c])]
    if agents:
        specs += shipped_agents(env_id, root)
    # A train.py seeds folder is its seeds' agents, scored one by one and summarized over the seeds.
    specs = [member for spec in specs for member in seed_members(spec)]
    for spec in specs:
        ControllerSpec.parse(spec).check(env_id, preview=preview, root=root)
    return list(dict.fromkeys(specs))


def make_policy(spec: str, env: gym.Env[Any, Any], *, root: str | Path = ".") -> PolicyPredictor:
    """A policy with SB3's ``predict`` for a controller spec, built from the env's nominal model.

    Parameters
    ----------
    spec : str
        A name of :data:`CONTROLLERS` (an offset-free one optionally with a
        disturbance model: ``"mpc-of:output"``), ``"sb3:PATH"``, a user's
        ``module:Class``, any of them behind ``"filtered:"`` or ``"c:"``.
    env : gymnasium.Env
        The env it will control.
    root : str or Path
        The folder holding ``models/`` (for ``koopman-mpc``).

    Returns
    -------
    PolicyPredictor

    Raises
    ------
    ValueError
        For an unknown spec, or an agent file that cannot be read as an SB3 model.
    FileNotFoundError
        For a missing agent or model file.
    """
    return ControllerSpec.parse(spec).build(env, root=root)
