"""Matplotlib picture of a TrackingEnv episode (``render_mode="rgb_array"``)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

if TYPE_CHECKING:
    from pam_envs.tracking import TrackingEnv


def _bounds(ax: Any, low: float, high: float) -> None:
    for value in (low, high):
        if np.isfinite(value):
            ax.axhline(value, color="tab:red", linestyle=":", linewidth=1)


def draw_episode(env: TrackingEnv, history: dict[str, list[Any]], width: float = 8.0) -> NDArray[np.uint8]:
    """Return an RGB image: output vs reference, input with its range, bounded states with their bounds."""
    plant, limits = env.plant, env.limits
    # The output panel already shows an output's own bounds.
    bounded = [
        i
        for i, name in enumerate(plant.state_names)
        if (np.isfinite(limits.state_lower[i]) or np.isfinite(limits.state_upper[i])) and name not in plant.output_names
    ]
    rows = 2 + len(bounded)
    figure = Figure(figsize=(width, 1.8 * rows + 0.6), dpi=80)
    canvas = FigureCanvasAgg(figure)
    axes = figure.subplots(rows, 1, sharex=True)
    time = np.asarray(history.get("time", [0.0]))
    output = np.asarray(history.get("output", [np.full(plant.n_outputs, np.nan)]))
    reference = np.asarray(history.get("reference", [np.full(plant.n_outputs, np.nan)]))
    for j, name in enumerate(plant.output_names):
        ax = axes[0]
        ax.plot(time, reference[:, j], color="black", linestyle="--", linewidth=1, label=f"reference {name}")
        ax.plot(time, output[:, j], linewidth=1.5, label=name)
        if name in plant.state_names:
            i = plant.state_names.index(name)
            _bounds(ax, limits.state_lower[i], limits.state_upper[i])
        ax.set_ylabel(f"{name} [{plant.output_units[j]}]")
    axes[0].legend(loc="best", fontsize="small")
    inputs = np.asarray(history.get("input") or np.zeros((0, plant.n_inputs)))
    ax = axes[1]
    for j, name in enumerate(plant.input_names):
        ax.step(time[1 : 1 + len(inputs)], inputs[:, j], where="pre", linewidth=1.2, label=name)
        _bounds(ax, limits.input_lower[j], limits.input_upper[j])
        ax.set_ylabel(f"{name} [{plant.input_units[j]}]")
    states = np.asarray(history.get("state", [plant.x_op]))
    for ax, i in zip(axes[2:], bounded):
        ax.plot(time, states[:, i], linewidth=1.2)
        _bounds(ax, limits.state_lower[i], limits.state_upper[i])
        ax.set_ylabel(f"{plant.state_names[i]} [{plant.state_units[i]}]")
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(0.0, env.duration)
    figure.suptitle(f"{type(env).__name__}  t = {time[-1]:.3f} s")
    figure.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
