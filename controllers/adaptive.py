"""Adaptive MPC: the linear MPC re-linearized at the measured state every step."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controllers.mpc import MPCPolicy, _Design

__all__ = ["AdaptiveMPCPolicy"]


def _dc_gain(plant: Any) -> NDArray[np.float64]:
    """Steady-state gain from the inputs to the outputs, ``C (I - Ad)^-1 Bd + D`` (inf where singular)."""
    try:
        return plant.c @ np.linalg.solve(np.eye(plant.n_states) - plant.ad, plant.bd) + plant.d
    except np.linalg.LinAlgError:
        return np.full((plant.n_outputs, plant.n_inputs), np.inf)


class AdaptiveMPCPolicy(MPCPolicy):
    """:class:`~controllers.mpc.MPCPolicy` on the local linearization at the current state and previous input.

    Every step the plant is linearized at ``(x_k, u_{k-1})`` (the drift of an
    off-equilibrium point goes into the local model's operating point, see
    :meth:`pam_envs.PAMNonlinearParams.linearize`), the QP is rebuilt for it
    with the same horizons, weights and bounds, so its size and sparsity stay
    those of the nominal QP, and OSQP's matrix values are updated in place
    (warm start kept; a workspace is set up again only if a structural zero
    appears, counted in ``resetups``). Its steady-state targets are then those
    of the local model, which agree with the plant's at every equilibrium:
    no steady-state error from the nonlinearity. On a linear plant every
    linearization is the same model and this is :class:`MPCPolicy`.

    A local model with no use for control is skipped and the last good one
    kept: a linearization that raises, or whose DC gain is below
    ``min_gain_ratio`` times the nominal's or of the other sign (a slack
    muscle has no force gain). The fallbacks (soft retry, shifted plan,
    saturated LQR on the nominal model) are :class:`MPCPolicy`'s.

    Parameters
    ----------
    plant, limits, observation_layout
        The nominal model, as :class:`MPCPolicy`.
    linearize : callable
        ``linearize(x, u) -> LinearPlant`` with the nominal plant's sizes, names and ``dt``
        (``env.unwrapped.linearize`` of ``PAMNonlinear-v0``).
    state_range : (array_like, array_like), optional
        Box the measured state is clipped into before linearizing (the
        model's range; measurement noise can leave it). None: no clipping.
    min_gain_ratio : float
        Smallest accepted local DC gain as a fraction of the nominal one.
    **options
        The rest of :class:`MPCPolicy`'s options, except ``offset_free``.
    """

    def __init__(
        self,
        plant: Any,
        limits: Any,
        observation_layout: Mapping[str, slice],
        *,
        linearize: Callable[[NDArray[np.float64], NDArray[np.float64]], Any],
        state_range: tuple[Any, Any] | None = None,
        min_gain_ratio: float = 0.2,
        **options: Any,
    ) -> None:
        if options.get("offset_free"):
            raise ValueError("AdaptiveMPCPolicy does not take `offset_free`: its local models already track without offset at equilibria")
        if "state" not in observation_layout:
            raise ValueError("AdaptiveMPCPolicy linearizes at the measured state: make the env with observe='state'")
        if not callable(linearize):
            raise TypeError(f"`linearize` must be a callable (x, u) -> LinearPlant, got {type(linearize).__name__}")
        if not (np.isfinite(min_gain_ratio) and 0 <= min_gain_ratio < 1):
            raise ValueError(f"`min_gain_ratio` must be in [0, 1), got {min_gain_ratio}")
        super().__init__(plant, limits, observation_layout, **options)
        self._linearize = linearize
        self.state_range = None if state_range is None else tuple(np.asarray(v, dtype=np.float64) for v in state_range)
        self.min_gain_ratio = float(min_gain_ratio)
        self._nominal_gain = _dc_gain(plant)
        self._designs: list[_Design] = []
        self.skipped = 0
        """Steps whose linearization was refused (the last good model was kept)."""

    @classmethod
    def from_env(cls, env: Any, **options: Any) -> AdaptiveMPCPolicy:
        """Build from an env that exposes ``linearize`` (``PAMNonlinear-v0``); options as :meth:`MPCPolicy.from_env`.

        The state is clipped into the end stops and the regulator's pressure range before linearizing.

        Raises
        ------
        TypeError
            If the env has no ``linearize`` and none is given.
        """
        core = getattr(env.envs[0] if hasattr(env, "envs") else env, "unwrapped", env)
        if "linearize" not in options and not hasattr(core, "linearize"):
            raise TypeError(f"adaptive MPC needs an env with a nonlinear model to linearize (PAMNonlinear-v0); {type(core).__name__} has no `linearize`")
        params = core.params
        if "linearize" not in options:
            options["linearize"] = core.linearize
        if hasattr(params, "stroke") and hasattr(params, "max_pressure"):
            options.setdefault("state_range", ([params.stroke[0], -np.inf, 0.0], [params.stroke[1], np.inf, params.max_pressure]))
        return super().from_env(env, **options)  # type: ignore[return-value]

    def _grow(self, n: int) -> None:
        while len(self._designs) < n:
            self._designs.append(self._nominal)
        super()._grow(n)

    def _reset(self, index: int) -> None:
        self._designs[index] = self._nominal
        super()._reset(index)

    def _design_for(self, index: int, observation: NDArray[np.float64]) -> _Design:
        x, u_prev, _ = self.split(observation)
        if self.state_range is not None:
            x = np.minimum(np.maximum(x, self.state_range[0]), self.state_range[1])
        try:
            plant = self._linearize(x, u_prev)
        except ValueError:
            plant = None
        if plant is not None:
            gain = _dc_gain(plant)
            ratio = gain / self._nominal_gain
            if not (np.all(np.isfinite(gain)) and np.all(ratio >= self.min_gain_ratio)):
                plant = None
        if plant is None:
            self.skipped += 1
            return self._designs[index]
        design = self._designs[index] = self._design(plant)
        return design
