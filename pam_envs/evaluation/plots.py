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
from matplotlib.figure import Figure
from numpy.typing import NDArray

from pam_envs._render import bounds_lines, display, draw_episode, legend_outside
from pam_envs._render import label as axis_label
from pam_envs.evaluation.episode import Episode
from pam_envs.evaluation.metrics import worst_violation
from pam_envs.evaluation.scenarios import DEFAULT_SCENARIOS

if TYPE_CHECKING:
    from pam_envs.emg import EMGChain

__all__ = [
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
            bounds_lines(top, limits.state_lower[i], limits.state_upper[i], y_factor)
        bounds_lines(bottom, limits.input_lower[0], limits.input_upper[0], u_factor)
        for ax, i in zip(axes[2:], bounded):
            name = limits.state_names[i]
            bounds_lines(ax, limits.state_lower[i], limits.state_upper[i], display(units.get(name, ""))[0])
            ax.set_ylabel(axis_label(name, units.get(name, "")))
    top.set_ylabel(axis_label(output_name, units.get(output_name, "")))
    bottom.set_ylabel(axis_label(input_name, units.get(input_name, "")))
    axes[-1].set_xlabel("time [s]")
    legend_outside(top)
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
        legend_outside(ax)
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
        legend_outside(ax)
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
        # The recording's own channel numbers (after --emg-channel), or the simulated muscle.
        name = chain.channels[j] if j < len(chain.channels) else f"channel {j}"
        axes[0].plot(t, chain.raw[:, j], linewidth=0.4, color=color, alpha=0.7)
        axes[1].plot(t, chain.filtered[:, j], linewidth=0.4, color=color, alpha=0.7)
        axes[2].plot(t, chain.activation[:, j], linewidth=1.2, color=color, label=f"normalized envelope, {name}")
        if chain.true_activation is not None:
            axes[2].plot(
                t[: chain.true_activation.shape[0]],
                chain.true_activation[:, j],
                "--",
                linewidth=1,
                color=color,
                label=f"true activation, {name}",
            )
    axes[0].set_ylabel(f"raw EMG [{emg_units}]")
    axes[1].set_ylabel(f"band-passed [{emg_units}]")
    axes[2].set_ylabel("activation [0-1]")
    legend_outside(axes[2])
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
        legend_outside(ax)
    for controller, episode in episodes.items():
        axes[-1].step(episode.time, episode.input[:, 0], where="pre", linewidth=1, label=controller)
    first = next(iter(episodes.values()))
    name = next((n for n in first.units if first.limits is not None and n in first.limits.input_names), "input")
    axes[-1].set_ylabel(axis_label(name, first.units.get(name, "")))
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
