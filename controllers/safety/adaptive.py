"""The safety filter on the local linearization at the measured state, rebuilt every step: :class:`AdaptiveSafetyFilter`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers._base import SolveInfo, env_model
from controllers.estimation import DisturbanceEstimator, StateObserver, disturbance_entry, linear_predictor
from controllers.safety.filter import SafetyFilter, from_env_parts
from controllers.safety.qp import build_filter_qp
from controllers.safety.settings import FilterSettings

if TYPE_CHECKING:
    from stable_baselines3.common.type_aliases import PolicyPredictor

    from controllers._base import EnvLike
    from pam_envs.plant import Limits, LinearPlant

__all__ = ["AdaptiveSafetyFilter"]


class AdaptiveSafetyFilter(SafetyFilter):
    """The safety filter on the local linearization at the measured state, re-built every step (the nonlinear muscle).

    Each step the model is linearized at ``(x_k, u_{k-1})`` as adaptive MPC
    does (:class:`~controllers.mpc.AdaptiveMPCPolicy`: the local model's own
    equilibrium carries the drift) and the filter's QP is built for it,
    with the held input checked over ``terminal_steps`` steps after the
    horizon instead of the exact held-input set (which would cost a few
    hundred LPs per step). The estimate, when offset-free, predicts with the
    same local model. A local model that is unstable, or that the
    linearization refuses, is skipped for the last good one (the nominal at
    first).

    What it guarantees, and what not: each plan keeps the bounds on the
    local model with the estimated disturbance; the plant is not that
    model, the finite check is not invariant, so neither the bounds nor
    recursive feasibility are guaranteed. An infeasible QP falls back as the
    linear filter does (soft retry, then the last plan, then the policy),
    and every excess is counted by the env and the evaluator.

    Parameters
    ----------
    policy, plant, limits, observation_layout, settings, observer, disturbance_step
        As :class:`SafetyFilter` (``plant``: the nominal linearization).
    linearize : callable
        ``linearize(x, u) -> LinearPlant`` (``env.unwrapped.params.linearize``).
    terminal_steps : int, optional
        Steps of the held-input check; by default until the nominal model's
        slowest mode has decayed to 1e-3.

    Raises
    ------
    ValueError
        As :class:`SafetyFilter`, or for an outputs-only observation.
    TypeError
        If ``linearize`` is not callable.
    """

    def __init__(
        self,
        policy: PolicyPredictor,
        plant: LinearPlant,
        limits: Limits,
        observation_layout: Mapping[str, slice],
        settings: FilterSettings | None = None,
        *,
        linearize: Any,
        observer: StateObserver | None = None,
        disturbance_step: ArrayLike | None = None,
        terminal_steps: int | None = None,
    ) -> None:
        if "state" not in observation_layout:
            raise ValueError("AdaptiveSafetyFilter linearizes at the measured state: make the env with observe='state'")
        if not callable(linearize):
            raise TypeError(f"`linearize` must be a callable (x, u) -> LinearPlant, got {type(linearize).__name__}")
        super().__init__(
            policy, plant, limits, observation_layout, settings, observer=observer, disturbance_step=disturbance_step
        )
        radius = float(np.abs(np.linalg.eigvals(plant.ad)).max())
        self.terminal_steps = int(np.ceil(np.log(1e-3) / np.log(radius))) if terminal_steps is None else int(terminal_steps)
        self._linearize = linearize
        self._local: dict[int, LinearPlant] = {}
        self.skipped = 0

    @classmethod
    def from_env(
        cls,
        env: EnvLike,
        policy: PolicyPredictor,
        settings: FilterSettings | None = None,
        *,
        offset_free: bool | str | DisturbanceEstimator = False,
        terminal_steps: int | None = None,
        **overrides: Any,
    ) -> AdaptiveSafetyFilter:
        """Wrap a policy with an adaptive filter on an env whose params can ``linearize`` (``PAMNonlinear-v0``).

        Parameters
        ----------
        env : gymnasium.Env
        policy : PolicyPredictor
        settings : FilterSettings, optional
        offset_free : bool, str or DisturbanceEstimator
            As :meth:`SafetyFilter.from_env`.
        terminal_steps : int, optional
            As the constructor.
        **overrides
            :class:`FilterSettings` fields.

        Returns
        -------
        AdaptiveSafetyFilter

        Raises
        ------
        TypeError
            If the env's params have no ``linearize``.
        """
        plant, limits, layout, params = env_model(env)
        if not hasattr(params, "linearize"):
            raise TypeError(
                f"the adaptive safety filter needs an env with a nonlinear model (PAMNonlinear-v0); {type(params).__name__} has no `linearize`"
            )
        settings, observer, step = from_env_parts(plant, layout, params, settings, offset_free, overrides)
        return cls(
            policy, plant, limits, layout, settings, linearize=params.linearize, observer=observer,
            disturbance_step=step, terminal_steps=terminal_steps,
        )  # fmt: skip

    def reset_memory(self, index: int) -> None:
        """Forget env ``index``'s plan and local model.

        Parameters
        ----------
        index : int
        """
        super().reset_memory(index)
        self._local.pop(index, None)

    def local_model(self, index: int, observation: NDArray[np.float64]) -> LinearPlant:
        """The model env ``index`` plans with this step: the linearization at its state, or the last good one.

        Parameters
        ----------
        index : int
        observation : ndarray

        Returns
        -------
        LinearPlant
        """
        x, u_prev, _ = self.split(observation)
        try:
            plant = self._linearize(x, u_prev)
            stable = float(np.abs(np.linalg.eigvals(plant.ad)).max()) < 1.0
        except (ValueError, np.linalg.LinAlgError):
            plant, stable = None, False
        if plant is None or not stable:
            self.skipped += 1
            return self._local.get(index, self.plant)
        self._local[index] = plant
        return plant

    def act(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], SolveInfo]:
        """Linearize, build the filter's QP for that model, and filter env ``index``'s action.

        Parameters
        ----------
        index : int
        observation : ndarray

        Returns
        -------
        action : ndarray, shape (nu,)
        info : SolveInfo
        """
        plant = self.local_model(index, observation)
        g = None if self.observer is None else disturbance_entry(self.observer.estimator.model, plant, self.observer.h.shape[1])
        if self.observer is not None:
            self.observer.use_model(index, linear_predictor(plant, np.zeros((plant.n_states, 0)) if g is None else g))
        qp = build_filter_qp(plant, self.constraint_limits, self.settings, g, terminal_steps=self.terminal_steps)
        # The soft retry of this step's model is built only if the hard QP fails (about 1 % of steps).
        return self.filter(
            index, observation, plant, qp,
            lambda: build_filter_qp(plant, self.constraint_limits, self.settings, g, soft=True, terminal_steps=self.terminal_steps),
        )  # fmt: skip
