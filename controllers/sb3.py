"""A trained Stable-Baselines3 agent with its observation normalization, behind the same ``predict`` as MPC."""

from __future__ import annotations

import json
import math
import pickle
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers._base import SolveInfo
from controllers.saved import check_agent

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecNormalize

__all__ = ["ALGORITHMS", "MLPActor", "ObservationStats", "SB3Policy", "algorithm_class", "locate_agent"]

ALGORITHMS = ("ppo", "sac", "td3", "sbx-sac", "sbx-tqc")
"""Algorithm names: Stable-Baselines3's PPO, SAC and TD3, and SBX's SAC and TQC (Stable-Baselines3 on JAX, the ``jax`` extra)."""


def algorithm_class(name: str) -> type[BaseAlgorithm]:
    """The SB3 (or SBX) class of an algorithm name.

    Parameters
    ----------
    name : {"ppo", "sac", "td3", "sbx-sac", "sbx-tqc"}

    Returns
    -------
    type
        ``stable_baselines3.PPO``, ``SAC`` or ``TD3``, or ``sbx.SAC`` or ``sbx.TQC`` (imported here: torch or JAX
        loads only when an agent does).

    Raises
    ------
    ValueError
        For an unknown name.
    ModuleNotFoundError
        If Stable-Baselines3 is not installed (it is the ``rl`` extra), or SBX for an ``sbx-`` name (the ``jax`` extra).
    """
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; valid are {list(ALGORITHMS)}")
    try:
        from stable_baselines3 import PPO, SAC, TD3
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            "SB3 agents need Stable-Baselines3 and torch, which the light install leaves out: "
            'pip install "pam-envs[rl]" (README: a CPU torch first), or evaluate without agents (evaluate.py --no-agents)',
            name=err.name,
        ) from err

    if name.startswith("sbx-"):
        try:
            with warnings.catch_warnings():
                # tensorflow-probability's JAX substrate (SBX's distributions) uses APIs JAX deprecates, on import.
                warnings.simplefilter("ignore", DeprecationWarning)
                import sbx
        except ModuleNotFoundError as err:
            raise ModuleNotFoundError(
                f'{name} is SBX\'s (Stable-Baselines3 on JAX), which is not installed: pip install "pam-envs[jax]" '
                f"(or train SB3's {name.removeprefix('sbx-')} instead)",
                name=err.name,
            ) from err
        return cast("type[BaseAlgorithm]", {"sbx-sac": sbx.SAC, "sbx-tqc": sbx.TQC}[name])
    classes: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC, "td3": TD3}
    return classes[name]


_NUMPY_ACTIVATIONS: dict[str, Any] = {"ReLU": lambda z: np.maximum(z, 0.0), "Tanh": np.tanh, "Identity": lambda z: z}


class MLPActor:
    """The deterministic action of an SB3 MLP actor (SAC, TD3, PPO with a Box action), without SB3's ``predict``.

    SB3's ``predict`` costs about 180-370 us per call on these small nets:
    it sets training mode on every call (a recursive walk over the modules),
    builds the action distribution and converts the observation through
    several layers of checks. The action itself is a few matrix products.
    :meth:`torch` computes exactly the deterministic action's arithmetic
    (``tanh(mu(latent_pi(obs)))`` for SAC, ``mu(obs)`` for TD3, the Gaussian's
    mean for PPO, then SB3's rescaling or clipping) with the actor's own
    weights and torch's functional ops: equal to ``model.predict`` bit for
    bit. :meth:`numpy` is the same forward in float64 numpy (a torch-free
    path for a controller loop; equal to float32 rounding, not bit for bit).

    Parameters
    ----------
    layers : list of (torch.Tensor, torch.Tensor, str)
        ``(weight, bias, activation)`` per ``Linear`` layer, the activation that follows it (or ``"Identity"``).
    squash : bool
        SAC: ``tanh`` of the last layer (the squashed Gaussian's deterministic action).
    rescale : bool
        Map the result from [-1, 1] onto the action space (SB3's ``unscale_action``, for squashing policies);
        else clip it to the space.
    low, high : ndarray of float32
        The action space's bounds.
    """

    def __init__(
        self, layers: list[tuple[Any, Any, str]], squash: bool, rescale: bool, low: NDArray[Any], high: NDArray[Any]
    ) -> None:
        import torch
        from torch.nn import functional

        self.layers, self.squash, self.rescale = layers, squash, rescale
        self._torch = (torch, functional)  # bound once: an import statement per call costs a microsecond
        self.low, self.high = np.asarray(low, dtype=np.float32), np.asarray(high, dtype=np.float32)
        self._span = self.high - self.low  # SB3 computes it on every call: the same float32 value
        self._numpy = [
            (weight.detach().cpu().numpy().astype(np.float64).T.copy(), bias.detach().cpu().numpy().astype(np.float64), kind)
            for weight, bias, kind in layers
        ]

    @classmethod
    def from_policy(cls, policy: Any) -> MLPActor:
        """Read the actor of an SB3 ``SACPolicy``, ``TD3Policy`` or ``ActorCriticPolicy``.

        Parameters
        ----------
        policy : stable_baselines3 BasePolicy
            ``model.policy``.

        Returns
        -------
        MLPActor

        Raises
        ------
        TypeError
            If the policy is not one of those with a flat Box observation, a
            Box action, SB3's ``FlattenExtractor`` and plain ``Linear``/``ReLU``/``Tanh`` layers.
        """
        import torch
        from gymnasium import spaces

        name = type(policy).__name__
        if not isinstance(policy.action_space, spaces.Box) or not isinstance(policy.observation_space, spaces.Box):
            raise TypeError(f"{name}: MLPActor needs Box observation and action spaces")
        if len(policy.observation_space.shape) != 1:
            raise TypeError(f"{name}: MLPActor needs a flat observation, got shape {policy.observation_space.shape}")
        if hasattr(policy, "actor_state"):  # SBX: flax parameters
            return cls._from_sbx(policy)
        from stable_baselines3.common.torch_layers import FlattenExtractor

        if getattr(policy, "use_sde", False):
            raise TypeError(f"{name}: MLPActor does not reproduce gSDE policies")
        actor = getattr(policy, "actor", None)
        if actor is not None and hasattr(actor, "latent_pi"):  # SAC
            modules, extractor, squash = [*actor.latent_pi, actor.mu], actor.features_extractor, True
        elif actor is not None and hasattr(actor, "mu"):  # TD3: its mu ends with Tanh
            modules, extractor, squash = list(actor.mu), actor.features_extractor, False
        elif hasattr(policy, "mlp_extractor") and hasattr(policy, "action_net"):  # PPO, A2C
            if type(policy.action_dist).__name__ != "DiagGaussianDistribution":
                raise TypeError(f"{name}: MLPActor reproduces a diagonal Gaussian, not {type(policy.action_dist).__name__}")
            modules, extractor, squash = (
                [*policy.mlp_extractor.policy_net, policy.action_net],
                policy.pi_features_extractor,
                False,
            )
        else:
            raise TypeError(f"{name}: not a SAC, TD3 or PPO policy MLPActor can read")
        if not isinstance(extractor, FlattenExtractor):
            raise TypeError(f"{name}: MLPActor needs SB3's FlattenExtractor, got {type(extractor).__name__}")
        layers: list[tuple[Any, Any, str]] = []
        for module in modules:
            kind = type(module).__name__
            if isinstance(module, torch.nn.Linear):
                bias = module.bias if module.bias is not None else torch.zeros(module.out_features)
                layers.append((module.weight.detach(), bias.detach(), "Identity"))
            elif kind in _NUMPY_ACTIVATIONS and layers and layers[-1][2] == "Identity":
                layers[-1] = (layers[-1][0], layers[-1][1], kind)
            else:
                raise TypeError(f"{name}: MLPActor reproduces Linear, ReLU and Tanh layers, not {kind}")
        return cls(layers, squash, bool(policy.squash_output), policy.action_space.low, policy.action_space.high)

    @classmethod
    def _from_sbx(cls, policy: Any) -> MLPActor:
        """The actor of an SBX ``SACPolicy`` or ``TQCPolicy``: flax Dense layers, their deterministic action ``tanh(mean)``."""
        import torch

        name = type(policy).__name__
        if type(policy.actor).__name__ != "SquashedGaussianActor":
            raise TypeError(f"{name}: MLPActor reads SBX's SquashedGaussianActor, not {type(policy.actor).__name__}")
        # By name: a loaded model's activation is an unpickled copy of jax.nn.relu, not the object itself.
        activation = {"relu": "ReLU", "tanh": "Tanh"}.get(getattr(policy.activation_fn, "__name__", ""))
        if activation is None:
            raise TypeError(f"{name}: MLPActor reproduces ReLU and Tanh activations, not {policy.activation_fn}")
        params = policy.actor_state.params["params"]
        dense = [params[f"Dense_{i}"] for i in range(len(params))]
        if len(dense) != len(params) or len(dense) < 2:
            raise TypeError(f"{name}: MLPActor needs Dense_0..Dense_n layers, got {sorted(params)}")
        # The hidden layers, then the mean's layer (the last one is the log std's, which a deterministic action skips).
        layers = [
            (torch.from_numpy(np.asarray(d["kernel"], np.float32).T.copy()), torch.from_numpy(np.array(d["bias"], np.float32)), kind)
            for d, kind in zip(dense[:-1], [activation] * (len(dense) - 2) + ["Identity"])
        ]  # fmt: skip
        return cls(layers, True, bool(policy.squash_output), policy.action_space.low, policy.action_space.high)

    def torch(self, observation: NDArray[np.float32]) -> NDArray[np.float32]:
        """Actions of a batch of (normalized) float32 observations, equal to SB3's ``predict`` bit for bit.

        Parameters
        ----------
        observation : ndarray of float32, shape (n, obs_dim)

        Returns
        -------
        ndarray of float32, shape (n, n_actions)
        """
        torch, functional = self._torch
        # In place on each layer's fresh output (never on the input, which shares the caller's memory);
        # inference_mode dispatches less than no_grad. The kernels, hence the numbers, are SB3's.
        activations = {"ReLU": torch.Tensor.relu_, "Tanh": torch.Tensor.tanh_, "Identity": lambda z: z}
        with torch.inference_mode():
            z = torch.from_numpy(np.ascontiguousarray(observation, dtype=np.float32))
            for weight, bias, kind in self.layers:
                z = activations[kind](functional.linear(z, weight, bias))
            if self.squash:
                z = z.tanh_()
            return self._finish(z.numpy())

    def numpy(self, observation: NDArray[Any]) -> NDArray[np.float32]:
        """The same forward in float64 numpy (no torch call); equal to :meth:`torch` to float32 rounding.

        Parameters
        ----------
        observation : ndarray, shape (n, obs_dim)

        Returns
        -------
        ndarray of float32, shape (n, n_actions)
        """
        z = np.asarray(observation, dtype=np.float64)
        for weight, bias, kind in self._numpy:
            z = _NUMPY_ACTIVATIONS[kind](z @ weight + bias)
        if self.squash:
            z = np.tanh(z)
        return self._finish(z.astype(np.float32))

    def _finish(self, action: NDArray[np.float32]) -> NDArray[np.float32]:
        # SB3's predict: a squashing policy's [-1, 1] is rescaled onto the space (unscale_action), any other clipped.
        if self.rescale:
            return self.low + (0.5 * (action + 1.0) * self._span)
        return np.clip(action, self.low, self.high)


@dataclass(frozen=True)
class ObservationStats:
    """VecNormalize's observation statistics as plain arrays: what an agent needs to see observations as it learned them.

    Written by ``train.py`` as ``vecnormalize.npz`` beside ``vecnormalize.pkl``
    (:meth:`save`) and read without pickle (:meth:`load`): a shared agent's
    statistics are then data, not code.

    Parameters
    ----------
    mean, var : ndarray
        The running mean and variance of the observations.
    epsilon : float
        Added to the variance.
    clip_obs : float
        The normalized observation's bound.
    """

    mean: NDArray[np.float64]
    var: NDArray[np.float64]
    epsilon: float
    clip_obs: float

    @classmethod
    def of(cls, normalizer: VecNormalize) -> ObservationStats:
        """The statistics of a VecNormalize (its ``obs_rms``).

        Parameters
        ----------
        normalizer : VecNormalize

        Returns
        -------
        ObservationStats

        Raises
        ------
        TypeError
            For the statistics of a dict observation space.
        """
        stats = normalizer.obs_rms
        if isinstance(stats, dict):
            raise TypeError(f"SB3Policy takes Box observations; these statistics are for a dict space ({sorted(stats)})")
        return cls(
            np.asarray(stats.mean, np.float64),
            np.asarray(stats.var, np.float64),
            float(normalizer.epsilon),
            float(normalizer.clip_obs),
        )

    def save(self, path: str | Path) -> None:
        """Write them as an ``.npz`` of plain arrays.

        Parameters
        ----------
        path : str or Path
        """
        with open(path, "wb") as stream:
            np.savez(stream, mean=self.mean, var=self.var, epsilon=self.epsilon, clip_obs=self.clip_obs)

    @classmethod
    def load(cls, path: str | Path) -> ObservationStats:
        """Read an ``.npz`` of :meth:`save` (``allow_pickle=False``: no code runs).

        Parameters
        ----------
        path : str or Path

        Returns
        -------
        ObservationStats

        Raises
        ------
        ValueError
            If the file lacks a field, is not an npz, or holds NaN or inf.
        """
        try:
            with np.load(path, allow_pickle=False) as data:
                stats = cls(
                    data["mean"].astype(np.float64),
                    data["var"].astype(np.float64),
                    float(data["epsilon"]),
                    float(data["clip_obs"]),
                )
        except Exception as err:
            raise ValueError(f"cannot read the observation statistics {path}: {type(err).__name__}: {err}") from None
        if not stats.finite:
            raise ValueError(f"the observation statistics {path} hold NaN or inf; the agent's observations cannot be normalized")
        return stats

    @property
    def finite(self) -> bool:
        """Whether the mean and variance hold no NaN or inf."""
        return bool(np.all(np.isfinite(self.mean)) and np.all(np.isfinite(self.var)))


# SB3 pickles these (schedules: functions) into a model's zip; evaluation needs none, so they are not unpickled.
_UNUSED_OBJECTS = {
    "learning_rate": 0.0,
    "lr_schedule": lambda _: 0.0,
    "clip_range": lambda _: 0.0,
    "clip_range_vf": None,
    "exploration_schedule": lambda _: 0.0,
}


def locate_agent(path: str | Path) -> tuple[Path, Path, Path, dict[str, Any]]:
    """An agent's model file, its normalization files (plain, pickled; either may be missing) and what is known of it.

    Parameters
    ----------
    path : str or Path
        A train.py or rl-zoo3 run folder, or a model zip.

    Returns
    -------
    model : Path
    plain, pickled : Path
        Where its ``vecnormalize.npz`` and ``vecnormalize.pkl`` are (if they exist).
    info : dict
        train.py's ``args.json``, or the env and algorithm an rl-zoo3 run's folders name.

    Raises
    ------
    FileNotFoundError
        If there is no model file.

    Notes
    -----
    A train.py run folder or zip: ``model.zip`` with ``vecnormalize.npz`` / ``.pkl`` and ``args.json`` beside it
    (a checkpoint's or ``last_model.zip``'s own prefix). An rl-zoo3 run folder: its params subfolder (the one holding
    ``config.yml``) names the env and holds ``vecnormalize.pkl``; the folder above the run names the algorithm.
    """
    path = Path(path)
    if path.is_dir() and not (path / "model.zip").is_file():
        params = sorted(child for child in path.iterdir() if (child / "config.yml").is_file())
        if len(params) == 1:
            env = params[0].name
            best = path / "best_model.zip"
            model_path = best if best.is_file() else path / f"{env}.zip"
            if not model_path.is_file():
                raise FileNotFoundError(f"the rl-zoo3 run {path} holds neither best_model.zip nor {env}.zip")
            info: dict[str, Any] = {"env": env, "source": "rl-zoo3"}
            if path.parent.name in ALGORITHMS:
                info["algo"] = path.parent.name
            pickled = params[0] / "vecnormalize.pkl"
            return model_path, pickled.with_suffix(".npz"), pickled, info
    model_path = path / "model.zip" if path.is_dir() else path
    if not model_path.is_file():
        raise FileNotFoundError(
            f"no SB3 model at {model_path}; train one with `python train.py --env PAM-v0 --algo sac --output {path}`"
            " (or point at an rl-zoo3 run folder, logs/<algo>/<env>_<n>)"
        )
    folder = model_path.parent
    info = json.loads((folder / "args.json").read_text()) if (folder / "args.json").is_file() else {}
    stem = model_path.stem.removesuffix("model")
    return model_path, folder / f"{stem}vecnormalize.npz", folder / f"{stem}vecnormalize.pkl", info


def _weights(policy: Any) -> list[tuple[str, NDArray[Any]]]:
    """A policy's named weights as arrays: SB3's torch state dict, or an SBX policy's flax parameters."""
    if hasattr(policy, "actor_state"):
        import jax

        states = {"actor": policy.actor_state, "critic": getattr(policy, "qf_state", None)}
        return [
            (
                ".".join([owner, *(str(getattr(key, "key", key)) for key in path if getattr(key, "key", key) != "params")]),
                np.asarray(leaf),
            )
            for owner, state in states.items()
            if state is not None
            for path, leaf in jax.tree_util.tree_leaves_with_path(state.params)
        ]
    return [(name, tensor.detach().cpu().numpy()) for name, tensor in policy.state_dict().items()]


class SB3Policy:
    """An SB3 model plus the VecNormalize statistics it was trained with; takes raw env observations.

    The model is put in evaluation mode once, here. Each deterministic
    :meth:`predict` normalizes with the frozen statistics (VecNormalize's
    arithmetic, in numpy) and runs the actor's forward through
    :class:`MLPActor`: ``forward="torch"`` (the default) gives SB3's action
    bit for bit in a tenth of ``model.predict``'s time, ``"numpy"`` the float64
    forward without torch. A model :class:`MLPActor` cannot read (another
    architecture, gSDE, a recurrent policy), a stochastic ``predict`` and
    ``forward="sb3"`` go through SB3's own ``model.predict``.

    Parameters
    ----------
    model : stable_baselines3 BaseAlgorithm
        The trained model.
    normalizer : VecNormalize or ObservationStats, optional
        Its observation statistics; observations are normalized with them before the actor.
    info : dict, optional
        What ``train.py`` recorded (``args.json``): env, algorithm, preview, ...
    forward : {"torch", "numpy", "sb3"}
        How a deterministic action is computed (see above).

    Attributes
    ----------
    diagnostics : list of SolveInfo
        After each :meth:`predict`, one per env (the wall time split evenly).
    actor : MLPActor or None
        The forward in use; None when ``model.predict`` answers.
    observation_size : int
        Length of one observation.

    Raises
    ------
    ValueError
        For an unknown ``forward``.
    TypeError
        For ``forward="numpy"`` on a model :class:`MLPActor` cannot read.
    """

    def __init__(
        self,
        model: BaseAlgorithm,
        normalizer: VecNormalize | ObservationStats | None = None,
        info: dict[str, Any] | None = None,
        *,
        forward: str = "torch",
    ) -> None:
        if forward not in ("torch", "numpy", "sb3"):
            raise ValueError(f"`forward` must be 'torch', 'numpy' or 'sb3', got {forward!r}")
        self.model, self.normalizer, self.info, self.forward = model, normalizer, dict(info or {}), forward
        self.diagnostics: list[SolveInfo] = []
        policy = model.policy
        # SB3's predict sets evaluation mode on every call, a recursive walk costing more than the forward.
        policy.set_training_mode(False)
        self.observation_size = int(np.prod(model.observation_space.shape or ()))
        self.actor: MLPActor | None = None
        if forward != "sb3":
            try:
                self.actor = MLPActor.from_policy(policy)
            except TypeError:
                if forward == "numpy":
                    raise
        self._recurrent = hasattr(policy, "lstm_actor")  # sb3-contrib's RecurrentPPO: keep SB3's predict
        self._scale: tuple[NDArray[np.float64], NDArray[np.float64], float] | None = None
        stats = None
        if isinstance(normalizer, ObservationStats):
            stats = normalizer
        elif normalizer is not None and normalizer.norm_obs:
            stats = ObservationStats.of(normalizer)
        if stats is not None:
            self._scale = (stats.mean, np.sqrt(stats.var + stats.epsilon), stats.clip_obs)

    @classmethod
    def load(cls, path: str | Path, *, device: str = "cpu", forward: str = "torch") -> SB3Policy:
        """Load an agent: ``model.zip`` and, beside it, ``vecnormalize.pkl`` and ``args.json`` when present.

        An rl-zoo3 run folder (``logs/<algo>/<env>_<n>``) works too: its
        ``best_model.zip`` (the final ``<env>.zip`` without one) and the
        ``<env>/vecnormalize.pkl`` the zoo keeps beside its config, so the
        agent sees observations normalized as it learned them.

        Parameters
        ----------
        path : str or Path
            A run folder of train.py or rl-zoo3, or a zip's path.
        device : str
            Torch device.
        forward : {"torch", "numpy", "sb3"}
            See :class:`SB3Policy`.

        Returns
        -------
        SB3Policy

        Raises
        ------
        FileNotFoundError
            If there is no model file.
        ValueError
            If a file cannot be read as what it should be (corrupt or from another program), holds NaN or inf,
            or is not the file the agent's manifest (``model.json``, :func:`~controllers.saved.save_agent`) recorded.
        """
        path = Path(path)
        model_path, plain, pickled, info = locate_agent(path)
        if model_path.name.endswith("model.zip"):  # train.py's model.zip, last_model.zip: their manifest checks the pair
            check_agent(model_path.parent, model_path.name.removesuffix("model.zip"))
        # A bare zip is tried with SB3's (an SBX agent is loaded through the args.json beside it).
        names = [info["algo"]] if info.get("algo") in ALGORITHMS else ["ppo", "sac", "td3"]
        errors = []
        model = None
        for name in names:
            algorithm = algorithm_class(name)  # raises naming the rl extra where SB3 is missing
            try:
                model = algorithm.load(model_path, device=device, custom_objects=_UNUSED_OBJECTS)
                info.setdefault("algo", name)
                break
            except Exception as err:  # a wrong algorithm or a corrupt zip; SB3 raises many kinds
                errors.append(f"{name}: {type(err).__name__}: {err}")
        if model is None:
            raise ValueError(f"cannot load {model_path} as an SB3 {'/'.join(names)} model ({'; '.join(errors)})")
        broken = [name for name, tensor in _weights(model.policy) if not bool(np.isfinite(tensor).all())]
        if broken:
            raise ValueError(
                f"{model_path} holds NaN or inf weights in {broken[:5]}; it cannot act (retrain or use another checkpoint)"
            )
        normalizer: VecNormalize | ObservationStats | None = None
        if plain.is_file():  # plain arrays: nothing is unpickled
            normalizer = ObservationStats.load(plain)
        elif pickled.is_file():
            try:
                with open(pickled, "rb") as stream:
                    loaded: VecNormalize = pickle.load(stream)  # code: the README says which files of an agent run it
            except Exception as err:
                raise ValueError(f"cannot read the VecNormalize statistics {pickled}: {err}") from err
            # Frozen statistics: evaluation must not move the normalization the agent was trained with.
            loaded.training = False
            normalizer = loaded
            # Dict statistics pass here: SB3Policy refuses them with its own message.
            if not isinstance(getattr(loaded, "obs_rms", {}), dict) and not ObservationStats.of(loaded).finite:
                raise ValueError(
                    f"the VecNormalize statistics {pickled} hold NaN or inf; the agent's observations cannot be normalized"
                )
        return cls(model, normalizer, info, forward=forward)

    def normalize(self, observation: NDArray[Any]) -> NDArray[np.float32]:
        """The observation as the actor sees it: VecNormalize's ``normalize_obs`` with the frozen statistics.

        Parameters
        ----------
        observation : ndarray of float32

        Returns
        -------
        ndarray of float32
        """
        if self._scale is None:
            return observation
        mean, std, clip = self._scale
        # VecNormalize's np.clip, as minimum(maximum()): equal for finite values (predict refuses others), 3x faster.
        return np.minimum(np.maximum((observation - mean) / std, -clip), clip).astype(np.float32)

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
        action : ndarray of float32
        state : object

        Raises
        ------
        TypeError
            For a dict observation (pam_envs observations are a Box).
        ValueError
            For an observation of the wrong size, an empty batch, or one with NaN or inf.
        """
        if isinstance(observation, dict):
            raise TypeError(f"SB3Policy takes a pam_envs Box observation, got a dict with keys {sorted(observation)}")
        began = time.perf_counter()
        obs = np.asarray(observation, dtype=np.float32)
        batch = obs.reshape(1, -1) if obs.ndim == 1 else obs
        if obs.ndim not in (1, 2) or batch.shape[1] != self.observation_size or batch.shape[0] == 0:
            raise ValueError(
                f"observation must have shape ({self.observation_size},) or (n_envs, {self.observation_size}) with n_envs >= 1, "
                f"got {obs.shape}; pass the env's raw observation (not VecNormalize's)"
            )
        if not math.isfinite(np.add.reduce(batch, axis=None, dtype=np.float64)):
            raise ValueError(f"observation must be finite, got {obs.tolist()}")
        normalized = self.normalize(batch)
        if not deterministic or self._recurrent or self.actor is None:
            starts = None if episode_start is None else np.asarray(episode_start)
            single = normalized if obs.ndim == 2 else normalized[0]
            action, state = self.model.predict(single, state=state, episode_start=starts, deterministic=deterministic)
        else:
            action = self.actor.numpy(normalized) if self.forward == "numpy" else self.actor.torch(normalized)
            action = action if obs.ndim == 2 else action[0]
        n = batch.shape[0]
        self.diagnostics = [
            {"solve_time": (time.perf_counter() - began) / n, "status": "policy", "iterations": 0, "fallback": None}
        ] * n
        return action, state
