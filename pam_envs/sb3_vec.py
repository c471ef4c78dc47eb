"""Stable-Baselines3's ``VecEnv`` over the native batched env: ``PPO("MlpPolicy", SB3VecEnv("PAM-v0", 64))``.

SB3 resets an ended env within the step (its ``terminal_observation`` in
that env's info), which is the batched env's ``SameStep`` autoreset; its
infos are a list of dicts, one per env. :class:`SB3VecEnv` runs the batched
env in ``SameStep`` mode with lean infos and builds only what SB3 reads
(``terminal_observation``, ``TimeLimit.truncated``), so a training step costs
one numpy step of all envs instead of N single-env steps and N deep copies
of their infos (``DummyVecEnv``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from numpy.typing import NDArray
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from pam_envs.vector import TrackingVectorEnv

__all__ = ["SB3VecEnv"]


class SB3VecEnv(VecEnv):
    """N sub-envs of one pam_envs id as an SB3 ``VecEnv``, stepped by :class:`~pam_envs.vector.TrackingVectorEnv`.

    Parameters
    ----------
    env_id : str
        A pam_envs id (``"PAM-v0"``, ``"DCMotor-v0"``, ``"PAMNonlinear-v0"``).
    num_envs : int
        Number of envs.
    **kwargs
        The single env's arguments, the same for every env.

    Attributes
    ----------
    vector : TrackingVectorEnv
        The batched env.
    envs : list of TrackingEnv
        Its sub-envs (what ``controllers.MPCPolicy.from_env`` and ``get_attr`` read; they do not step).

    Raises
    ------
    ValueError
        For an id whose vector entry point is not a pam_envs batched env.
    """

    def __init__(self, env_id: str, num_envs: int, **kwargs: Any) -> None:
        vector = gym.make_vec(env_id, num_envs, autoreset_mode=AutoresetMode.SAME_STEP, infos="lean", **kwargs).unwrapped
        if not isinstance(vector, TrackingVectorEnv):
            raise ValueError(f"{env_id} has no pam_envs batched env (its vector entry point made {type(vector).__name__})")
        self.vector = vector
        self.envs = vector.envs
        self._actions: NDArray[Any] | None = None
        super().__init__(num_envs, vector.single_observation_space, vector.single_action_space)

    def reset(self) -> NDArray[np.float32]:
        """Reset every env, with the seeds of :meth:`seed` (once) or none.

        Returns
        -------
        ndarray of float32, shape (N, obs_dim)
        """
        seeds = self._seeds if any(s is not None for s in self._seeds) else None
        options = self._options[0] if self._options and self._options[0] else None
        observations, _ = self.vector.reset(seed=seeds, options=options)
        self._reset_seeds()
        self._reset_options()
        return observations

    def step_async(self, actions: NDArray[Any]) -> None:
        """Keep the actions for :meth:`step_wait`.

        Parameters
        ----------
        actions : ndarray, shape (N, nu)
        """
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """Step every env; an ended one resets within the step (SB3's convention).

        Returns
        -------
        observations : ndarray of float32
        rewards : ndarray of float32
        dones : ndarray of bool
        infos : list of dict
            ``TimeLimit.truncated`` and ``terminal_observation`` for the envs that ended.

        Raises
        ------
        RuntimeError
            Before :meth:`step_async`.
        """
        if self._actions is None:
            raise RuntimeError("step_wait() called before step_async()")
        observations, rewards, terminated, truncated, info = self.vector.step(self._actions)
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for index in np.flatnonzero(dones).tolist():
            infos[index]["terminal_observation"] = info["final_obs"][index]
            infos[index]["TimeLimit.truncated"] = bool(truncated[index] and not terminated[index])
        return observations, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        """Close the batched env."""
        self.vector.close()

    def _indices(self, indices: VecEnvIndices) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """An attribute of each sub-env (``render_mode`` is the batched env's: None).

        Parameters
        ----------
        attr_name : str
        indices : int, iterable of int or None

        Returns
        -------
        list
        """
        if attr_name == "render_mode":
            return [None for _ in self._indices(indices)]
        return [getattr(self.envs[i], attr_name) for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Refused: the batched env reads its sub-envs' settings once, so a changed attribute would not take effect.

        Parameters
        ----------
        attr_name : str
        value : object
        indices : int, iterable of int or None

        Raises
        ------
        AttributeError
            Always.
        """
        raise AttributeError(f"SB3VecEnv cannot set {attr_name!r} on its sub-envs; make a new SB3VecEnv with the setting")

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any) -> list[Any]:
        """Call a method of each sub-env (read-only ones: a sub-env does not step itself).

        Parameters
        ----------
        method_name : str
        *method_args
        indices : int, iterable of int or None
        **method_kwargs

        Returns
        -------
        list
        """
        return [getattr(self.envs[i], method_name)(*method_args, **method_kwargs) for i in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """No sub-env is wrapped.

        Parameters
        ----------
        wrapper_class : type
        indices : int, iterable of int or None

        Returns
        -------
        list of bool
        """
        return [False for _ in self._indices(indices)]
