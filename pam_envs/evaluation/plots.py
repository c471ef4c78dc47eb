"""Every figure of the project: the env's render, the evaluator's plots, the report's, the EMG chain and the Koopman fit.

Figures are :class:`matplotlib.figure.Figure` objects drawn without pyplot
(no global state, no display needed); :func:`save_figure` writes them atomically.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from pam_envs.evaluation.episode import Episode
from pam_envs.evaluation.metrics import worst_violation
from pam_envs.evaluation.scenarios import DEFAULT_SCENARIOS

if TYPE_CHECKING:
    from pam_envs.emg import EMGChain
    from pam_envs.plant import Limits, LinearPlant

__all__ = [
    "EpisodeView",
    "draw_episode",
    "mismatch_figures",
    "plot_emg_chain",
    "plot_heat_maps",
    "plot_pair",
    "plot_predict_times",
    "plot_prediction_errors",
    "plot_traces",
    "plot_violations",
    "save_figure",
    "sweep_figures",
]


def save_figure(figure: Figure, path: Path, dpi: int = 80) -> None:
    """Save a figure whole or not at all: a hidden temporary file beside it, then a rename.

    Parameters
    ----------
    figure : Figure
    path : Path
        The PNG to write.
    dpi : int
        Resolution.
    """
    # A hidden temporary name: an interrupted save never leaves a file named like a result.
    temporary = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        figure.savefig(temporary, dpi=dpi)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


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


def _label(name: str, unit: str) -> str:
    return f"{name} [{display(unit)[1]}]" if unit else name


def _bounds(ax: Axes, low: float, high: float, factor: float = 1.0) -> None:
    for value in (low, high):
        if np.isfinite(value):
            ax.axhline(factor * value, color="tab:red", linestyle=":", linewidth=1)


def _legend_outside(ax: Axes, **options: Any) -> None:
    """A legend right of the axes: it never covers data."""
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
                _bounds(ax, limits.state_lower[i], limits.state_upper[i], factor)
                output_span += [v for v in (limits.state_lower[i], limits.state_upper[i]) if np.isfinite(v)]
            ax.set_ylabel(_label(name, plant.output_units[j]))
        self._factors = [[display(u)[0] for u in plant.output_units]]
        self._ranges.append([min(output_span) * self._factors[0][0], max(output_span) * self._factors[0][0]])
        _legend_outside(ax)
        ax = self.axes[1]
        for j, name in enumerate(plant.input_names):
            factor = display(plant.input_units[j])[0]
            self.input_lines.append(ax.step(nan, nan, where="pre", linewidth=1.2, label=name)[0])
            _bounds(ax, limits.input_lower[j], limits.input_upper[j], factor)
            ax.set_ylabel(_label(name, plant.input_units[j]))
        self._factors.append([display(u)[0] for u in plant.input_units])
        self._ranges.append(
            [float(limits.input_lower.min() * self._factors[1][0]), float(limits.input_upper.max() * self._factors[1][0])]
        )
        state_low, state_high = (None, None) if state_range is None else (np.asarray(v, dtype=float) for v in state_range)
        for ax, i in zip(self.axes[2:], self.bounded):
            factor = display(plant.state_units[i])[0]
            self.state_lines.append(ax.plot(nan, nan, linewidth=1.2)[0])
            _bounds(ax, limits.state_lower[i], limits.state_upper[i], factor)
            ax.set_ylabel(_label(plant.state_names[i], plant.state_units[i]))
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


def plot_traces(episodes: Sequence[Episode], title: str, label: Callable[[str], str] = str) -> Figure:
    """Output vs reference, input, and every other bounded state of every controller on the same episode.

    The episode's bounds (its ``limits``: a scenario's own when it set them)
    are drawn dotted red on the output, the input and each bounded state.

    Parameters
    ----------
    episodes : sequence of Episode
        The same env, scenario and seed; ``metadata["controller"]`` names each.
    title : str
    label : callable
        Display name of a controller spec.

    Returns
    -------
    Figure
    """
    first = episodes[0]
    limits = first.limits
    units = first.units
    bounded: list[int] = []
    if limits is not None:
        bounded = [
            i
            for i, name in enumerate(limits.state_names)
            if (np.isfinite(limits.state_lower[i]) or np.isfinite(limits.state_upper[i])) and name not in first.output_names
        ]
    figure = Figure(figsize=(10.5, 3 + 1.8 * (1 + len(bounded))), layout="constrained")
    axes = np.atleast_1d(figure.subplots(2 + len(bounded), 1, sharex=True))
    top, bottom = axes[0], axes[1]
    output_name = first.output_names[0]
    input_name = limits.input_names[0] if limits is not None else "input"
    y_factor, u_factor = display(units.get(output_name, ""))[0], display(units.get(input_name, ""))[0]
    top.plot(first.time, y_factor * first.reference[:, 0], "k--", linewidth=1, label="reference")
    for episode in episodes:
        name = label(episode.metadata["controller"])
        top.plot(episode.time, y_factor * episode.output[:, 0], linewidth=1.2, label=name)
        bottom.step(episode.time, u_factor * episode.input[:, 0], where="pre", linewidth=1, label=name)
        for ax, i in zip(axes[2:], bounded):
            ax.plot(episode.time, display(units.get(limits.state_names[i], ""))[0] * episode.state[:, i], linewidth=1)  # type: ignore[union-attr]
    if limits is not None:
        if output_name in limits.state_names:
            i = limits.state_names.index(output_name)
            _bounds(top, limits.state_lower[i], limits.state_upper[i], y_factor)
        _bounds(bottom, limits.input_lower[0], limits.input_upper[0], u_factor)
        for ax, i in zip(axes[2:], bounded):
            name = limits.state_names[i]
            _bounds(ax, limits.state_lower[i], limits.state_upper[i], display(units.get(name, ""))[0])
            ax.set_ylabel(_label(name, units.get(name, "")))
    top.set_ylabel(_label(output_name, units.get(output_name, "")))
    bottom.set_ylabel(_label(input_name, units.get(input_name, "")))
    axes[-1].set_xlabel("time [s]")
    _legend_outside(top)
    figure.suptitle(title)
    return figure


def plot_violations(rows: Sequence[Mapping[str, Any]], label: Callable[[str], str] = str) -> Figure:
    """Fraction of steps violating any constraint, per env x scenario, one bar per controller.

    Parameters
    ----------
    rows : sequence of mapping
        ``episodes.csv`` rows.
    label : callable
        Display name of a controller spec.

    Returns
    -------
    Figure
    """
    envs = sorted({r["env"] for r in rows})
    figure = Figure(figsize=(11.5, 3.5 * len(envs)), layout="constrained")
    axes = np.atleast_1d(figure.subplots(len(envs), 1))
    known = [*DEFAULT_SCENARIOS, *sorted({r["scenario"] for r in rows} - set(DEFAULT_SCENARIOS))]
    for ax, env_id in zip(axes, envs):
        scenarios = [s for s in known if any(r["env"] == env_id and r["scenario"] == s for r in rows)]
        controllers = list(dict.fromkeys(r["controller"] for r in rows if r["env"] == env_id))
        width = 0.8 / max(1, len(controllers))
        tallest = 0.0
        for c, controller in enumerate(controllers):
            heights = []
            for scenario in scenarios:
                members = [r for r in rows if (r["env"], r["scenario"], r["controller"]) == (env_id, scenario, controller)]
                fractions = [worst_violation(m) for m in members]
                heights.append(100 * float(np.mean(fractions)) if fractions else 0.0)
            ax.bar(np.arange(len(scenarios)) + c * width, heights, width, label=label(controller))
            tallest = max(tallest, *heights) if heights else tallest
        ax.set_xticks(np.arange(len(scenarios)) + 0.4 - width / 2, scenarios)
        ax.set_xlabel("scenario")
        ax.set_ylabel("steps violating a constraint [%]")
        # From zero up: an all-zero panel is not drawn from -0.04 to +0.04 %.
        ax.set_ylim(0.0, 1.15 * tallest if tallest > 0 else 1.0)
        ax.set_title(env_id)
        _legend_outside(ax)
    return figure


def plot_predict_times(episodes: Sequence[Episode], label: Callable[[str], str] = str) -> Figure:
    """Distribution of predict wall time per controller, against the env's dt.

    Parameters
    ----------
    episodes : sequence of Episode
        ``metadata["env"]`` and ``metadata["controller"]`` name each.
    label : callable
        Display name of a controller spec.

    Returns
    -------
    Figure
    """
    envs = sorted({e.metadata["env"] for e in episodes})
    figure = Figure(figsize=(10.5, 3.5 * len(envs)), layout="constrained")
    axes = np.atleast_1d(figure.subplots(len(envs), 1))
    for ax, env_id in zip(axes, envs):
        mine = [e for e in episodes if e.metadata["env"] == env_id]
        controllers = list(dict.fromkeys(e.metadata["controller"] for e in mine))
        data = [np.concatenate([e.predict_time for e in mine if e.metadata["controller"] == c]) * 1e6 for c in controllers]
        ax.boxplot(data, showfliers=True, whis=(1, 99))
        ax.set_xticks(range(1, len(controllers) + 1), [label(c) for c in controllers])
        ax.axhline(mine[0].dt * 1e6, color="tab:red", linestyle=":", label=f"dt = {mine[0].dt * 1e3:g} ms")
        ax.set_yscale("log")
        ax.set_xlabel("controller")
        ax.set_ylabel("predict time [us]")
        ax.set_title(env_id)
        _legend_outside(ax)
    return figure


def plot_emg_chain(chain: EMGChain, units: str = "", title: str = "EMG processing chain", emg_units: str = "mV") -> Figure:
    """Every stage of one episode's EMG reference: raw EMG, band-passed, envelope (and the true activation), reference.

    Parameters
    ----------
    chain : EMGChain
        From :meth:`pam_envs.EMGReference.chain`.
    units : str
        Unit of the reference (drawn in :func:`display`'s unit: metres as millimetres).
    title : str
    emg_units : str
        Unit of the EMG samples (simulated EMG and NinaPro's are in mV).

    Returns
    -------
    Figure
    """
    figure = Figure(figsize=(10.5, 8), layout="constrained")
    axes = figure.subplots(4, 1, sharex=True)
    t = np.arange(chain.raw.shape[0]) / chain.rate
    factor, shown = display(units)
    for j in range(chain.raw.shape[1]):
        color = f"C{j}"
        axes[0].plot(t, chain.raw[:, j], linewidth=0.4, color=color, alpha=0.7)
        axes[1].plot(t, chain.filtered[:, j], linewidth=0.4, color=color, alpha=0.7)
        axes[2].plot(t, chain.activation[:, j], linewidth=1.2, color=color, label=f"normalized envelope, channel {j}")
        if chain.true_activation is not None:
            axes[2].plot(
                t[: chain.true_activation.shape[0]],
                chain.true_activation[:, j],
                "--",
                linewidth=1,
                color=color,
                label=f"true activation, channel {j}",
            )
    axes[0].set_ylabel(f"raw EMG [{emg_units}]")
    axes[1].set_ylabel(f"band-passed [{emg_units}]")
    axes[2].set_ylabel("activation [0-1]")
    _legend_outside(axes[2])
    axes[3].plot(np.arange(chain.reference.shape[0]) * chain.dt, factor * chain.reference[:, 0], color="black")
    axes[3].set_ylabel(f"reference [{shown}]" if units else "reference")
    axes[3].set_xlabel("time [s]")
    figure.suptitle(title)
    return figure


def plot_heat_maps(
    cells: Sequence[Mapping[str, Any]],
    controllers: Sequence[str],
    axes_names: Sequence[str],
    levels: Sequence[float],
    title: str,
    label: Callable[[str], str] = str,
) -> Figure:
    """Mismatch-sweep heat maps: NRMSE (top row) and violating-step percentage (bottom row), one column per controller.

    Parameters
    ----------
    cells : sequence of mapping
        ``sweep_cells`` output of one env.
    controllers : sequence of str
        Controller specs, one column each.
    axes_names : sequence of str
        The perturbed parameters (rows of each map).
    levels : sequence of float
        The relative perturbations (columns of each map).
    title : str
    label : callable
        Display name of a controller spec.

    Returns
    -------
    Figure
    """
    axes_names, levels = list(axes_names), list(levels)
    figure = Figure(figsize=(3.1 * len(controllers) + 1.2, 6.4), layout="constrained")
    grid = np.atleast_2d(figure.subplots(2, len(controllers), squeeze=False))
    metrics = (("nrmse_pct", "NRMSE [%]", 1.0, "viridis"), ("violation_fraction", "steps violating a bound [%]", 100.0, "magma"))
    for row, (key, name, scale, colours) in enumerate(metrics):
        maps = []
        for controller in controllers:
            values = np.full((len(axes_names), len(levels)), np.nan)
            for cell in cells:
                if cell["controller"] == controller:
                    values[axes_names.index(cell["axis"]), levels.index(cell["level"])] = scale * cell[key]
            maps.append(values)
        # One colour scale per row, shared by every controller: equal colours are equal numbers.
        finite = np.concatenate([m[np.isfinite(m)] for m in maps]) if maps else np.zeros(0)
        low = 0.0
        high = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
        for column, (controller, values) in enumerate(zip(controllers, maps)):
            ax = grid[row, column]
            image = ax.imshow(values, cmap=colours, aspect="auto", vmin=low, vmax=high)
            for (i, j), value in np.ndenumerate(values):
                ax.text(
                    j, i, f"{value:.1f}", ha="center", va="center", fontsize=7, color="white" if value < 0.6 * high else "black"
                )
            ax.set_xticks(range(len(levels)), [f"{100 * v:+.0f}" for v in levels], fontsize=7)
            ax.set_xlabel("perturbation [%]", fontsize=8)
            ax.set_yticks(range(len(axes_names)), axes_names if column == 0 else [""] * len(axes_names), fontsize=8)
            ax.set_title(label(controller), fontsize=9)
        figure.colorbar(image, ax=list(grid[row, :]), fraction=0.046, label=name)
    figure.suptitle(title)
    return figure


def plot_pair(
    episodes: Mapping[str, Episode], states: Sequence[tuple[int, str]], title: str, bounds: Mapping[int, float] | None = None
) -> Figure:
    """One panel per state (and the input), the controllers overlaid; symmetric bounds dotted (the report's figures).

    Parameters
    ----------
    episodes : mapping of str to Episode
        Controller name -> its episode (same env and reference).
    states : sequence of (int, str)
        State index and axis label of each panel; a label starting with ``x1`` also shows the reference.
    title : str
    bounds : mapping of int to float, optional
        State index -> magnitude of its bound.

    Returns
    -------
    Figure
    """
    figure = Figure(figsize=(10.5, 2.3 * (len(states) + 1)), layout="constrained")
    axes = figure.subplots(len(states) + 1, 1, sharex=True)
    for ax, (index, name) in zip(axes, states):
        first = next(iter(episodes.values()))
        if index == 0 and first.reference.shape[1] and name.startswith("x1"):
            ax.plot(first.time, first.reference[:, 0], "k--", linewidth=1, label="reference")
        for controller, episode in episodes.items():
            ax.plot(episode.time, episode.state[:, index], linewidth=1.3, label=controller)
        if bounds and index in bounds:
            for value in (bounds[index], -bounds[index]):
                ax.axhline(value, color="tab:red", linestyle=":", linewidth=1)
        ax.set_ylabel(name)
        _legend_outside(ax)
    for controller, episode in episodes.items():
        axes[-1].step(episode.time, episode.input[:, 0], where="pre", linewidth=1, label=controller)
    first = next(iter(episodes.values()))
    name = next((n for n in first.units if first.limits is not None and n in first.limits.input_names), "input")
    axes[-1].set_ylabel(_label(name, first.units.get(name, "")))
    axes[-1].set_xlabel("time [s]")
    figure.suptitle(title)
    return figure


def plot_prediction_errors(
    errors: Mapping[str, NDArray[np.float64]], dt: float, title: str = "Held-out multi-step prediction error, random inputs"
) -> Figure:
    """RMSE of predicted contraction against the prediction horizon, one line per model (the Koopman fit's figure).

    Parameters
    ----------
    errors : mapping of str to ndarray, shape (steps,)
        Model name -> RMSE [m] 1 .. steps ahead.
    dt : float
        Sample time [s].
    title : str

    Returns
    -------
    Figure
    """
    figure = Figure(figsize=(6, 3.6), layout="constrained")
    ax = figure.subplots()
    for name, rmse in errors.items():
        ax.plot(np.arange(1, rmse.size + 1) * dt * 1000, 1000 * rmse, label=name)
    ax.set_xlabel("prediction horizon [ms]")
    ax.set_ylabel("contraction RMSE [mm]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return figure


def sweep_figures(
    rows: Sequence[Mapping[str, Any]],
    traces: Sequence[Episode],
    chains: Mapping[tuple[str, str], tuple[EMGChain, str]],
    folder: Path,
    label: Callable[[str], str] = str,
) -> None:
    """Every figure of a paired sweep, saved into ``folder``.

    ``tracking_<env>_<scenario>.png`` (one per traced episode group),
    ``violations.png``, ``predict_time.png`` and ``emg_chain_<env>_<scenario>.png``.

    Parameters
    ----------
    rows : sequence of mapping
        ``episodes.csv`` rows.
    traces : sequence of Episode
        The recorded episodes of one seed (``metadata`` names env, scenario, controller, seed).
    chains : mapping of (str, str) to (EMGChain, str)
        (env id, EMG scenario) -> the chain of its traced episode and the unit of its reference.
    folder : Path
    label : callable
        Display name of a controller spec.
    """
    groups: dict[tuple[str, str], list[Episode]] = {}
    for episode in traces:
        groups.setdefault((episode.metadata["env"], episode.metadata["scenario"]), []).append(episode)
    for (env_id, scenario), episodes in groups.items():
        title = f"{env_id}, {scenario} reference, seed {episodes[0].metadata['seed']}"
        save_figure(plot_traces(episodes, title, label=label), folder / f"tracking_{env_id}_{scenario}.png")
    save_figure(plot_violations(rows, label=label), folder / "violations.png")
    if traces:
        save_figure(plot_predict_times(traces, label=label), folder / "predict_time.png")
    for (env_id, scenario), (chain, units) in chains.items():
        title = f"EMG chain -> {env_id} reference ({chain.source})"
        save_figure(plot_emg_chain(chain, units=units, title=title), folder / f"emg_chain_{env_id}_{scenario}.png")


def mismatch_figures(
    cells: Sequence[Mapping[str, Any]], controllers: Mapping[str, Sequence[str]], axes: Mapping[str, Sequence[str]], levels: Sequence[float], folder: Path,
    label: Callable[[str], str] = str,
) -> None:  # fmt: skip
    """The mismatch sweep's heat maps, ``sweep_<env>.png`` per env, saved into ``folder``.

    Parameters
    ----------
    cells : sequence of mapping
        ``sweep_cells`` output.
    controllers : mapping of str to sequence of str
        Env id -> controller specs (one column each).
    axes : mapping of str to sequence of str
        Env id -> the perturbed parameters.
    levels : sequence of float
        The relative perturbations.
    folder : Path
    label : callable
        Display name of a controller spec.
    """
    for env_id, specs in controllers.items():
        mine = [c for c in cells if c["env"] == env_id]
        title = f"{env_id}: controllers on the nominal model vs perturbed plants"
        save_figure(plot_heat_maps(mine, specs, axes[env_id], levels, title, label=label), folder / f"sweep_{env_id}.png")
