"""A controller spec, parsed once: :class:`ControllerSpec` (what the evaluator's ``--controllers`` and ``make_policy`` take).

The grammar, in full::

    spec     := "c:" inner | inner               the controller as exported, compiled C
    inner    := "filtered:" base | base           behind the predictive safety filter
    base     := NAME [":" MODEL]                  a name of CONTROLLER_NAMES; an offset-free one may name
                                                  its disturbance model (mpc-of:output)
              | "sb3:" PATH                       a trained agent (model.zip, a train.py or rl-zoo3 run folder)
              | MODULE ":" CLASS | FILE.py ":" CLASS   a user's policy class

A spec is parsed into its parts once (:meth:`ControllerSpec.parse`, the
one place an unknown spec is refused), checked against an env before any
episode runs (:meth:`~ControllerSpec.check`), built into a policy
(:meth:`~ControllerSpec.build`) and named in tables (:attr:`~ControllerSpec.label`).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from controllers._base import has_muscle_model, has_nonlinear_model, n_inputs
from controllers.agents import koopman_model_path, load_agent, seed_group
from controllers.estimation import DISTURBANCE_MODELS
from controllers.lqr import LQRPolicy
from controllers.mpc import AdaptiveMPCPolicy, KoopmanMPCPolicy, MPCPolicy, ScheduledMPCPolicy
from controllers.mpc.oracle import OraclePolicy
from controllers.mpc.settings import reward_matched
from controllers.pid import PIDPolicy
from controllers.safety import NonlinearSafetyFilter, SafetyFilter
from controllers.sb3 import locate_agent

if TYPE_CHECKING:
    from stable_baselines3.common.type_aliases import PolicyPredictor

__all__ = [
    "COMPILABLE",
    "COMPILED",
    "CONTROLLER_NAMES",
    "FILTERED",
    "ControllerSpec",
    "disturbance_bound",
    "has_muscle_model",
    "has_nonlinear_model",
    "n_inputs",
    "user_policy",
]

CONTROLLER_NAMES = (
    "lqr",
    "mpc",
    "pid",
    "mpc-of",
    "lqr-of",
    "mpc-matched",
    "mpc-matched-of",
    "robust-mpc",
    "oracle",
    "adaptive-mpc",
    "scheduled-mpc",
    "koopman-mpc",
    "adaptive-mpc-of",
    "scheduled-mpc-of",
    "koopman-mpc-of",
)
"""Controller names. ``adaptive-mpc`` and ``scheduled-mpc`` need an env with a nonlinear model
(``PAMNonlinear-v0``); ``koopman-mpc`` the env's model from fit_koopman.py in ``models/<env>/koopman.npz``."""
FILTERED = "filtered:"
"""The prefix that puts a controller behind the safety filter."""
COMPILED = "c:"
"""The prefix that runs a controller as exported, compiled C (:func:`~controllers.export.compiled_policy`)."""
COMPILABLE = ("lqr", "mpc", "lqr-of", "mpc-of")
"""What ``c:`` takes, besides ``filtered:<spec>`` on a linear env (the filter compiled, the policy in Python)."""
AGENT = "sb3:"
"""The prefix of a trained agent."""


def disturbance_bound(env: gym.Env[Any, Any]) -> tuple[float, ...]:
    """The env's bound on its model's unmeasured disturbance inputs (what ``robust-mpc`` tightens for).

    Parameters
    ----------
    env : gymnasium.Env

    Returns
    -------
    tuple of float
        Its params' ``disturbance_bound`` (the elbow's: the patient's largest torque), one per disturbance input.

    Raises
    ------
    ValueError
        For an env that states none.
    """
    bound = getattr(getattr(env.unwrapped, "params", None), "disturbance_bound", None)
    if bound is None:
        name = env.spec.id if env.spec else type(env.unwrapped).__name__
        raise ValueError(
            f"robust-mpc tightens the state bounds for a bounded unmeasured disturbance; {name} states no bound "
            "for its disturbance (its params have no `disturbance_bound`): use mpc or mpc-of there, or "
            "MPCPolicy.from_env(env, disturbance_bound=...) with a bound of your own"
        )
    return tuple(float(v) for v in bound)


def _unknown(text: str, whole: str) -> str:
    where = f" (in {whole!r})" if whole != text else ""
    return (
        f"unknown controller {text!r}{where}; valid are {list(CONTROLLER_NAMES)} or sb3:PATH, or a policy class as "
        "module:Class or file.py:Class (behind filtered: or c: too)"
    )


@dataclass(frozen=True)
class ControllerSpec:
    """A controller spec's parts (see the module docstring for the grammar).

    Parameters
    ----------
    text : str
        The spec as given.
    kind : {"name", "agent", "user"}
        What the innermost spec names.
    name : str
        A controller name (``"mpc-of"``), an agent's path, or a user's ``module`` or ``file.py``.
    model : str, optional
        An offset-free name's disturbance model, or a user's class.
    filtered : bool
        Behind the safety filter.
    compiled : bool
        As exported, compiled C.
    """

    text: str
    kind: str
    name: str
    model: str | None = None
    filtered: bool = False
    compiled: bool = False

    @classmethod
    def parse(cls, text: str) -> ControllerSpec:
        """Parse a spec (the one place an unknown one is refused).

        Parameters
        ----------
        text : str

        Returns
        -------
        ControllerSpec

        Raises
        ------
        ValueError
            For a spec that is none of the grammar's, naming what is valid.
        """
        if not isinstance(text, str) or not text:
            raise ValueError(_unknown(str(text), str(text)))
        rest = text
        compiled = rest.startswith(COMPILED)
        rest = rest.removeprefix(COMPILED)
        filtered = rest.startswith(FILTERED)
        rest = rest.removeprefix(FILTERED)
        if not rest or rest.startswith((FILTERED, COMPILED)):
            raise ValueError(
                f"{text!r}: filtered: wraps one controller spec (filtered:pid, filtered:sb3:PATH) and c: one of "
                f"{list(COMPILABLE)} or filtered:<spec>, not {rest!r}"
            )
        if rest.startswith(AGENT):
            return cls(text, "agent", rest.removeprefix(AGENT), None, filtered, compiled)
        name, _, model = rest.partition(":")
        if name in CONTROLLER_NAMES:
            if model and name.endswith("-of") and not name.startswith("koopman") and model not in DISTURBANCE_MODELS:
                raise ValueError(f"unknown disturbance model {model!r} in {rest}; valid models are {list(DISTURBANCE_MODELS)}")
            if model and (not name.endswith("-of") or name.startswith("koopman")):
                raise ValueError(
                    f"unknown controller {rest}; a disturbance model follows an offset-free name (mpc-of:output), "
                    f"one of {list(DISTURBANCE_MODELS)}"
                )
            return cls(text, "name", name, model or None, filtered, compiled)
        target, _, class_name = rest.rpartition(":")
        if target and class_name:
            return cls(text, "user", target, class_name, filtered, compiled)
        raise ValueError(_unknown(rest, text))

    @property
    def inner(self) -> str:
        """The spec without its ``c:`` and ``filtered:`` prefixes."""
        return self.text.removeprefix(COMPILED).removeprefix(FILTERED)

    @property
    def offset_free(self) -> bool | str:
        """A named controller's ``-of``: its disturbance model, True for the preset's, False for none."""
        if self.kind != "name" or not self.name.endswith("-of"):
            return False
        return self.model or True

    @property
    def group(self) -> tuple[str, int] | None:
        """An agent's group of training seeds, ``("sb3:DIR", S)`` for ``sb3:DIR/seed-S`` (:func:`~controllers.agents.seed_group`)."""
        return seed_group(self.text.removeprefix(COMPILED))

    @property
    def label(self) -> str:
        """A short name for tables and legends: an agent by its run folder (``sb3:sac``, ``sb3:sac/seed-1``), a user's
        class in a file by the file's name (``/home/me/my_policy.py:MyPolicy`` -> ``my_policy.py:MyPolicy``).

        The prefixes stay (``filtered:sb3:sac``, ``c:mpc``).
        """
        prefix = (COMPILED if self.compiled else "") + (FILTERED if self.filtered else "")
        if self.kind == "user" and self.name.endswith(".py"):
            return f"{prefix}{Path(self.name).name}:{self.model}"
        if self.kind != "agent":
            return self.text
        group = self.group
        if group is not None:  # one seed of a train.py seeds folder: the folder and the seed
            folder = Path(group[0].removeprefix(FILTERED).removeprefix(AGENT))
            return f"{prefix}{AGENT}{folder.name}/seed-{group[1]}"
        path = Path(self.name)
        if path.name == "model.zip":
            return f"{prefix}{AGENT}{path.parent.name}"
        # A run folder by its name (dots and all: sac-rate0.1-seeds), a zip file by its stem.
        return f"{prefix}{AGENT}{path.stem if path.suffix == '.zip' else path.name}"

    def check(self, env_id: str, *, preview: int = 1, root: str | Path = ".") -> None:
        """Refuse, before any episode runs, a spec the env cannot run (a missing model or agent, a wrong preview, ...).

        Parameters
        ----------
        env_id : str
        preview : int
            The reference preview every controller will see (an agent must have been trained with it).
        root : str or Path
            The folder holding ``agents/`` and ``models/``.

        Raises
        ------
        ValueError
            Saying what is wrong and how to fix it.
        """
        made = gym.make(env_id)
        nonlinear, muscle = has_nonlinear_model(made), has_muscle_model(made)
        if self.compiled:
            if (self.inner not in COMPILABLE or self.model is not None) and not (self.filtered and not nonlinear):
                raise ValueError(
                    f"{self.text!r}: c: compiles one of {list(COMPILABLE)} or filtered:<spec> on a linear env (what export_c "
                    f"exports), not {self.text.removeprefix(COMPILED)!r}"
                )
            if shutil.which("cc") is None:
                raise ValueError(f"{self.text!r} needs a C compiler (cc) on this machine")
        if self.kind == "user":
            user_policy(self.inner, gym.make(env_id, reference_preview=preview))  # built once: its errors come first
        elif self.kind == "name":
            base = self.name.removesuffix("-of")
            inputs = n_inputs(made)
            if base == "pid" and inputs != 1:
                raise ValueError(f"pid controls one input; {env_id} has {inputs}: use lqr or mpc there, or drop pid")
            if base == "oracle" and (self.filtered or self.compiled):
                raise ValueError(
                    f"{self.text}: the oracle is the optimum of an episode; {env_id} runs it as it is, not filtered or compiled"
                )
            if base == "oracle" and importlib.util.find_spec("clarabel") is None:
                raise ValueError('the oracle solves with Clarabel: pip install "pam-envs[oracle]"')
            if base == "oracle" and nonlinear and importlib.util.find_spec("casadi") is None:
                raise ValueError(
                    f'the oracle on {env_id} is a nonlinear program (CasADi + IPOPT): pip install "pam-envs[oracle]"'
                )
            if base == "robust-mpc":
                disturbance_bound(made)
            if base in ("adaptive-mpc", "scheduled-mpc") and not nonlinear:
                raise ValueError(
                    f"{self.name} re-linearizes a nonlinear model; {env_id} has none (use PAMNonlinear-v0, or drop {self.name})"
                )
            if nonlinear and not muscle and base == "scheduled-mpc":
                raise ValueError(
                    f"{self.name} models one muscle (PAMNonlinear-v0); {env_id}'s plant is not one: use adaptive-mpc there, or drop {self.name}"
                )
            if base == "koopman-mpc" and not koopman_model_path(env_id, root).is_file():
                path = os.path.relpath(koopman_model_path(env_id, root))
                raise ValueError(
                    f"koopman-mpc needs a Koopman model of {env_id} at {path}; fit one with "
                    f"`python fit_koopman.py --env {env_id} --output {path}`"
                )
        else:
            self._check_agent(env_id, preview)

    def _check_agent(self, env_id: str, preview: int) -> None:
        agent = Path(self.name)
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
                    f"agent {agent} was trained with reference preview {saved['preview']}; evaluate with --preview "
                    f"{saved['preview']} so every controller sees the same observation"
                )
        # Loading costs ~40 ms; a corrupt zip found mid-sweep would lose the run.
        load_agent(agent)  # a file that is not an SB3 model fails here, before any episode runs

    def build(self, env: gym.Env[Any, Any], *, root: str | Path = ".") -> PolicyPredictor:
        """The policy, with SB3's ``predict``, built from the env's nominal model.

        Parameters
        ----------
        env : gymnasium.Env
            The env it will control.
        root : str or Path
            The folder holding ``models/`` (for ``koopman-mpc``).

        Returns
        -------
        PolicyPredictor

        Raises
        ------
        ValueError, FileNotFoundError
            For an agent or model that cannot be read, or a user's class that builds nothing with ``predict``.
        """
        if self.compiled:
            from controllers.export import compiled_policy  # ctypes and a compiler only when asked for

            python = ControllerSpec.parse(self.text.removeprefix(COMPILED)).build(env, root=root)
            return compiled_policy(python)  # type: ignore[arg-type, return-value]
        if self.filtered:
            inner = ControllerSpec.parse(self.inner).build(env, root=root)
            if has_nonlinear_model(env):
                # On the nonlinear muscle: the nominal QP corrected along a guess by the muscle's own model, solved
                # twice a step. Measured on its stress scenario, the nominal filter left 0.13-0.35 % of steps outside
                # the bounds and the one re-linearized every step (AdaptiveSafetyFilter) 0.33-4 %; this one none.
                return NonlinearSafetyFilter.from_env(env, inner, offset_free=True, iterations=2)
            return SafetyFilter.from_env(env, inner, offset_free=True)
        if self.kind == "user":
            return user_policy(self.inner, env)
        if self.kind == "agent":
            return load_agent(self.name)
        base, offset_free = self.name.removesuffix("-of"), self.offset_free
        if base == "koopman-mpc":
            if self.model is not None:
                raise ValueError(
                    f"{self.text}: Koopman MPC estimates a lifted disturbance and takes no disturbance model; use koopman-mpc-of"
                )
            path = koopman_model_path(env.spec.id if env.spec else "", root)
            return KoopmanMPCPolicy.from_env(env, path, offset_free=bool(offset_free))
        builders: dict[str, Callable[[], PolicyPredictor]] = {
            "lqr": lambda: LQRPolicy.from_env(env, offset_free=offset_free),
            "mpc": lambda: MPCPolicy.from_env(env, offset_free=offset_free),
            # The reward's own stage cost: the comparison with RL on one objective.
            "mpc-matched": lambda: MPCPolicy.from_env(env, reward_matched(env), offset_free=offset_free),
            # The state bounds tightened for the env's bound on its unmeasured disturbance (the patient's torque).
            "robust-mpc": lambda: MPCPolicy.from_env(env, disturbance_bound=disturbance_bound(env)),
            "pid": lambda: PIDPolicy.from_env(env),
            # A bound, not a controller: it reads the whole episode from the env (linear envs).
            "oracle": lambda: OraclePolicy.from_env(env),
            "adaptive-mpc": lambda: AdaptiveMPCPolicy.from_env(env, offset_free=offset_free),
            "scheduled-mpc": lambda: ScheduledMPCPolicy.from_env(env, offset_free=offset_free),
        }
        return builders[base]()


def user_policy(spec: str, env: gym.Env[Any, Any]) -> PolicyPredictor:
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
