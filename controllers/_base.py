"""What every linear controller here shares: reading an env, SB3's ``predict``, and the hooks a controller implements."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers._finite import all_finite
from controllers.estimation import StateObserver

if TYPE_CHECKING:
    from typing import TypeAlias

    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnv
    from typing_extensions import NotRequired

    from pam_envs.plant import Limits, LinearPlant

    EnvLike: TypeAlias = "gym.Env[Any, Any] | VecEnv"
    """A pam_envs env, a Gymnasium wrapper of one, or an SB3 vectorized env of them."""

__all__ = ["EnvLike", "LinearPolicy", "SolveInfo", "env_core", "env_model", "has_muscle_model", "has_nonlinear_model", "n_inputs"]


class SolveInfo(TypedDict):
    """One env's diagnostics after a ``predict``: what the controller did to answer.

    Attributes
    ----------
    solve_time : float
        Wall time of the controller's own work [s].
    status : str
        The solver's status (``"closed_form"`` for LQR and PID, ``"policy"`` for a network).
    iterations : int
        Solver iterations (0 when there was no iterative solve).
    fallback : str or None
        Which fallback answered (``"soft"``, ``"shifted"``, ``"lqr"``, ...); None when the primary method did.
    blend : dict of int to float, optional
        Gain-scheduled MPC: the weight of each design that acted.
    intervened : bool, optional
        Safety filter: whether it changed the policy's action.
    change : float, optional
        Safety filter: the largest change of the action (normalized units).
    """

    solve_time: float
    status: str
    iterations: int
    fallback: str | None
    blend: NotRequired[dict[int, float]]
    intervened: NotRequired[bool]
    change: NotRequired[float]


class _RemoteEnv:
    """A vectorized env's first sub-env, read through ``get_attr`` (a ``SubprocVecEnv``'s envs live in other processes)."""

    def __init__(self, venv: Any) -> None:
        self._venv = venv
        self.__name__ = type(venv).__name__

    def __getattr__(self, name: str) -> Any:
        try:
            return self._venv.get_attr(name, indices=[0])[0]
        except AttributeError as error:
            raise AttributeError(name) from error


def env_core(env: EnvLike) -> Any:
    """The pam_envs env behind Gymnasium wrappers or a vectorized env.

    Parameters
    ----------
    env : object
        A pam_envs env, a Gymnasium wrapper of one, or any SB3 ``VecEnv`` of them
        (its first env: in this process for ``DummyVecEnv``, read through
        ``get_attr`` for ``SubprocVecEnv`` and other VecEnvs).

    Returns
    -------
    object
        ``env.unwrapped``, a proxy of a remote one, or the object itself when it has no ``unwrapped``.

    Raises
    ------
    ValueError
        If a ``VecNormalize`` with ``norm_obs`` wraps the env: the controllers here act on raw observations.
    """
    _refuse_normalized(env)
    if hasattr(env, "envs"):  # an SB3 DummyVecEnv (or a VecEnvWrapper around one)
        env = env.envs[0]
    elif hasattr(env, "get_attr") and hasattr(env, "num_envs"):
        return _RemoteEnv(env)
    return getattr(env, "unwrapped", env)


def _refuse_normalized(env: Any) -> None:
    """Raise if a VecNormalize normalizes this VecEnv's observations (it would hand a linear controller scaled ones)."""
    layer = env
    while hasattr(layer, "venv"):  # VecEnvWrapper chain
        if hasattr(layer, "obs_rms") and getattr(layer, "norm_obs", False):
            raise ValueError(
                f"{type(layer).__name__} normalizes this env's observations, and the controllers here read physical "
                "states and references from raw ones (an MPC on normalized observations acts on nonsense). Build the "
                "controller from, and evaluate it on, the env inside it (`vec_normalize.venv`), or use "
                "VecNormalize(norm_obs=False)"
            )
        layer = layer.venv


def env_model(env: EnvLike) -> tuple[LinearPlant, Limits, Mapping[str, slice], Any]:
    """What a controller reads of an env: its nominal model, limits, observation layout and params.

    Parameters
    ----------
    env : gymnasium.Env
        A pam_envs env, wrapped or vectorized (see :func:`env_core`).

    Returns
    -------
    plant : LinearPlant
    limits : Limits
    observation_layout : mapping of str to slice
    params : object or None
        The env's params dataclass (its ``tuning`` holds the preset's controller defaults).

    Raises
    ------
    TypeError
        If ``env`` does not expose them (it is not a pam_envs ``TrackingEnv``).
    """
    core = env_core(env)
    missing = [name for name in ("plant", "limits", "observation_layout") if not hasattr(core, name)]
    if missing:
        raise TypeError(
            f"from_env needs a pam_envs env exposing .plant, .limits and .observation_layout; "
            f"{type(core).__name__} lacks {missing}"
        )
    return core.plant, core.limits, core.observation_layout, getattr(core, "params", None)


def has_nonlinear_model(env: gym.Env[Any, Any]) -> bool:
    """Whether an env's params can linearize a nonlinear model (what adaptive and scheduled MPC need).

    Parameters
    ----------
    env : gymnasium.Env

    Returns
    -------
    bool
    """
    return hasattr(getattr(env.unwrapped, "params", None), "linearize")


def n_inputs(env: gym.Env[Any, Any]) -> int:
    """How many inputs an env's action has (PID controls one).

    Parameters
    ----------
    env : gymnasium.Env

    Returns
    -------
    int
    """
    return int(np.prod(env.action_space.shape or (1,)))


def has_muscle_model(env: gym.Env[Any, Any]) -> bool:
    """Whether an env's plant is one nonlinear muscle (what gain-scheduled MPC models).

    Parameters
    ----------
    env : gymnasium.Env

    Returns
    -------
    bool
        True where the params give the muscle's step terms (``PAMNonlinear-v0``); False for the elbow's two muscles.
    """
    return hasattr(getattr(env.unwrapped, "params", None), "step_terms")


class LinearPolicy(ABC):
    """SB3-style ``predict`` over a pam_envs observation, for controllers of a linear model.

    :meth:`predict` validates the observation (one or a batch), resets the
    memory of envs whose episode starts, passes each row through the
    observer (when there is one) and calls the hook :meth:`act` per env.
    A subclass implements :meth:`act` and, if it keeps memory per env,
    :meth:`reset_memory`; both are public so composite policies (gain
    scheduling) call them on their parts.

    Parameters
    ----------
    plant : LinearPlant
        The nominal model (``env.unwrapped.plant``).
    limits : Limits
        The env's limits (``env.unwrapped.limits``); actions are normalized onto its input range.
    observation_layout : mapping of str to slice
        ``env.unwrapped.observation_layout``: slices of state (or output), previous input and reference preview.
    observer : StateObserver, optional
        Builds the observation :meth:`act` sees (estimated state, shifted
        references); required when the env observes only its outputs.

    Attributes
    ----------
    diagnostics : list of SolveInfo
        After each :meth:`predict`, one per env of the batch.
    reference_preview : int
        Previewed reference samples P in the observation.
    observation_size : int
        Length of one env's observation.
    inner_layout : mapping of str to slice
        The layout of the observation :meth:`act` sees: ``"state"``, ``"u_prev"``, ``"reference"``, and
        ``"disturbance"`` with an observer.
    disturbance : (ndarray, ndarray) or None
        ``(G, H)`` of the observer's disturbance estimate: where it enters the
        state, and how it shifts the controlled outputs; None without an observer.

    Raises
    ------
    ValueError
        If the layout does not match the plant, or the env observes only its outputs and no observer is given.
    """

    answers_invalid: bool = False
    """Whether a row it cannot trust goes to :meth:`answer_invalid` (the safety filters) instead of raising ``ValueError``.

    Not trusted (:meth:`trusted`): NaN or inf, an applied input outside its range, or a value outside
    :attr:`observation_range`."""

    needs_state: bool = True
    """Whether :meth:`act` needs the state: an outputs-only observation then needs an observer (PID does not)."""

    @property
    def batch_exact(self) -> bool:
        """Whether :meth:`predict` on a batch gives every row the action it gives that row alone, to the bit.

        True: :meth:`act` runs row by row, with memory per row. The evaluator's
        batched rollouts (``evaluate.py --batch``) then use one policy for all
        seeds; any policy without this attribute gets one instance per seed.
        """
        return True

    def __init__(
        self, plant: LinearPlant, limits: Limits, observation_layout: Mapping[str, slice], observer: StateObserver | None = None
    ) -> None:
        self.plant, self.limits, self.observation_layout = plant, limits, observation_layout
        nx, nu, ny = plant.n_states, plant.n_inputs, plant.n_outputs
        outputs_only = "state" not in observation_layout
        measured_key = "output" if outputs_only else "state"
        if measured_key not in observation_layout:
            raise ValueError(f"observation_layout {dict(observation_layout)} has neither 'state' nor 'output'")
        measured, u_prev, reference = (observation_layout[k] for k in (measured_key, "u_prev", "reference"))
        expected = ny if outputs_only else nx
        if measured.stop - measured.start != expected or u_prev.stop - u_prev.start != nu:
            raise ValueError(
                f"observation_layout {dict(observation_layout)} does not match the plant ({nx} states, {ny} outputs, {nu} inputs)"
            )
        width = reference.stop - reference.start
        if width < ny or width % ny:
            raise ValueError(f"observation_layout['reference'] must span a multiple of {ny} outputs, got {width} entries")
        if outputs_only and observer is None and self.needs_state:
            raise ValueError("the env observes only its outputs: give the policy a StateObserver (offset_free=True does)")
        self.observer = observer
        self.reference_preview = width // ny
        self.observation_size = max(measured.stop, u_prev.stop, reference.stop)
        # What act() sees: the raw observation, or the observer's [x_hat, u_prev, r, d_hat].
        inner = observation_layout if observer is None else observer.layout
        self.inner_layout: Mapping[str, slice] = dict(inner)
        self.disturbance = None if observer is None else (observer.g, observer.h)
        self._state = inner.get("state", inner.get("output", slice(0, 0)))  # PID on outputs alone reads y there
        self._u_prev, self._reference = inner["u_prev"], inner["reference"]
        self._internal_size = self.observation_size if observer is None else observer.layout["disturbance"].stop
        self._u_low, self._u_high = limits.input_lower, limits.input_upper
        self.u_half = 0.5 * (limits.input_upper - limits.input_lower)
        """Half the actuator range per input: one unit of normalized action."""
        # A raw observation's u_prev is the applied, saturated input: outside the input range, the observation
        # was scaled (VecNormalize) or is another env's. Checked every call on Python floats (a fraction of a us).
        slack = 1e-6 * (limits.input_upper - limits.input_lower)
        self._u_checks = [
            (int(j), float(low - tol), float(high + tol))
            for j, low, high, tol in zip(
                range(u_prev.start, u_prev.stop), limits.input_lower, limits.input_upper, slack, strict=True
            )
        ]
        bounds = getattr(observation_layout, "bounds", None)
        low, high = np.full(self.observation_size, -np.inf), np.full(self.observation_size, np.inf)
        if bounds is not None:
            low, high = np.array(bounds[0], dtype=np.float64), np.array(bounds[1], dtype=np.float64)
        self.observation_range = None if bounds is None else (low.copy(), high.copy())
        """The range every observation of the env lies in (``observation_layout.bounds``: the observation space), if known.

        A safety filter (:attr:`answers_invalid`) and the compiled controllers answer a reading outside it
        as one with NaN: a sensor that reads what the env cannot produce is broken."""
        for j, u_low, u_high in self._u_checks:
            low[j], high[j] = max(low[j], u_low), min(high[j], u_high)
        self.trusted_range = (low, high)
        """Per observation entry, the values :meth:`trusted` accepts: :attr:`observation_range`, and the input range for ``u_prev``."""
        self.diagnostics: list[SolveInfo] = []

    @abstractmethod
    def act(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], SolveInfo]:
        """The hook: env ``index``'s normalized action (before clipping to [-1, 1]) and its diagnostics.

        Parameters
        ----------
        index : int
            The env's position in the batch (its memory's key).
        observation : ndarray
            The observation to act on (float64): the env's, or the observer's when there is one.

        Returns
        -------
        action : ndarray, shape (nu,)
        info : SolveInfo
        """

    def answer_invalid(self, index: int, observation: NDArray[np.float64], reason: str) -> tuple[NDArray[np.float64], SolveInfo]:
        """The hook for a row :meth:`act` cannot answer: a controller refuses it; a safety filter answers it safely.

        Called for an observation with NaN or inf (``reason`` ``"observation"``;
        only when :attr:`answers_invalid`), and for one whose action came out
        NaN or inf (``"action"``: finite values so large that the controller's
        arithmetic overflowed; the observer keeps its last finite estimate).

        Parameters
        ----------
        index : int
            The env's position in the batch.
        observation : ndarray
            The env's raw observation.
        reason : {"observation", "action"}

        Returns
        -------
        action : ndarray, shape (nu,)
        info : SolveInfo

        Raises
        ------
        ValueError
            Here, always: the message names the observation.
        """
        if reason == "observation":
            raise ValueError(f"observation must be finite, got {observation.tolist()}")
        raise ValueError(
            f"observation {observation.tolist()} gives a non-finite action: its values are so large that "
            f"{type(self).__name__}'s arithmetic overflowed. An env's observations stay inside its observation_space; "
            "pass those (a safety filter, SafetyFilter, answers such rows with its last safe plan instead)"
        )

    def trusted(self, batch: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Which rows a safety filter acts on: finite, with the applied input in its range, and inside :attr:`observation_range`.

        Parameters
        ----------
        batch : ndarray, shape (n_envs, observation size)

        Returns
        -------
        ndarray of bool, shape (n_envs,)
        """
        low, high = self.trusted_range
        with np.errstate(invalid="ignore"):
            return np.asarray(np.isfinite(batch).all(axis=1) & ((batch >= low) & (batch <= high)).all(axis=1))

    def _answer(self, index: int, observation: NDArray[np.float64], finite: bool) -> tuple[NDArray[np.float64], SolveInfo]:
        """Env ``index``'s action: :meth:`act` on a finite row (through the observer), :meth:`answer_invalid` otherwise."""
        if finite:
            action, info = self.act(index, observation if self.observer is None else self.observer(index, observation))
            if all_finite(action):
                return action, info
            return self.answer_invalid(index, observation, "action")
        return self.answer_invalid(index, observation, "observation")

    def reset_memory(self, index: int) -> None:  # noqa: B027  (an optional hook: stateless controllers keep the no-op)
        """The hook that forgets env ``index``'s memory (warm starts, integrators, plans) at an episode start.

        Parameters
        ----------
        index : int
            The env's position in the batch.
        """

    def reset(self, n_envs: int = 1) -> None:
        """Forget the memory of envs ``0 .. n_envs - 1``.

        Parameters
        ----------
        n_envs : int
            How many envs of the batch to reset.
        """
        for index in range(n_envs):
            self._start(index)

    def _start(self, index: int) -> None:
        self.reset_memory(index)
        if self.observer is not None:
            self.observer.reset(index)

    def split(self, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Split the observation :meth:`act` sees.

        Parameters
        ----------
        observation : ndarray

        Returns
        -------
        x : ndarray, shape (nx,)
        u_prev : ndarray, shape (nu,)
        reference : ndarray, shape (P, ny)
        """
        return (
            observation[self._state],
            observation[self._u_prev],
            observation[self._reference].reshape(self.reference_preview, -1),
        )

    def to_action(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """Normalize an absolute input onto the action space (not clipped).

        Parameters
        ----------
        u : ndarray, shape (nu,)
            Absolute input.

        Returns
        -------
        ndarray, shape (nu,)
            ``2 (u - u_min) / (u_max - u_min) - 1``.
        """
        return (u - self._u_low) / self.u_half - 1.0

    def selection(self) -> NDArray[np.float64]:
        """The matrix ``S`` with ``S obs = [x, u_prev, r_{k+1..k+P}, d]`` for the observation :meth:`act` sees.

        Returns
        -------
        ndarray, shape (nx + nu + P ny + nd, observation size)
            For controllers affine in the observation (LQR, MPC's QP vectors); ``d`` only with an observer.
        """
        parts = [self._state, self._u_prev, self._reference] + (
            [self.inner_layout["disturbance"]] if self.observer is not None else []
        )
        picks = np.concatenate([np.arange(self._internal_size)[part] for part in parts])
        matrix = np.zeros((picks.size, self._internal_size))  # not np.eye(n)[picks]: n^2 floats for a long preview
        matrix[np.arange(picks.size), picks] = 1.0
        return matrix

    def _refuse_u_prev(self, batch: NDArray[np.float64]) -> None:
        u_prev = batch[:, [j for j, _, _ in self._u_checks]]
        raise ValueError(
            f"observation's u_prev {u_prev.tolist()} lies outside the input range "
            f"[{self.limits.input_lower.tolist()}, {self.limits.input_upper.tolist()}], where a raw observation's applied "
            "input always is: these observations look normalized (VecNormalize) or come from another env. Give the "
            "controller the env's raw observations (`vec_normalize.venv`, or VecNormalize(norm_obs=False))"
        )

    def predict(
        self,
        observation: ArrayLike | dict[str, NDArray[Any]],
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict``: actions for one observation ``(obs_dim,)`` or a batch ``(n_envs, obs_dim)``.

        Parameters
        ----------
        observation : array_like
            The env's raw observation(s) (not VecNormalize's).
        state : object, optional
            Passed through (the memory lives in the controller).
        episode_start : array_like of bool, optional
            One flag per env (or one for all); a set flag resets that env's memory first.
        deterministic : bool
            Accepted for SB3 compatibility (these controllers are deterministic).

        Returns
        -------
        action : ndarray of float32, shape (nu,) or (n_envs, nu)
            In the env's normalized space ``[-1, 1]``, shaped like the observation's batch.
        state : object
            ``state`` as given.

        Raises
        ------
        ValueError
            For an observation of the wrong size, an empty batch, one with NaN or inf, one whose
            ``u_prev`` lies outside the input range (a normalized observation), or an
            ``episode_start`` whose length differs from the batch.
        TypeError
            For a dict observation (pam_envs observations are a Box), or one that is not numbers.
        """
        if isinstance(observation, dict):
            raise TypeError(f"{type(self).__name__} takes a pam_envs Box observation, got a dict with keys {sorted(observation)}")
        try:
            obs = np.asarray(observation, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(
                f"observation must be an array of {self.observation_size} numbers (or n_envs rows of them), got {observation!r}"
            ) from None
        if obs.ndim == 1 and obs.shape[0] == self.observation_size:
            # One env, the evaluator's and a deployed controller's case: the least work that still checks.
            finite = all_finite(obs)
            if self.answers_invalid:
                finite = finite and bool(self.trusted(obs[None])[0])
            elif finite:
                for j, low, high in self._u_checks:
                    if not low <= obs[j] <= high:
                        self._refuse_u_prev(obs[None])
            else:
                raise ValueError(f"observation must be finite, got {obs.tolist()}")
            if episode_start is not None:
                flags = np.asarray(episode_start, dtype=bool).reshape(-1)
                if flags.size != 1:
                    raise ValueError(f"episode_start must have one entry per env (1), got {flags.size}")
                if flags[0]:
                    self._start(0)
            action, info = self._answer(0, obs, finite)
            self.diagnostics = [info]
            # Clipped here, not in act(): a fallback's unclipped action stays visible to composite policies (blending).
            # On a vector this short, Python floats clip in half the time of np.clip's dispatch.
            return np.array([min(max(a, -1.0), 1.0) for a in action.tolist()], dtype=np.float32), state
        batch = obs if obs.ndim == 2 else obs.reshape(1, -1)
        if obs.ndim not in (1, 2) or batch.shape[1] != self.observation_size:
            raise ValueError(
                f"observation must have shape ({self.observation_size},) or (n_envs, {self.observation_size}), got {obs.shape}; "
                "pass the env's raw observation (not VecNormalize's)"
            )
        # A NaN reaching a QP gives a garbage action or a solver error far from its cause: refuse it here
        # (a safety filter answers it instead: answer_invalid).
        if self.answers_invalid:
            rows_finite = self.trusted(batch)
        else:
            rows_finite = np.ones(batch.shape[0], dtype=bool)
            if not np.isfinite(batch).all():
                raise ValueError(f"observation must be finite, got {obs.tolist()}")
            for j, low, high in self._u_checks:
                if not np.all((batch[:, j] >= low) & (batch[:, j] <= high)):
                    self._refuse_u_prev(batch)
        n = batch.shape[0]
        if n == 0:
            raise ValueError(f"observation batch is empty (shape {obs.shape}); pass at least one observation")
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.size not in (1, n):
                raise ValueError(f"episode_start must have one entry per env ({n}), got {starts.size}")
            for start in np.flatnonzero(np.broadcast_to(starts, (n,))).tolist():
                self._start(start)
        actions = np.empty((n, self.plant.n_inputs), dtype=np.float32)
        diagnostics = []
        for index, (row, finite) in enumerate(zip(batch, rows_finite.tolist())):
            action, info = self._answer(index, row, finite)
            actions[index] = np.clip(action, -1.0, 1.0)
            diagnostics.append(info)
        self.diagnostics = diagnostics
        return actions, state
