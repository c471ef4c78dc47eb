"""A trained Stable-Baselines3 agent with its observation normalization, behind the same ``predict`` as MPC."""

from __future__ import annotations

import json
import pickle
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers._base import SolveInfo

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize

__all__ = ["ALGORITHMS", "SB3Policy", "algorithm_class"]

ALGORITHMS = ("ppo", "sac", "td3")


def algorithm_class(name: str) -> type[BaseAlgorithm]:
    """The SB3 class of an algorithm name.

    Parameters
    ----------
    name : {"ppo", "sac", "td3"}

    Returns
    -------
    type
        ``stable_baselines3.PPO``, ``SAC`` or ``TD3`` (imported here: torch loads only when an agent does).

    Raises
    ------
    ValueError
        For an unknown name.
    """
    from stable_baselines3 import PPO, SAC, TD3

    classes: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC, "td3": TD3}
    if name not in classes:
        raise ValueError(f"unknown algorithm {name!r}; valid are {list(classes)}")
    return classes[name]


class SB3Policy:
    """An SB3 model plus the VecNormalize statistics it was trained with; takes raw env observations.

    Parameters
    ----------
    model : stable_baselines3 BaseAlgorithm
        The trained model.
    normalizer : VecNormalize, optional
        Its observation statistics (loaded without an env); observations are
        normalized with them before ``model.predict``.
    info : dict, optional
        What ``train.py`` recorded (``args.json``): env, algorithm, preview, ...

    Attributes
    ----------
    diagnostics : list of SolveInfo
        After each :meth:`predict`, one per env (the wall time split evenly).
    """

    def __init__(self, model: BaseAlgorithm, normalizer: VecNormalize | None = None, info: dict[str, Any] | None = None) -> None:
        self.model, self.normalizer, self.info = model, normalizer, dict(info or {})
        self.diagnostics: list[SolveInfo] = []

    @classmethod
    def load(cls, path: str | Path, *, device: str = "cpu") -> SB3Policy:
        """Load an agent: ``model.zip`` and, beside it, ``vecnormalize.pkl`` and ``args.json`` when present.

        Parameters
        ----------
        path : str or Path
            A run folder of train.py or a zip's path.
        device : str
            Torch device.

        Returns
        -------
        SB3Policy

        Raises
        ------
        FileNotFoundError
            If there is no model file.
        ValueError
            If a file cannot be read as what it should be (corrupt or from another program).
        """
        path = Path(path)
        model_path = path / "model.zip" if path.is_dir() else path
        if not model_path.is_file():
            raise FileNotFoundError(
                f"no SB3 model at {model_path}; train one with `python train.py --env PAM-v0 --algo sac --output {path}`"
            )
        folder = model_path.parent
        info: dict[str, Any] = {}
        if (folder / "args.json").is_file():
            info = json.loads((folder / "args.json").read_text())
        stem = model_path.stem.removesuffix("model")
        # train.py records the algorithm; a bare zip is tried with each (SB3's zips do not say).
        names = [info["algo"]] if info.get("algo") in ALGORITHMS else list(ALGORITHMS)
        errors = []
        model = None
        for name in names:
            try:
                model = algorithm_class(name).load(model_path, device=device)
                info.setdefault("algo", name)
                break
            except Exception as err:  # a wrong algorithm or a corrupt zip; SB3 raises many kinds
                errors.append(f"{name}: {type(err).__name__}: {err}")
        if model is None:
            raise ValueError(f"cannot load {model_path} as an SB3 {'/'.join(names)} model ({'; '.join(errors)})")
        normalizer = None
        stats = folder / f"{stem}vecnormalize.pkl"
        if stats.is_file():
            try:
                with open(stats, "rb") as stream:
                    normalizer = pickle.load(stream)
            except Exception as err:
                raise ValueError(f"cannot read the VecNormalize statistics {stats}: {err}") from err
            # Frozen statistics: evaluation must not move the normalization the agent was trained with.
            normalizer.training = False
        return cls(model, normalizer, info)

    def predict(
        self,
        observation: ArrayLike | dict[str, NDArray[Any]],
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[Any], Any]:
        """SB3's ``predict`` on raw observations.

        Parameters
        ----------
        observation : array_like, shape (obs_dim,) or (n_envs, obs_dim)
            The env's raw observation(s); normalized here with the training statistics.
        state : object, optional
            The model's recurrent state (passed through).
        episode_start : array_like of bool, optional
            Passed to the model.
        deterministic : bool
            The model's deterministic action.

        Returns
        -------
        action : ndarray
        state : object

        Raises
        ------
        TypeError
            For a dict observation (pam_envs observations are a Box).
        """
        if isinstance(observation, dict):
            raise TypeError(f"SB3Policy takes a pam_envs Box observation, got a dict with keys {sorted(observation)}")
        began = time.perf_counter()
        obs = np.asarray(observation, dtype=np.float32)
        if self.normalizer is not None:
            obs = np.asarray(self.normalizer.normalize_obs(obs), dtype=np.float32)
        starts = None if episode_start is None else np.asarray(episode_start)
        action, state = self.model.predict(obs, state=state, episode_start=starts, deterministic=deterministic)
        n = 1 if obs.ndim == 1 else obs.shape[0]
        self.diagnostics = [
            {"solve_time": (time.perf_counter() - began) / n, "status": "policy", "iterations": 0, "fallback": None}
        ] * n
        return action, state
