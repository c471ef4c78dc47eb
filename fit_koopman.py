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
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

import pam_envs  # noqa: F401  (registers the ids)
from controllers.koopman import KoopmanModel, delay_windows, random_input_trajectories
from pam_envs.cli import parse_dataclass

ROOT = Path(__file__).resolve().parent
DEFAULT_MODEL = ROOT / "models" / "PAMNonlinear-v0" / "koopman.npz"


@dataclass(frozen=True)
class FitArgs:
    """Arguments of ``fit_koopman.py``; each field is a command-line option of the same name."""

    env: str = field(default="PAMNonlinear-v0", metadata={"help": "env id (one with a `linearize`, for the comparison plot)"})
    episodes: int = field(default=20, metadata={"help": "training episodes of random inputs (10 s each)"})
    test_episodes: int = field(default=4, metadata={"help": "held-out episodes for the prediction error"})
    centers: int = field(default=40, metadata={"help": "thin-plate RBF centers (k-means of the data)"})
    delays: int = field(default=0, metadata={"help": "past states and inputs in the lifted window"})
    ridge: float = field(default=0.0, metadata={"help": "Tikhonov regularization of the least squares"})
    seed: int = field(default=0, metadata={"help": "seed of the inputs and of k-means"})
    steps_ahead: int = field(default=50, metadata={"help": "prediction horizon of the error plot [steps]"})
    output: str = field(default=str(DEFAULT_MODEL.relative_to(ROOT)), metadata={"help": "the model's .npz"})
    plot: str | None = field(default="docs/koopman_prediction.png", metadata={"help": "prediction-error figure (empty: none)"})


def prediction_errors(model: KoopmanModel, env: gym.Env, trajectories: list, steps: int, stride: int = 7) -> dict[str, np.ndarray]:
    """RMSE of the predicted contraction [m] 1..``steps`` ahead for the Koopman model, the local linearization, the operating-point model."""
    core = env.unwrapped
    nominal = core.plant
    errors: dict[str, list[np.ndarray]] = {"Koopman (EDMDc)": [], "local linearization": [], "linear model at 3 bar": []}
    d = model.delays
    for states, inputs in trajectories:
        windows = delay_windows(states[:-1], inputs, d) if d else states[:-1]
        for k in range(d, len(inputs) - steps, stride):
            truth = states[k + 1 : k + 1 + steps, 0]
            moves = inputs[k : k + steps]
            errors["Koopman (EDMDc)"].append(model.predict(windows[k - d], moves)[:, 0] - truth)
            local = core.linearize(np.clip(states[k], *core.params.state_range), inputs[max(k - 1, 0)])
            for name, plant in [("local linearization", local), ("linear model at 3 bar", nominal)]:
                x = states[k] - plant.x_op
                path = []
                for u in moves:
                    x = plant.ad @ x + plant.bd @ (u - plant.u_op)
                    path.append(x[0] + plant.x_op[0])
                errors[name].append(np.array(path) - truth)
    return {name: np.sqrt(np.mean(np.square(values), axis=0)) for name, values in errors.items()}


def draw(errors: dict[str, np.ndarray], dt: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), layout="constrained")
    for name, rmse in errors.items():
        ax.plot(np.arange(1, rmse.size + 1) * dt * 1000, 1000 * rmse, label=name)
    ax.set_xlabel("prediction horizon [ms]")
    ax.set_ylabel("contraction RMSE [mm]")
    ax.set_title("Held-out multi-step prediction error, random inputs")
    ax.grid(alpha=0.3)
    ax.legend()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: FitArgs | Sequence[str] | None = None) -> Path:
    """Fit, save, report; return the model's path."""
    args = argv if isinstance(argv, FitArgs) else parse_dataclass(FitArgs, argv, "fit_koopman.py", __doc__)
    env = gym.make(args.env, reference="step")
    train = random_input_trajectories(env, args.episodes, seed=args.seed, progress=True)
    test = random_input_trajectories(env, args.test_episodes, seed=args.seed + 1, progress=True)
    model = KoopmanModel.fit(train, env.unwrapped.dt, n_centers=args.centers, delays=args.delays, ridge=args.ridge, seed=args.seed)
    path = model.save(args.output)
    print(f"fitted {model.a.shape[0]} lifted states ({args.centers} centers, {args.delays} delays) on {sum(len(u) for _, u in train)} steps -> {path} ({path.stat().st_size // 1024} KB)")
    if hasattr(env.unwrapped, "linearize"):
        errors = prediction_errors(model, env, test, args.steps_ahead)
        for name, rmse in errors.items():
            picks = {steps: rmse[steps - 1] for steps in (1, 10, args.steps_ahead)}
            print(f"  {name:24s} " + "  ".join(f"{s:3d} steps {1000 * e:6.3f} mm" for s, e in picks.items()))
        if args.plot:
            draw(errors, env.unwrapped.dt, Path(args.plot))
            print(f"  plot -> {args.plot}")
    return path


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as error:
        print(f"fit_koopman.py: error: {error}", file=sys.stderr)
        sys.exit(2)
