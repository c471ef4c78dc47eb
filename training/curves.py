"""Learning curves: a run's periodic evaluations against env steps, groups of training seeds with their interval, MPC's and LQR's lines."""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro
from numpy.typing import NDArray

from pam_envs.evaluation.metrics import t_interval
from training.scoring import EVAL_SEEDS, baseline_scores

__all__ = ["PLATEAU_EVALUATIONS", "CurvesArgs", "draw_curves", "learning_curves", "plateau_gain", "read_curve", "seed_curves"]

PLATEAU_EVALUATIONS = 8
"""Evaluations a run needs before the plateau rule applies: the last quarter of its steps then holds at least two."""


@dataclass(frozen=True)
class CurvesArgs:
    """Draw, without training, the learning curves of `train.py seeds` folders: one figure per env, every algorithm on it, with MPC's and LQR's scores."""

    folders: Annotated[tyro.conf.Positional[tuple[str, ...]], tyro.conf.arg(help_behavior_hint="(one or more)")]
    """seeds output folders, each holding seed-*/ runs"""
    output: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: beside the first folder)")] = None
    """where the figures go"""


def read_curve(folder: Path) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """A run's periodic evaluations (``evaluations.csv``): env steps, NRMSE %, worst violation fraction.

    Parameters
    ----------
    folder : Path

    Returns
    -------
    steps, nrmse_pct, violation_fraction : ndarray
    """
    with open(folder / "evaluations.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    return tuple(np.array([float(r[key]) for r in rows]) for key in ("timesteps", "nrmse_pct", "violation_fraction"))  # type: ignore[return-value]


def plateau_gain(steps: Sequence[float], nrmse_pct: Sequence[float]) -> float | None:
    """How much the best NRMSE improved over the last quarter of a run's steps, as a fraction of where it stood.

    With evaluations at steps ``t_1 < ... < t_n``, the best score up to ``0.75 t_n`` is ``b_q`` and the best of all
    ``b_n``; the gain is ``(b_q - b_n) / b_q``. A run has reached its plateau (issue 31's rule, ``train.py run
    --plateau 0.05``) when the gain is below 5 %.

    Parameters
    ----------
    steps, nrmse_pct : sequence of float
        The run's evaluations in order (``evaluations.csv``).

    Returns
    -------
    float or None
        The gain, or None before :data:`PLATEAU_EVALUATIONS` evaluations or with none in the first three quarters.
    """
    at, scores = np.asarray(steps, dtype=float), np.asarray(nrmse_pct, dtype=float)
    if len(at) < PLATEAU_EVALUATIONS:
        return None
    early = at <= 0.75 * at[-1]
    before = float(np.nanmin(scores[early], initial=np.inf))
    best = float(np.nanmin(scores, initial=np.inf))
    return (before - best) / before if np.isfinite(before) and before > 0 else None


def learning_curves(
    groups: Mapping[str, Sequence[Path]], path: Path, title: str, baselines: Mapping[str, Mapping[str, float]] | None = None
) -> Path:
    """Learning curves of runs grouped by algorithm: NRMSE and violations against env steps, with MPC's, LQR's and the oracle's lines.

    Each group's runs (one per training seed) are drawn thin, their mean
    thick with its 95 % t interval across the seeds shaded, over the
    evaluations all of them reached.

    Parameters
    ----------
    groups : mapping of str to sequence of Path
        Label (``"SAC"``) -> run folders (one per training seed).
    path : Path
        The PNG to write.
    title : str
    baselines : mapping, optional
        :func:`baseline_scores`: horizontal lines.

    Returns
    -------
    Path
    """
    from matplotlib.figure import Figure

    from pam_envs.evaluation.plots import save_figure

    figure = Figure(figsize=(9, 6.5), layout="constrained")
    axes = figure.subplots(2, 1, sharex=True)
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:purple"]
    tops = [0.0, 0.0]  # the runs' and the baselines' largest values: a wide interval of few seeds is cut at the top
    for (label, folders), color in zip(groups.items(), colors * 4):
        curves = [read_curve(folder) for folder in folders]
        tops = [
            max([tops[0], *(float(c[1].max()) for c in curves if c[1].size)]),
            max([tops[1], *(100 * float(c[2].max()) for c in curves if c[2].size)]),
        ]
        common = min((len(steps) for steps, _, _ in curves), default=0)
        for steps, nrmse, violation in curves:
            axes[0].plot(steps, nrmse, color=color, linewidth=0.8, alpha=0.35)
            axes[1].plot(steps, 100 * violation, color=color, linewidth=0.8, alpha=0.35)
        aligned = common and all(np.array_equal(c[0][:common], curves[0][0][:common]) for c in curves)
        if aligned:
            steps = curves[0][0][:common]
            for ax, index, scale in ((axes[0], 1, 1.0), (axes[1], 2, 100.0)):
                stacked = scale * np.stack([c[index][:common] for c in curves])
                low, high = t_interval(stacked)
                ax.plot(steps, stacked.mean(axis=0), color=color, linewidth=2, label=f"{label}: mean of {len(curves)} seeds")
                if len(curves) > 1:
                    ax.fill_between(steps, low, high, color=color, alpha=0.2, label=f"{label}: 95 % interval")
    for (name, scores), style in zip((baselines or {}).items(), ("-", "--", ":")):
        axes[0].axhline(scores["nrmse_pct"], color="black", linestyle=style, linewidth=1.2, label=name)
        axes[1].axhline(100 * scores["violation_fraction"], color="black", linestyle=style, linewidth=1.2, label=name)
    for ax, top, key, scale in ((axes[0], tops[0], "nrmse_pct", 1.0), (axes[1], tops[1], "violation_fraction", 100.0)):
        top = max([top, *(scale * scores[key] for scores in (baselines or {}).values())])
        ax.set_ylim(0.0, 1.15 * top if top > 0 else 1.0)
    # NRMSE over more than a decade (an algorithm far from MPC's line): a log axis keeps the close ones readable.
    least = min([*(scores["nrmse_pct"] for scores in (baselines or {}).values()), tops[0]], default=0.0)
    if least > 0 and tops[0] / least > 20:
        axes[0].set_yscale("log")
        axes[0].set_ylim(0.5 * least, 1.5 * tops[0])
    axes[0].set_ylabel("evaluation NRMSE [%]")
    axes[1].set_ylabel("steps violating a bound [%]\n(worst evaluation episode)")
    axes[1].set_xlabel("training steps [env steps]")
    axes[0].set_title(title, fontsize="medium")
    for ax in axes:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    save_figure(figure, path)
    return path


def draw_curves(groups: Sequence[str], output: str | None = None) -> list[Path]:
    """``train.py curves``: one learning-curve figure per env over the runs of several ``seeds`` folders.

    Parameters
    ----------
    groups : sequence of str
        ``--seeds`` output folders, each holding ``seed-*/`` runs of one env and algorithm.
    output : str, optional
        Where the figures go (default: the first folder's parent).

    Returns
    -------
    list of Path
        ``learning_curves_<env>.png`` per env, and ``learning_curves_<env>_preview<P>.png`` per env and preview for
        groups trained with a reference preview of P > 1 steps.

    Raises
    ------
    ValueError
        For a folder without ``seed-*/`` runs that have evaluations.
    """
    by_env: dict[tuple[str, int], dict[str, list[Path]]] = {}
    for group in groups:
        runs = sorted(path.parent for path in Path(group).glob("seed-*/evaluations.csv"))
        if not runs:
            raise ValueError(f"{group} holds no seed-*/evaluations.csv; give train.py --seeds output folders")
        saved = [json.loads((run / "args.json").read_text()) for run in runs]
        for run, args in zip(runs, saved):
            key = (args["env"], int(args.get("preview", 1)))
            # Named by its folder (ppo-batched-seeds -> PPO-BATCHED): two groups of one algorithm stay apart.
            label = (
                Path(group).name.removesuffix("-seeds").upper() if Path(group).name.endswith("-seeds") else args["algo"].upper()
            )
            by_env.setdefault(key, {}).setdefault(label, []).append(run)
    folder = Path(output) if output else Path(groups[0]).absolute().parent
    folder.mkdir(parents=True, exist_ok=True)
    figures = []
    for (env, preview), algorithms in sorted(by_env.items()):
        seeds = ", ".join(f"{name} {len(runs)}" for name, runs in algorithms.items())
        title = f"{env}: {seeds} training seeds, each evaluated on {len(EVAL_SEEDS)} fixed episodes"
        # Groups trained with a preview get their own figure (their baselines see the same preview).
        name = f"learning_curves_{env}.png" if preview == 1 else f"learning_curves_{env}_preview{preview}.png"
        if preview != 1:
            title = f"{title}, reference preview {preview}"
        figures.append(learning_curves(algorithms, folder / name, title, baseline_scores(env, preview, oracle=True)))
    return figures


def seed_curves(env: str, algo: str, preview: int, folders: Sequence[Path], output: str | None) -> Path | None:
    """The figure after ``train.py seeds``: its runs' curves with MPC's and LQR's lines (None without evaluations).

    Parameters
    ----------
    env, algo : str
    preview : int
    folders : sequence of Path
        The seeds' runs.
    output : str, optional
        The seeds' output folder (default: the runs' parent).

    Returns
    -------
    Path or None
    """
    if not all((folder / "evaluations.csv").is_file() for folder in folders):
        return None
    parent = Path(output) if output else folders[0].parent
    return learning_curves(
        {algo.upper(): list(folders)},
        parent / f"learning_curves_{env}-{algo}.png",
        f"{env}, {algo.upper()}: {len(folders)} training seeds, evaluated on {len(EVAL_SEEDS)} fixed episodes",
        baseline_scores(env, preview, oracle=True),
    )
