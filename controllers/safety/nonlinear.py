"""The safety filter on a nonlinear model, the linear QP corrected along a guess: :class:`NonlinearSafetyFilter`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers._base import SolveInfo, env_model
from controllers.estimation import DisturbanceEstimator, Predictor, StateObserver
from controllers.safety.filter import SafetyFilter, from_env_parts
from controllers.safety.settings import FilterSettings

if TYPE_CHECKING:
    from stable_baselines3.common.type_aliases import PolicyPredictor

    from controllers._base import EnvLike
    from pam_envs.plant import Limits, LinearPlant

__all__ = ["NonlinearSafetyFilter", "simulator_step"]


class NonlinearSafetyFilter(SafetyFilter):
    """The safety filter on a nonlinear model: the linear QP corrected, each step, by what the model adds along a guess.

    The QP keeps the nominal linearization's matrices (and its exact
    held-input terminal set), with a known offset per step
    (``build_filter_qp(offsets=True)``)::

        x_{i+1} = x_op + Ad (x_i - x_op) + Bd (u_i - u_op) + c_i,
        c_i = f(x_i^g, u_i^g, d) - [x_op + Ad (x_i^g - x_op) + Bd (u_i^g - u_op)]

    where ``f`` is the nonlinear one-step model (``step``), ``d`` the
    estimated load, and ``(x^g, u^g)`` the guess: the last safe plan shifted
    by one step (its last input held), simulated on ``f`` from the current
    state. The offsets carry the nonlinearity and the load, so the
    predictions are exact along the guess and first-order near it (a
    real-time iteration with the nominal Jacobians). ``iterations`` > 1
    simulates the new plan and solves again in the same step. The estimate,
    when offset-free, predicts with ``f`` too, so ``d`` is the load alone.

    What it guarantees, and what not: a plan keeps the bounds on the model
    linearized about its guess; the plant's predictions differ from it to
    second order in the distance between the plan and the guess, and the
    terminal set is the nominal model's with the last offset held. Neither
    the bounds nor recursive feasibility are guaranteed; an infeasible QP
    falls back as the linear filter does, and the evaluator counts every excess.

    Parameters
    ----------
    policy, plant, limits, observation_layout, settings, observer, disturbance_step
        As :class:`SafetyFilter` (``plant``: the nominal linearization).
    step : callable
        ``step(x, u, d) -> x+``: the nonlinear one-step model in absolute units (``d``: the plant's disturbance input).
    iterations : int
        QP solves per step, each about the last one's plan (default 1).

    Raises
    ------
    ValueError
        As :class:`SafetyFilter`, or for ``iterations`` < 1.
    TypeError
        If ``step`` is not callable.
    """

    per_step_offsets = True

    def __init__(
        self,
        policy: PolicyPredictor,
        plant: LinearPlant,
        limits: Limits,
        observation_layout: Mapping[str, slice],
        settings: FilterSettings | None = None,
        *,
        step: Predictor,
        observer: StateObserver | None = None,
        disturbance_step: ArrayLike | None = None,
        iterations: int = 1,
    ) -> None:
        if not callable(step):
            raise TypeError(f"`step` must be a callable (x, u, d) -> x+, got {type(step).__name__}")
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
            raise ValueError(f"`iterations` must be an integer >= 1, got {iterations!r}")
        if observer is not None and observer.estimator.model != "load":
            raise ValueError(
                f"the nonlinear filter's model takes the plant's load: its estimate must use the 'load' model, not {observer.estimator.model!r}"
            )
        super().__init__(
            policy, plant, limits, observation_layout, settings, observer=observer, disturbance_step=disturbance_step
        )
        self.step_model = step
        self.iterations = int(iterations)
        self._guess: dict[int, NDArray[np.float64]] = {}

    @classmethod
    def from_env(
        cls,
        env: EnvLike,
        policy: PolicyPredictor,
        settings: FilterSettings | None = None,
        *,
        offset_free: bool | str | DisturbanceEstimator = False,
        iterations: int = 1,
        **overrides: Any,
    ) -> NonlinearSafetyFilter:
        """Wrap a policy with the filter on an env's own simulator (meant for ``PAMNonlinear-v0``).

        The model is ``params.simulator()``, without the muscle's hysteresis
        (an unmodelled disturbance to the filter). On a linear env the
        simulator is the nominal model, and the filter is :class:`SafetyFilter`'s.

        Parameters
        ----------
        env : gymnasium.Env
        policy : PolicyPredictor
        settings : FilterSettings, optional
        offset_free : bool, str or DisturbanceEstimator
            As :meth:`SafetyFilter.from_env` (the estimate must use the ``"load"`` model).
        iterations : int
            As the constructor.
        **overrides
            :class:`FilterSettings` fields.

        Returns
        -------
        NonlinearSafetyFilter

        Raises
        ------
        TypeError
            If the env's params have no ``simulator``.
        """
        plant, limits, layout, params = env_model(env)
        if not callable(getattr(params, "simulator", None)):
            raise TypeError(f"the nonlinear safety filter simulates the env's model; {type(params).__name__} has no `simulator`")
        settings, observer, step = from_env_parts(plant, layout, params, settings, offset_free, overrides)
        if hasattr(params, "hysteresis_force"):
            params = replace(params, hysteresis_force=0.0)
        return cls(
            policy, plant, limits, layout, settings, step=simulator_step(params.simulator()), observer=observer,
            disturbance_step=step, iterations=iterations,
        )  # fmt: skip

    def reset_memory(self, index: int) -> None:
        """Forget env ``index``'s plan and guess.

        Parameters
        ----------
        index : int
        """
        super().reset_memory(index)
        self._guess.pop(index, None)

    def offsets(self, x0: NDArray[np.float64], inputs: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
        """The offsets ``c_0..c_{N-1}`` of a guess: the nonlinear model minus the linear one along it.

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
            The state now (absolute).
        inputs : ndarray, shape (N, nu)
            The guessed inputs (absolute).
        d : ndarray, shape (nw,)
            The load, held.

        Returns
        -------
        ndarray, shape (N nx,)
        """
        plant = self.plant
        out = np.empty((inputs.shape[0], plant.n_states))
        x = x0
        for i, u in enumerate(inputs):
            following = self.step_model(x, u, d)
            out[i] = following - (plant.x_op + plant.ad @ (x - plant.x_op) + plant.bd @ (u - plant.u_op))
            x = following
        return out.reshape(-1)

    def theta(self, index: int, observation: NDArray[np.float64], plant: LinearPlant | None = None) -> NDArray[np.float64]:
        """The QP parameter ``[dx0, du_prev, v_policy, c]`` of env ``index``, about env ``index``'s guess.

        Parameters
        ----------
        index : int
        observation : ndarray
        plant : LinearPlant, optional
            Unused (the nominal model).

        Returns
        -------
        ndarray
        """
        base = super().theta(index, observation)
        x, u_prev, _ = self.split(observation)
        guess = self._guess.get(index)
        if guess is None:
            guess = np.repeat(u_prev[None], self.settings.horizon, axis=0)
        load = observation[self.inner_layout["disturbance"]] if self.observer is not None else np.zeros(self.plant.n_disturbances)
        return np.concatenate([base, self.offsets(x, guess, load)])

    def act(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], SolveInfo]:
        """Filter env ``index``'s action about its guess, ``iterations`` times, then shift the plan into the next guess.

        Parameters
        ----------
        index : int
        observation : ndarray

        Returns
        -------
        action : ndarray, shape (nu,)
        info : SolveInfo
        """
        if self.observer is not None:
            self.observer.use_model(index, self.step_model)
        kept = self._plans.get(index)
        if kept is not None:
            shifted = np.concatenate([kept[0][kept[1] + 1 :], np.repeat(kept[0][-1:], kept[1] + 1, axis=0)])
            self._guess[index] = self._inputs(shifted)
        spent = 0.0
        for iteration in range(self.iterations):
            action, info = self.filter(index, observation, self.plant, self.qp, lambda: self.soft_qp)
            spent += info["solve_time"]
            if iteration == self.iterations - 1 or info["fallback"] not in (None, "soft"):
                break
            # Solve again about the plan just found (hard or soft); only the last solve counts as the step.
            self._count_back(info)
            self._guess[index] = self._inputs(self._plans[index][0])
        info["solve_time"] = spent
        return action, info

    def _inputs(self, actions: NDArray[np.float64]) -> NDArray[np.float64]:
        """Absolute inputs of normalized actions."""
        return self._u_low + (actions + 1.0) * self.u_half

    def _count_back(self, info: SolveInfo) -> None:
        """Undo an inner solve's counts: only the step's last solve counts as the step."""
        self.steps -= 1
        self.interventions -= int(info["intervened"])
        if info["fallback"] is not None:
            self.fallback_counts[info["fallback"]] -= 1
        if info["status"] == "invalid proposal":
            self.invalid_counts["proposal"] -= 1


def simulator_step(simulator: Any) -> Predictor:
    """A simulator's control step as a :data:`~controllers.estimation.Predictor`: ``step(x, u, d) -> x+``.

    Parameters
    ----------
    simulator : object
        With ``step(z)``, ``z = [x, u, d, 1]`` -> ``[x+, y+]`` (the envs' simulators).

    Returns
    -------
    Predictor
    """

    def step(x: NDArray[np.float64], u: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
        nx = x.shape[0]
        return simulator.step(np.concatenate([x, u, d, _ONE]))[:nx]

    return step


_ONE = np.ones(1)
