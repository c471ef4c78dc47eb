"""Controllers by name: :func:`make_policy` (the evaluator's policy factory), the known names, shipped agents, display names.

A spec is a name of :data:`CONTROLLERS`, ``"sb3:PATH"`` (a ``model.zip``
written by ``train.py``, or any SB3 zip), or a user's policy class,
``"module:Class"`` or ``"path/file.py:Class"`` (:func:`user_policy`). ``-of`` means offset-free (a
Kalman estimate of the state and of a constant disturbance, on the preset's
disturbance model; ``"mpc-of:output"`` names another of
``controllers.estimation.DISTURBANCE_MODELS``). ``"filtered:<spec>"`` puts
any of them behind the predictive safety filter
(:class:`~controllers.mpc.safety.SafetyFilter`, offset-free on the preset's
disturbance model, on the env's nominal linear model; on a nonlinear env,
:class:`~controllers.mpc.safety.NonlinearSafetyFilter`, corrected by the env's own simulator). Agents and
fitted models live beside the code, under a root folder: ``agents/<env>/*/``
and ``models/<env>/koopman.npz``.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import gymnasium as gym

from controllers.estimation import DISTURBANCE_MODELS
from controllers.lqr import LQRPolicy
from controllers.mpc import AdaptiveMPCPolicy, KoopmanMPCPolicy, MPCPolicy, ScheduledMPCPolicy
from controllers.mpc.safety import NonlinearSafetyFilter, SafetyFilter
from controllers.pid import PIDPolicy
from controllers.sb3 import SB3Policy, locate_agent
from pam_envs.evaluation.results import seed_group, seed_members

if TYPE_CHECKING:
    from stable_baselines3.common.type_aliases import PolicyPredictor

__all__ = [
    "CONTROLLERS",
    "DEFAULT_CONTROLLERS",
    "FILTERED",
    "NONLINEAR_CONTROLLERS",
    "controllers_for",
    "display_name",
    "has_nonlinear_model",
    "is_user_spec",
    "koopman_model_path",
    "load_agent",
    "make_policy",
    "shipped_agents",
    "user_policy",
]

CONTROLLERS = (
    "lqr",
    "mpc",
    "pid",
    "mpc-of",
    "lqr-of",
    "adaptive-mpc",
    "scheduled-mpc",
    "koopman-mpc",
    "adaptive-mpc-of",
    "scheduled-mpc-of",
    "koopman-mpc-of",
)
"""Controller names. ``adaptive-mpc`` and ``scheduled-mpc`` need an env with a nonlinear model
(``PAMNonlinear-v0``); ``koopman-mpc`` the env's model from fit_koopman.py in ``models/<env>/koopman.npz``."""
DEFAULT_CONTROLLERS = ("lqr", "mpc", "pid")
"""What ``evaluate.py`` runs by default, with the shipped agents and, on an env with a nonlinear model, :data:`NONLINEAR_CONTROLLERS`."""
NONLINEAR_CONTROLLERS = ("adaptive-mpc", "scheduled-mpc", "koopman-mpc")
"""The MPCs built for a nonlinear model (each also as ``-of``, offset-free)."""


def _split(spec: str) -> tuple[str, str | None]:
    """``"mpc-of:output"`` -> ``("mpc-of", "output")``; a spec without a model -> ``(spec, None)``."""
    if spec.startswith("sb3:"):
        return spec, None
    name, _, model = spec.partition(":")
    return name, model or None


def is_user_spec(spec: str) -> bool:
    """Whether a spec names a user's policy class, ``module:Class`` or ``path/file.py:Class``.

    Parameters
    ----------
    spec : str

    Returns
    -------
    bool
    """
    if spec.startswith(("sb3:", FILTERED, COMPILED)) or ":" not in spec:
        return False
    return spec.rpartition(":")[0] not in CONTROLLERS


def user_policy(spec: str, env: gym.Env) -> PolicyPredictor:
    """A user's policy: ``module:Class`` or ``file.py:Class``, built by ``Class.from_env(env)`` (or ``Class(env)``).

    The class is imported in every process that runs it (the evaluator's
    workers import it again), so it must live in an importable module or a file.

    Parameters
    ----------
    spec : str
        ``"my_package.policies:MyPolicy"`` or ``"path/to/policy.py:MyPolicy"``.
    env : gymnasium.Env

    Returns
    -------
    PolicyPredictor
        The instance; it must have SB3's ``predict``.

    Raises
    ------
    ValueError
        If the module or file cannot be imported, has no such class, or the class builds no object with ``predict``.
    """
    target, _, name = spec.rpartition(":")
    try:
        if target.endswith(".py"):
            path = Path(target)
            if not path.is_file():
                raise ValueError(f"{spec}: no file {path}")
            loader = importlib.util.spec_from_file_location(f"pam_envs_user_{path.stem}", path)
            if loader is None or loader.loader is None:
                raise ValueError(f"{spec}: {path} is not a Python module")
            module = importlib.util.module_from_spec(loader)
            loader.loader.exec_module(module)
        else:
            module = importlib.import_module(target)
    except ValueError:
        raise
    except Exception as error:  # the user's module failed to import: say which and why
        raise ValueError(f"{spec}: cannot import {target} ({type(error).__name__}: {error})") from None
    cls = getattr(module, name, None)
    if cls is None:
        public = sorted(n for n in vars(module) if not n.startswith("_") and isinstance(getattr(module, n), type))
        raise ValueError(f"{spec}: {target} has no {name!r}; its classes are {public}")
    policy = cls.from_env(env) if hasattr(cls, "from_env") else cls(env)
    if not callable(getattr(policy, "predict", None)):
        raise ValueError(
            f"{spec}: {name} built a {type(policy).__name__} without SB3's predict(observation, state, episode_start, deterministic)"
        )
    return policy


def koopman_model_path(env_id: str, root: str | Path = ".") -> Path:
    """Where ``koopman-mpc`` reads an env's Koopman model.

    Parameters
    ----------
    env_id : str
    root : str or Path
        The folder holding ``models/``.

    Returns
    -------
    Path
        ``root/models/<env_id>/koopman.npz`` (fit_koopman.py's output).
    """
    return Path(root) / "models" / env_id / "koopman.npz"


def shipped_agents(env_id: str, root: str | Path = ".") -> list[str]:
    """The specs of the agents shipped for an env.

    Parameters
    ----------
    env_id : str
    root : str or Path
        The folder holding ``agents/``.

    Returns
    -------
    list of str
        ``sb3:PATH`` of each ``root/agents/<env_id>/<name>/model.zip`` (train.py's output layout), paths relative to the working directory.
    """
    folder = Path(root) / "agents" / env_id
    return [f"sb3:{os.path.relpath(path)}" for path in sorted(folder.glob("*/model.zip"))]


def display_name(spec: str) -> str:
    """A controller spec's short name for tables and legends.

    Parameters
    ----------
    spec : str

    Returns
    -------
    str
        The spec itself, or for an agent ``sb3:<run folder>`` (``sb3:agents/PAM-v0/sac/model.zip`` -> ``sb3:sac``;
        a seed of a ``--seeds`` folder ``sb3:runs/sac/seed-1`` -> ``sb3:sac/seed-1``), behind ``filtered:`` when filtered.
    """
    if spec.startswith(FILTERED):
        return FILTERED + display_name(spec.removeprefix(FILTERED))
    if spec.startswith(COMPILED):
        return COMPILED + display_name(spec.removeprefix(COMPILED))
    if not spec.startswith("sb3:"):
        return spec
    group = seed_group(spec)
    if group is not None:  # one seed of a train.py --seeds folder: the folder and the seed
        return f"{display_name(group[0])}/seed-{group[1]}"
    path = Path(spec.removeprefix("sb3:"))
    return f"sb3:{path.parent.name if path.name == 'model.zip' else path.stem}"


def has_nonlinear_model(env: gym.Env) -> bool:
    """Whether an env's params can linearize a nonlinear model (what adaptive and scheduled MPC need).

    Parameters
    ----------
    env : gymnasium.Env

    Returns
    -------
    bool
    """
    return hasattr(getattr(env.unwrapped, "params", None), "linearize")


FILTERED = "filtered:"
"""The prefix that puts a controller behind the safety filter."""
COMPILED = "c:"
"""The prefix that runs a controller as exported, compiled C (:func:`~controllers.codegen.compiled_policy`)."""
COMPILABLE = ("lqr", "mpc", "lqr-of", "mpc-of")
"""What ``c:`` takes, besides ``filtered:<spec>`` on a linear env (the filter compiled, the policy in Python)."""


def _check(spec: str, env_id: str, nonlinear: bool, preview: int, root: str | Path) -> None:
    if is_user_spec(spec):
        user_policy(spec, gym.make(env_id, reference_preview=preview))  # built once here: its errors come before any episode
        return
    if spec.startswith(COMPILED):
        inner = spec.removeprefix(COMPILED)
        filtered = inner.startswith(FILTERED) and not nonlinear
        if inner not in COMPILABLE and not filtered:
            raise ValueError(
                f"{spec!r}: c: compiles one of {list(COMPILABLE)} or filtered:<spec> on a linear env (what export_c exports), not {inner!r}"
            )
        if shutil.which("cc") is None:
            raise ValueError(f"{spec!r} needs a C compiler (cc) on this machine")
        if filtered:
            _check(inner, env_id, nonlinear, preview, root)
        return
    if spec.startswith(FILTERED):
        inner = spec.removeprefix(FILTERED)
        if not inner or inner.startswith(FILTERED):
            raise ValueError(f"{spec!r}: filtered: wraps one controller spec (filtered:pid, filtered:sb3:PATH), not {inner!r}")
        _check(inner, env_id, nonlinear, preview, root)
        return
    spec, model = _split(spec)
    if model is not None and (not spec.endswith("-of") or model not in DISTURBANCE_MODELS or spec.startswith("koopman")):
        raise ValueError(
            f"unknown controller {spec}:{model}; a disturbance model follows an offset-free name (mpc-of:output), one of {list(DISTURBANCE_MODELS)}"
        )
    if spec.removesuffix("-of") in ("adaptive-mpc", "scheduled-mpc") and not nonlinear:
        raise ValueError(f"{spec} re-linearizes a nonlinear model; {env_id} has none (use PAMNonlinear-v0, or drop {spec})")
    if spec.removesuffix("-of") == "koopman-mpc" and not koopman_model_path(env_id, root).is_file():
        path = os.path.relpath(koopman_model_path(env_id, root))
        raise ValueError(
            f"koopman-mpc needs a Koopman model of {env_id} at {path}; fit one with `python fit_koopman.py --env {env_id} --output {path}`"
        )
    if spec in CONTROLLERS:
        return
    if not spec.startswith("sb3:"):
        raise ValueError(
            f"unknown controller {spec!r}; valid are {list(CONTROLLERS)} or sb3:PATH, or a policy class as module:Class or file.py:Class"
        )
    agent = Path(spec.removeprefix("sb3:"))
    try:
        _, _, _, saved = locate_agent(agent)
    except FileNotFoundError:
        raise ValueError(
            f"agent file {agent} does not exist; train one with train.py or give the path of a model.zip, "
            "a train.py run folder or an rl-zoo3 run folder (logs/<algo>/<env>_<n>)"
        ) from None
    if saved:
        if saved.get("env", env_id) != env_id:
            raise ValueError(f"agent {agent} was trained on {saved['env']}, not {env_id}")
        if saved.get("preview", 1) != preview:
            raise ValueError(
                f"agent {agent} was trained with reference preview {saved['preview']}; evaluate with --preview {saved['preview']} so every controller sees the same observation"
            )
    # Loading costs ~40 ms; a corrupt zip found mid-sweep would lose the run.
    load_agent(agent)  # a file that is not an SB3 model fails here, before any episode runs


def controllers_for(
    env_id: str, requested: Sequence[str], *, preview: int = 1, agents: bool = True, root: str | Path = "."
) -> list[str]:
    """The checked controller specs to run on an env.

    The default request (:data:`DEFAULT_CONTROLLERS`) gains
    :data:`NONLINEAR_CONTROLLERS` on an env with a nonlinear model; the
    shipped agents are added unless ``agents`` is False.

    Parameters
    ----------
    env_id : str
        A registered env id.
    requested : sequence of str
        Specs asked for.
    preview : int
        The reference preview every controller will see (an agent must have been trained with it).
    agents : bool
        Add :func:`shipped_agents`.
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
    nonlinear = has_nonlinear_model(gym.make(env_id))
    specs = list(requested)
    # Only the default request grows: an explicit list is run as given.
    if tuple(requested) == DEFAULT_CONTROLLERS and nonlinear:
        specs += list(NONLINEAR_CONTROLLERS)
    if agents:
        specs += shipped_agents(env_id, root)
    # A train.py --seeds folder is its seeds' agents, scored one by one and summarized over the seeds.
    specs = [member for spec in specs for member in seed_members(spec)]
    for spec in specs:
        _check(spec, env_id, nonlinear, preview, root)
    return list(dict.fromkeys(specs))


def load_agent(path: str | Path) -> SB3Policy:
    """An SB3 agent, loaded once per process: the sweep asks for it every episode, and a load costs about 40 ms.

    The cache keys on the resolved path and the file's modification time and
    size, so an agent rewritten on disk (a training run's new best) is read
    again. An :class:`SB3Policy` keeps no memory between calls that an
    episode could leak into the next (its model's ``predict`` takes the
    recurrent state from the caller).

    Parameters
    ----------
    path : str or Path
        A ``model.zip``, a train.py run folder or an rl-zoo3 run folder.

    Returns
    -------
    SB3Policy

    Raises
    ------
    FileNotFoundError, ValueError
        As :meth:`SB3Policy.load`.
    """
    resolved = Path(path).resolve()
    try:
        model = locate_agent(resolved)[0]
        stat = model.stat()
    except OSError:  # FileNotFoundError among them
        return SB3Policy.load(path)  # raises its own clear error
    return _cached_agent(str(resolved), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=32)
def _cached_agent(path: str, mtime_ns: int, size: int) -> SB3Policy:
    return SB3Policy.load(path)


def make_policy(spec: str, env: gym.Env, *, root: str | Path = ".") -> PolicyPredictor:
    """A policy with SB3's ``predict`` for a controller spec, built from the env's nominal model.

    Parameters
    ----------
    spec : str
        A name of :data:`CONTROLLERS` (an offset-free one optionally with a
        disturbance model: ``"mpc-of:output"``), ``"sb3:PATH"``, or either behind ``"filtered:"``.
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
    if spec.startswith(COMPILED):
        from controllers.codegen import compiled_policy  # ctypes and a compiler only when asked for

        return compiled_policy(make_policy(spec.removeprefix(COMPILED), env, root=root))  # type: ignore[arg-type, return-value]
    if spec.startswith(FILTERED):
        inner = make_policy(spec.removeprefix(FILTERED), env, root=root)
        if has_nonlinear_model(env):
            # On the nonlinear muscle: the nominal QP corrected along a guess by the muscle's own model, solved
            # twice a step. Measured on its stress scenario, the nominal filter left 0.13-0.35 % of steps outside
            # the bounds and the one re-linearized every step (AdaptiveSafetyFilter) 0.33-4 %; this one none.
            return NonlinearSafetyFilter.from_env(env, inner, offset_free=True, iterations=2)
        return SafetyFilter.from_env(env, inner, offset_free=True)
    if is_user_spec(spec):
        return user_policy(spec, env)
    name, model = _split(spec)
    base, offset_free = name.removesuffix("-of"), (model or True) if name.endswith("-of") else False
    if name not in CONTROLLERS and not spec.startswith("sb3:"):
        raise ValueError(
            f"unknown controller {spec!r}; valid are {list(CONTROLLERS)} or sb3:PATH, or a policy class as module:Class or file.py:Class"
        )
    if base == "lqr":
        return LQRPolicy.from_env(env, offset_free=offset_free)
    if base == "mpc":
        return MPCPolicy.from_env(env, offset_free=offset_free)
    if base == "pid":
        return PIDPolicy.from_env(env)
    if base == "adaptive-mpc":
        return AdaptiveMPCPolicy.from_env(env, offset_free=offset_free)
    if base == "scheduled-mpc":
        return ScheduledMPCPolicy.from_env(env, offset_free=offset_free)
    if base == "koopman-mpc":
        if model is not None:
            raise ValueError(
                f"{spec}: Koopman MPC estimates a lifted disturbance and takes no disturbance model; use koopman-mpc-of"
            )
        return KoopmanMPCPolicy.from_env(
            env, koopman_model_path(env.spec.id if env.spec else "", root), offset_free=bool(offset_free)
        )
    if spec.startswith("sb3:"):
        return load_agent(spec.removeprefix("sb3:"))
    raise ValueError(
        f"unknown controller {spec!r}; valid are {list(CONTROLLERS)} or sb3:PATH, or a policy class as module:Class or file.py:Class"
    )
