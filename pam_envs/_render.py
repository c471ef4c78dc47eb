"""What an env draws: :class:`EpisodeView`, a figure of one episode updated in place (``render_mode="rgb_array"``).

The env core's own room: the evaluator's figures (:mod:`pam_envs.evaluation.plots`)
use it too, and no arrow runs from the envs up to the evaluator.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

if TYPE_CHECKING:
    from pam_envs.plant import Limits, LinearPlant

__all__ = ["DISPLAY_UNITS", "EpisodeView", "bounds_lines", "display", "draw_episode", "label", "legend_outside"]


DISPLAY_UNITS = {"m": (1e3, "mm"), "m/s": (1e3, "mm/s")}
"""Units drawn in another unit: the muscle's contraction (a few centimetres) in millimetres."""


def display(unit: str) -> tuple[float, str]:
    """The factor and unit a quantity in ``unit`` is drawn in (:data:`DISPLAY_UNITS`; others as they are).

    Parameters
    ----------
    unit : str

    Returns
    -------
    factor : float
    unit : str
    """
    return DISPLAY_UNITS.get(unit, (1.0, unit))


def label(name: str, unit: str) -> str:
    """An axis label, ``name [unit]`` in the unit it is drawn in (:func:`display`).

    Parameters
    ----------
    name, unit : str

    Returns
    -------
    str
    """
    return f"{name} [{display(unit)[1]}]" if unit else name


def bounds_lines(ax: Axes, low: float, high: float, factor: float = 1.0) -> None:
    """Draw a bound pair as dotted lines (the finite ones), scaled by ``factor``.

    Parameters
    ----------
    ax : Axes
    low, high : float
    factor : float
    """
    for value in (low, high):
        if np.isfinite(value):
            ax.axhline(factor * value, color="tab:red", linestyle=":", linewidth=1)


def legend_outside(ax: Axes, **options: Any) -> None:
    """The axes' legend to the right of them.

    Parameters
    ----------
    ax : Axes
    **options
        Passed to ``ax.legend``.
    """
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize="small", **options)


class EpisodeView:
    """A figure of one episode drawn once and updated in place: output vs reference, input, bounded states.

    The axes, bounds, labels and layout are drawn once, without the traces,
    and kept as a background; :meth:`update` restores it and draws only the
    traces and the title onto it (Matplotlib's blitting on the Agg canvas),
    so a frame costs a few milliseconds instead of a whole figure's layout.
    The y-ranges are the bounds (or the given state range) with a margin;
    a trace that leaves them widens them, at the cost of one full redraw.

    Parameters
    ----------
    plant : LinearPlant
        Names and units of states, inputs and outputs.
    limits : Limits
        The bounds drawn dotted.
    duration : float
        Right end of the time axis [s].
    output_range : (array_like, array_like)
        The outputs' usual range (the reference range), for their panel's y-range.
    state_range : (array_like, array_like), optional
        Each state's range where a bound is missing (the observation space's).
    width : float
        Figure width [inch] (at 80 dpi).
    """

    def __init__(
        self,
        plant: LinearPlant,
        limits: Limits,
        *,
        duration: float,
        output_range: tuple[Any, Any],
        state_range: tuple[Any, Any] | None = None,
        width: float = 8.0,
    ) -> None:
        self.plant, self.limits = plant, limits
        # Only the bounded states get a panel: an unbounded one has nothing to show against.
        # The output panel already shows an output's own bounds.
        self.bounded = [
            i
            for i, name in enumerate(plant.state_names)
            if (np.isfinite(limits.state_lower[i]) or np.isfinite(limits.state_upper[i])) and name not in plant.output_names
        ]
        rows = 2 + len(self.bounded)
        self.figure = Figure(figsize=(width, 1.8 * rows + 0.6), dpi=80)
        self.canvas = FigureCanvasAgg(self.figure)
        self.axes = list(np.atleast_1d(self.figure.subplots(rows, 1, sharex=True)))
        nan = [np.nan]
        self.reference_lines, self.output_lines, self.input_lines, self.state_lines = [], [], [], []
        low_y, high_y = (np.asarray(v, dtype=float).reshape(-1) for v in output_range)
        self._ranges: list[list[float]] = []
        ax = self.axes[0]
        output_span = [float(low_y.min()), float(high_y.max())]
        for j, name in enumerate(plant.output_names):
            factor = display(plant.output_units[j])[0]
            self.reference_lines.append(
                ax.plot(nan, nan, color="black", linestyle="--", linewidth=1, label=f"reference {name}")[0]
            )
            self.output_lines.append(ax.plot(nan, nan, linewidth=1.5, label=name)[0])
            if name in plant.state_names:
                i = plant.state_names.index(name)
                bounds_lines(ax, limits.state_lower[i], limits.state_upper[i], factor)
                output_span += [v for v in (limits.state_lower[i], limits.state_upper[i]) if np.isfinite(v)]
            ax.set_ylabel(label(name, plant.output_units[j]))
        self._factors = [[display(u)[0] for u in plant.output_units]]
        self._ranges.append([min(output_span) * self._factors[0][0], max(output_span) * self._factors[0][0]])
        legend_outside(ax)
        ax = self.axes[1]
        for j, name in enumerate(plant.input_names):
            factor = display(plant.input_units[j])[0]
            self.input_lines.append(ax.step(nan, nan, where="pre", linewidth=1.2, label=name)[0])
            bounds_lines(ax, limits.input_lower[j], limits.input_upper[j], factor)
            ax.set_ylabel(label(name, plant.input_units[j]))
        self._factors.append([display(u)[0] for u in plant.input_units])
        self._ranges.append(
            [float(limits.input_lower.min() * self._factors[1][0]), float(limits.input_upper.max() * self._factors[1][0])]
        )
        state_low, state_high = (None, None) if state_range is None else (np.asarray(v, dtype=float) for v in state_range)
        for ax, i in zip(self.axes[2:], self.bounded):
            factor = display(plant.state_units[i])[0]
            self.state_lines.append(ax.plot(nan, nan, linewidth=1.2)[0])
            bounds_lines(ax, limits.state_lower[i], limits.state_upper[i], factor)
            ax.set_ylabel(label(plant.state_names[i], plant.state_units[i]))
            low = (
                limits.state_lower[i]
                if np.isfinite(limits.state_lower[i])
                else (state_low[i] if state_low is not None else limits.state_upper[i] - 1.0)
            )
            high = (
                limits.state_upper[i]
                if np.isfinite(limits.state_upper[i])
                else (state_high[i] if state_high is not None else limits.state_lower[i] + 1.0)
            )
            self._factors.append([factor])
            self._ranges.append([float(low * factor), float(high * factor)])
        self.axes[-1].set_xlabel("time [s]")
        self.axes[-1].set_xlim(0.0, duration)
        self.title = self.figure.suptitle("t = 0 s")  # a line of text while the layout makes room for the title
        for ax, (low, high) in zip(self.axes, self._ranges):
            ax.set_ylim(*_padded(low, high))
        # Laid out once; the layout then stays, so every frame draws onto the same background.
        self.figure.set_layout_engine("constrained")
        self.canvas.draw()  # with the title visible, so the layout makes room for it
        self.figure.set_layout_engine("none")
        self._background: Any = None
        self._redraw()

    def _traces(self) -> list[Any]:
        return [*self.reference_lines, *self.output_lines, *self.input_lines, *self.state_lines, self.title]

    def _redraw(self) -> None:
        traces = self._traces()
        for artist in traces:
            artist.set_visible(False)
        self.canvas.draw()
        self._background = self.canvas.copy_from_bbox(self.figure.bbox)
        for artist in traces:
            artist.set_visible(True)

    def update(self, history: Mapping[str, Sequence[Any]], title: str = "") -> NDArray[np.uint8]:
        """Draw an episode's traces so far and return the picture.

        Parameters
        ----------
        history : mapping
            ``time``, ``output``, ``reference``, ``state`` (one entry per sample from reset) and ``input`` (one per step).
        title : str
            Figure title.

        Returns
        -------
        ndarray of uint8, shape (height, width, 3)
        """
        plant = self.plant
        time = np.asarray(history.get("time", [0.0]), dtype=float)
        output = np.asarray(history.get("output", [np.full(plant.n_outputs, np.nan)]), dtype=float).reshape(len(time), -1)
        reference = np.asarray(history.get("reference", [np.full(plant.n_outputs, np.nan)]), dtype=float).reshape(len(time), -1)
        inputs = np.asarray(history.get("input") or np.zeros((0, plant.n_inputs)), dtype=float).reshape(-1, plant.n_inputs)
        states = np.asarray(history.get("state", [plant.x_op]), dtype=float).reshape(-1, plant.n_states)
        panels: list[list[NDArray[np.float64]]] = [[], [], *[[] for _ in self.bounded]]
        for j, (ref_line, out_line) in enumerate(zip(self.reference_lines, self.output_lines)):
            factor = self._factors[0][j]
            ref_line.set_data(time, factor * reference[:, j])
            out_line.set_data(time, factor * output[:, j])
            panels[0] += [factor * reference[:, j], factor * output[:, j]]
        for j, line in enumerate(self.input_lines):
            values = self._factors[1][j] * inputs[:, j]
            line.set_data(time[1 : 1 + len(inputs)], values)
            panels[1].append(values)
        for k, (line, i) in enumerate(zip(self.state_lines, self.bounded)):
            values = self._factors[2 + k][0] * states[:, i]
            line.set_data(time[: len(states)], values)
            panels[2 + k].append(values)
        self.title.set_text(title)
        widened = False
        for ax, span, traces in zip(self.axes, self._ranges, panels):
            finite = np.concatenate([v[np.isfinite(v)] for v in traces]) if traces else np.zeros(0)
            if finite.size and (finite.min() < span[0] or finite.max() > span[1]):
                span[0], span[1] = min(span[0], float(finite.min())), max(span[1], float(finite.max()))
                ax.set_ylim(*_padded(*span))
                widened = True
        if widened:
            self._redraw()
        self.canvas.restore_region(self._background)
        for artist in self._traces():
            if artist.axes is not None:
                artist.axes.draw_artist(artist)
            else:
                self.figure.draw_artist(artist)
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


def _padded(low: float, high: float) -> tuple[float, float]:
    span = high - low if high > low else max(abs(high), 1.0)
    return low - 0.08 * span, high + 0.08 * span


def draw_episode(
    history: Mapping[str, Sequence[Any]],
    plant: LinearPlant,
    limits: Limits,
    *,
    duration: float,
    output_range: tuple[Any, Any],
    title: str = "",
    width: float = 8.0,
) -> NDArray[np.uint8]:
    """An RGB picture of an episode (one :class:`EpisodeView`, drawn once).

    Parameters
    ----------
    history : mapping
        As :meth:`EpisodeView.update`.
    plant, limits
        As :class:`EpisodeView`.
    duration : float
        Right end of the time axis [s].
    output_range : (array_like, array_like)
        The outputs' usual range.
    title : str
        Figure title.
    width : float
        Figure width [inch] (at 80 dpi).

    Returns
    -------
    ndarray of uint8, shape (height, width, 3)
    """
    return EpisodeView(plant, limits, duration=duration, output_range=output_range, width=width).update(history, title)
