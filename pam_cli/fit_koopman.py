"""Fit the Koopman model (EDMDc) that ``koopman-mpc`` controls with, and plot how well it predicts.

    python fit_koopman.py                                  # PAMNonlinear-v0 -> models/PAMNonlinear-v0/koopman.npz
    python fit_koopman.py --centers 80 --delays 1 --output models/PAMNonlinear-v0/koopman-d1.npz

The env is driven by random piecewise-constant inputs over its whole range
(``--episodes`` training episodes, a few more held out); the model is one
least-squares solve. The script prints the held-out multi-step prediction
error and draws it (``--plot``) against the local linearization at each
window's start and the single linear model at the operating point.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
import tyro
from numpy.typing import NDArray
from tqdm import tqdm

import pam_envs  # noqa: F401  (registers the ids)
from controllers.identification import KoopmanModel, delay_windows
from pam_cli._names import program_name
from pam_envs.evaluation.plots import plot_prediction_errors, save_figure
from pam_envs.pam_nonlinear import PAMNonlinearParams
from pam_envs.tracking import TrackingEnv

__all__ = ["DEFAULT_MODEL", "FitArgs", "cli", "main", "prediction_errors", "random_input_trajectories"]

DEFAULT_MODEL = Path("models") / "PAMNonlinear-v0" / "koopman.npz"


@dataclass(frozen=True)
class FitArgs:
    """Fit the Koopman model (EDMDc) of koopman-mpc and plot its held-out prediction error."""

    env: str = "PAMNonlinear-v0"
    """env id (one whose params can linearize, for the comparison plot)"""
    episodes: int = 20
    """training episodes of random inputs (10 s each)"""
    test_episodes: int = 4
    """held-out episodes for the prediction error"""
    centers: int = 40
    """thin-plate RBF centers (k-means of the data)"""
    delays: int = 0
    """past states and inputs in the lifted window"""
    ridge: float = 0.0
    """Tikhonov regularization of the least squares"""
    seed: int = 0
    """seed of the inputs and of k-means"""
    steps_ahead: int = 50
    """prediction horizon of the error plot [steps]"""
    output: str = str(DEFAULT_MODEL)
    """the model's .npz"""
    plot: str | None = "docs/koopman_prediction.png"
    """prediction-error figure (None: none)"""


def random_input_trajectories(
    env: gym.Env, episodes: int, seed: int = 0, hold: tuple[float, float] = (0.05, 1.0), progress: bool = False
) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Excite an env with random piecewise-constant actions over the whole range.

    Each level is drawn uniformly in [-1, 1] and held a uniform ``hold`` time [s].

    Parameters
    ----------
    env : gymnasium.Env
    episodes : int
        How many episodes to record.
    seed : int
        Seed of the levels and hold times (episode ``i`` resets with seed ``seed * 100003 + i``).
    hold : (float, float)
        Range of the hold times [s].
    progress : bool
        Show a progress bar.

    Returns
    -------
    list of (ndarray, ndarray)
        One ``(states, inputs)`` per episode: ``info["state"]`` (true, noise-free) and the applied inputs.

    Raises
    ------
    ValueError
        If ``episodes`` is not an integer >= 1.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"`episodes` must be an integer >= 1, got {episodes!r}")
    rng = np.random.default_rng(seed)
    core = cast(TrackingEnv, env.unwrapped)
    iterator: Any = range(episodes)
    if progress:
        iterator = tqdm(iterator, desc="collecting", unit="episode")
    trajectories = []
    for episode in iterator:
        _, info = env.reset(seed=seed * 100_003 + episode)
        states, inputs = [info["state"]], []
        level, left = 0.0, 0
        done = False
        while not done:
            if left <= 0:
                level = rng.uniform(-1.0, 1.0)
                left = max(1, round(rng.uniform(*hold) / core.dt))
            left -= 1
            _, _, terminated, truncated, info = env.step(np.full(env.action_space.shape, level, dtype=np.float32))
            states.append(info["state"])
            inputs.append(info["input"])
            done = terminated or truncated
        trajectories.append((np.array(states), np.array(inputs)))
    return trajectories


def prediction_errors(
    model: KoopmanModel,
    env: gym.Env,
    trajectories: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    steps: int,
    stride: int = 7,
) -> dict[str, NDArray[np.float64]]:
    """RMSE of the predicted contraction [m] 1..``steps`` ahead for the Koopman model, the local linearization, the operating-point model."""
    core = cast(TrackingEnv, env.unwrapped)
    nominal, params = core.plant, cast(PAMNonlinearParams, core.params)
    errors: dict[str, list[np.ndarray]] = {"Koopman (EDMDc)": [], "local linearization": [], "linear model at 3 bar": []}
    d = model.delays
    for states, inputs in trajectories:
        windows = delay_windows(states[:-1], inputs, d) if d else states[:-1]
        for k in range(d, len(inputs) - steps, stride):
            truth = states[k + 1 : k + 1 + steps, 0]
            moves = inputs[k : k + steps]
            errors["Koopman (EDMDc)"].append(model.predict(windows[k - d], moves)[:, 0] - truth)
            local = params.linearize(np.clip(states[k], *params.state_range), inputs[max(k - 1, 0)])
            for name, plant in [("local linearization", local), ("linear model at 3 bar", nominal)]:
                x = states[k] - plant.x_op
                path = []
                for u in moves:
                    x = plant.ad @ x + plant.bd @ (u - plant.u_op)
                    path.append(x[0] + plant.x_op[0])
                errors[name].append(np.array(path) - truth)
    return {name: np.sqrt(np.mean(np.square(values), axis=0)) for name, values in errors.items()}


def main(argv: FitArgs | Sequence[str] | None = None) -> Path:
    """Fit, save, report; return the model's path."""
    args = (
        argv
        if isinstance(argv, FitArgs)
        else tyro.cli(FitArgs, args=argv, prog=program_name("fit_koopman.py", "pam-fit-koopman"), description=__doc__)
    )
    env = gym.make(args.env, reference="step")
    train = random_input_trajectories(env, args.episodes, seed=args.seed, progress=True)
    test = random_input_trajectories(env, args.test_episodes, seed=args.seed + 1, progress=True)
    dt = cast(TrackingEnv, env.unwrapped).dt
    model = KoopmanModel.fit(train, dt, n_centers=args.centers, delays=args.delays, ridge=args.ridge, seed=args.seed)
    path = model.save(args.output)
    print(
        f"fitted {model.a.shape[0]} lifted states ({args.centers} centers, {args.delays} delays) on {sum(len(u) for _, u in train)} steps -> {path} ({path.stat().st_size // 1024} KB)"
    )
    if hasattr(cast(TrackingEnv, env.unwrapped).params, "linearize"):
        errors = prediction_errors(model, env, test, args.steps_ahead)
        for name, rmse in errors.items():
            picks = {steps: rmse[steps - 1] for steps in (1, 10, args.steps_ahead)}
            print(f"  {name:24s} " + "  ".join(f"{s:3d} steps {1000 * e:6.3f} mm" for s, e in picks.items()))
        if args.plot:
            path_plot = Path(args.plot)
            path_plot.parent.mkdir(parents=True, exist_ok=True)
            save_figure(plot_prediction_errors(errors, dt), path_plot, dpi=120)
            print(f"  plot -> {args.plot}")
    return path


def cli(argv: Sequence[str] | None = None) -> int:
    """``python fit_koopman.py`` (``pam-fit-koopman``): fit and return 0, or print a bad request's error and return 2."""
    try:
        main(argv)
    except (ValueError, FileNotFoundError) as error:
        print(f"fit_koopman.py: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(cli())
