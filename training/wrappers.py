"""Training with the safety filter in the loop: :class:`FilteredActions`, an env whose actions pass through a filter."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from controllers.safety import FilterSettings, SafetyFilter

__all__ = ["FilteredActions"]


class _Proposal:
    """The policy a :class:`FilteredActions` env filters: whatever action the agent just sent."""

    def __init__(self, n_inputs: int) -> None:
        self.action = np.zeros(n_inputs)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[NDArray[np.float64], Any]:
        return self.action, state


class FilteredActions(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """An env whose actions pass through a :class:`SafetyFilter` before they reach the plant.

    An agent trained on it learns on filtered actions: what it sees is the
    consequence of the safe action, not of its own (SB3's buffer still holds
    its own action). ``info["proposed_action"]`` is the agent's action and
    ``info["filter"]`` what the filter did (``intervened``, ``change``, ``fallback``). Wrap the
    pam_envs env directly (the filter reads the raw observation).

    Parameters
    ----------
    env : gymnasium.Env
        A pam_envs env.
    settings : FilterSettings, optional
    offset_free : bool or str
        As :meth:`SafetyFilter.from_env` (True by default: the load estimate).
    """

    def __init__(self, env: gym.Env, settings: FilterSettings | None = None, *, offset_free: bool | str = True) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, settings=settings, offset_free=offset_free)
        gym.Wrapper.__init__(self, env)
        self._proposal = _Proposal(int(np.prod(env.action_space.shape or (1,))))
        self.filter = SafetyFilter.from_env(env, self._proposal, settings, offset_free=offset_free)
        self._observation: NDArray[Any] | None = None
        self._start = True

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the env; the filter forgets the last episode at the next step.

        Parameters
        ----------
        **kwargs
            ``seed``, ``options``.

        Returns
        -------
        observation, info
        """
        observation, info = self.env.reset(**kwargs)
        self._observation, self._start = observation, True
        return observation, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """Filter the action, then step the env with the safe one.

        Parameters
        ----------
        action : array_like
            The agent's normalized action.

        Returns
        -------
        observation, reward, terminated, truncated, info

        Raises
        ------
        RuntimeError
            Before the first ``reset``.
        """
        if self._observation is None:
            raise RuntimeError("call reset() before step()")
        self._proposal.action = np.asarray(action, dtype=np.float64).reshape(-1)
        safe, _ = self.filter.predict(self._observation, episode_start=np.array([self._start]))
        self._start = False
        observation, reward, terminated, truncated, info = self.env.step(safe)
        self._observation = observation
        # Only what the step decided (no wall times): the same seed and actions give the same info.
        decided = {key: self.filter.diagnostics[0].get(key) for key in ("intervened", "change", "fallback")}
        return observation, reward, terminated, truncated, {**info, "proposed_action": np.asarray(action), "filter": decided}
