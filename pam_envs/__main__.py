"""Demo: ``python -m pam_envs`` rolls out both envs and saves a picture of the episodes.

The references are the envs' defaults (EMG-derived). The policy is open-loop
feedforward: at each step it applies the steady-state input of the next
reference sample (``LinearPlant.steady_state``), so the picture shows each
plant's own dynamics against its reference. Feedback controllers (LQR, MPC,
PID) live in ``controllers``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
import tyro
from matplotlib.image import imsave
from numpy.typing import NDArray

from pam_envs.tracking import TrackingEnv

__all__ = ["DemoArgs", "feedforward_episode", "main"]


@dataclass(frozen=True)
class DemoArgs:
    """One feedforward episode of each env, drawn into one picture."""

    output: Path = Path("pam_envs_demo.png")
    """where to save the picture (PNG)"""
    seed: int = 0
    """episode seed"""


def feedforward_episode(env_id: str, seed: int, **env_options: Any) -> tuple[NDArray[np.uint8], float, dict[str, Any]]:
    """Run one episode under steady-state feedforward.

    Parameters
    ----------
    env_id : str
        A pam_envs env id.
    seed : int
        The episode seed.
    **env_options
        Keyword arguments of ``gym.make``.

    Returns
    -------
    frame : ndarray of uint8
        The rendered episode.
    rmse : float
        Tracking RMSE [output unit].
    info : dict
        The last step's info.
    """
    import pam_envs  # noqa: F401  (registers the ids)

    env = gym.make(env_id, render_mode="rgb_array", **env_options)
    core = cast(TrackingEnv, env.unwrapped)
    plant, limits, layout = core.plant, core.limits, core.observation_layout
    obs, info = env.reset(seed=seed)
    errors = []
    done = False
    while not done:
        _, u_ss = plant.steady_state(obs[layout["reference"]][: plant.n_outputs])
        action = 2 * (u_ss - limits.input_lower) / (limits.input_upper - limits.input_lower) - 1
        obs, _, terminated, truncated, info = env.step(np.clip(action, -1, 1).astype(np.float32))
        errors.append(info["output"] - info["reference"])
        done = terminated or truncated
    frame = cast("NDArray[np.uint8]", env.render())
    env.close()
    return frame, float(np.sqrt(np.mean(np.square(errors)))), info


def main(argv: Sequence[str] | DemoArgs | None = None) -> Path:
    """Roll out DCMotor-v0 and PAM-v0, print their tracking RMSE and save one picture of both.

    Parameters
    ----------
    argv : sequence of str or DemoArgs, optional
        Command-line arguments (``sys.argv`` if None).

    Returns
    -------
    Path
        The picture.
    """
    args = argv if isinstance(argv, DemoArgs) else tyro.cli(DemoArgs, args=argv, prog="python -m pam_envs", description=__doc__)
    frames = []
    for env_id in ("DCMotor-v0", "PAM-v0"):
        frame, rmse, _ = feedforward_episode(env_id, args.seed)
        unit = cast(TrackingEnv, gym.make(env_id).unwrapped).plant.output_units[0]
        print(f"{env_id:12s} feedforward tracking RMSE {rmse:.4g} {unit}")
        frames.append(frame)
    width = max(f.shape[1] for f in frames)
    padded = [np.pad(f, ((0, 0), (0, width - f.shape[1]), (0, 0)), constant_values=255) for f in frames]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    imsave(args.output, np.concatenate(padded, axis=0))
    print(f"saved {args.output}")
    return args.output


if __name__ == "__main__":
    main()
