"""Gain-scheduled MPC: linear MPCs designed at several operating points, blended by the measured state."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers._base import LinearPolicy, env_core, env_model, preset_weights
from controllers.mpc import MPCPolicy, preset_horizons

__all__ = ["ScheduledMPCPolicy"]

DEFAULT_PRESSURES = (1.5, 3.0, 4.5, 5.5)
"""Operating pressures [bar] of ``from_env``'s designs."""


class ScheduledMPCPolicy(LinearPolicy):
    """One :class:`~controllers.mpc.MPCPolicy` per operating point, blended by a measured state.

    The designs are ordered by their operating points' value of the
    scheduling state ``schedule``. At each step the two designs whose
    points bracket the measured value both solve their QP and their actions
    are interpolated linearly (outside the range the nearest design acts
    alone), so the action is continuous in the state: no bump at a switch.
    Every design reads the applied previous input from the observation and
    keeps no integrator, so there is nothing to hand over when the blend
    moves on (bumpless by construction).

    Parameters
    ----------
    plants : sequence of LinearPlant
        Linear models at distinct operating points, with one set of sizes, names and ``dt``.
    limits, observation_layout
        As :class:`~controllers._base.LinearPolicy`.
    schedule : str
        Name of the state the blend follows (its operating values must differ between plants).
    **options
        Passed to every :class:`MPCPolicy` (horizons, weights, solver, ...).
    """

    def __init__(self, plants: Sequence[Any], limits: Any, observation_layout: Mapping[str, slice], *, schedule: str, **options: Any) -> None:
        plants = list(plants)
        if len(plants) < 2:
            raise ValueError(f"gain scheduling needs at least two plants, got {len(plants)}")
        names = plants[0].state_names
        if schedule not in names:
            raise ValueError(f"unknown scheduling state {schedule!r}; valid names are {list(names)}")
        index = names.index(schedule)
        points = np.array([p.x_op[index] for p in plants])
        order = np.argsort(points)
        if np.any(np.diff(points[order]) <= 0):
            raise ValueError(f"the plants' operating points must differ in {schedule!r}, got {points.tolist()}")
        super().__init__(plants[order[0]], limits, observation_layout)
        if self._outputs_only:
            raise ValueError("ScheduledMPCPolicy blends on a measured state: make the env with observe='state'")
        self.schedule, self._schedule_index = schedule, index
        self.points = points[order]
        self.designs = [MPCPolicy(plants[i], limits, observation_layout, **options) for i in order]

    @classmethod
    def from_env(cls, env: Any, pressures: ArrayLike = DEFAULT_PRESSURES, schedule: str = "contraction", **options: Any) -> ScheduledMPCPolicy:
        """Designs at the static equilibria of ``pressures`` [bar] of an env with a nonlinear muscle (``PAMNonlinear-v0``).

        Each design's weights and horizons default as :meth:`MPCPolicy.from_env`'s.

        Raises
        ------
        TypeError
            If the env has no ``linearize`` and ``params.equilibrium``.
        """
        _, limits, layout, params = env_model(env)
        core = env_core(env)
        if not (hasattr(core, "linearize") and hasattr(params, "equilibrium")):
            raise TypeError(f"gain-scheduled MPC needs an env with a nonlinear model (PAMNonlinear-v0); {type(core).__name__} has no `linearize`")
        plants = [core.linearize(*params.equilibrium(p)) for p in np.atleast_1d(np.asarray(pressures, dtype=np.float64))]
        preset_horizons(params, preset_weights(params, "mpc_weights", options))
        return cls(plants, limits, layout, schedule=schedule, **options)

    def weights(self, value: float) -> list[tuple[int, float]]:
        """``(design index, weight)`` of the blend at a scheduling value (one or two designs)."""
        points = self.points
        if value <= points[0]:
            return [(0, 1.0)]
        if value >= points[-1]:
            return [(len(points) - 1, 1.0)]
        upper = int(np.searchsorted(points, value))
        share = (value - points[upper - 1]) / (points[upper] - points[upper - 1])
        return [(upper - 1, 1.0 - share), (upper, share)]

    def _grow(self, n: int) -> None:
        for design in self.designs:
            design._grow(n)
        super()._grow(n)

    def _reset(self, index: int) -> None:
        for design in self.designs:
            design._reset(index)

    @property
    def fallback_counts(self) -> dict[str, int]:
        """The designs' fallback counts, summed."""
        total: dict[str, int] = {}
        for design in self.designs:
            for key, count in design.fallback_counts.items():
                total[key] = total.get(key, 0) + count
        return total

    def _action(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], dict[str, Any]]:
        value = float(observation[self._state][self._schedule_index])
        action = np.zeros(self.plant.n_inputs)
        info: dict[str, Any] = {"solve_time": 0.0, "iterations": 0, "fallback": None, "blend": {}}
        for design_index, weight in self.weights(value):
            part, part_info = self.designs[design_index]._action(index, observation)
            action += weight * part
            info["solve_time"] += part_info["solve_time"]
            info["iterations"] += part_info["iterations"]
            info["fallback"] = info["fallback"] or part_info["fallback"]
            info["blend"][design_index] = weight
            if weight >= 0.5:
                info["status"] = part_info["status"]
        return action, info
