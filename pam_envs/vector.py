"""The native batched env: N plants of one id in one numpy step, each sub-env equal to the single env bit for bit.

``gym.make_vec("PAM-v0", 64)`` builds a :class:`TrackingVectorEnv` (each id
registers one as its ``vector_entry_point``); ``vectorization_mode="sync"``
still gives Gymnasium's ``SyncVectorEnv`` of single envs.

Resets stay with the single env's own code: sub-env ``i`` is a
:class:`~pam_envs.tracking.TrackingEnv` that draws its episode (reference,
disturbance, perturbed plant, noise) and hands it over
(:meth:`~pam_envs.tracking.TrackingEnv.hand_over`); every step after that
runs here on arrays, with the single env's operations in its order
(:class:`~pam_envs.simulation.LinearStack`,
:class:`~pam_envs.muscle.MuscleStack`), so that observations,
rewards and infos equal the single env's with the same seed to the last bit
(tested for all three ids with every option on).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import ArrayLike, NDArray

from pam_envs._arithmetic import ARRAYS
from pam_envs.costs import step_info
from pam_envs.dc_motor import DCMotorEnv
from pam_envs.pam import PAMEnv
from pam_envs.pam_nonlinear import PAMNonlinearEnv
from pam_envs.tracking import TrackingEnv

__all__ = ["DCMotorVectorEnv", "PAMNonlinearVectorEnv", "PAMVectorEnv", "TrackingVectorEnv"]

INFO_MODES = ("full", "lean")


class TrackingVectorEnv(VectorEnv):
    """N sub-envs of one :class:`~pam_envs.tracking.TrackingEnv` class stepped together.

    Parameters
    ----------
    num_envs : int
        Number of sub-envs N.
    autoreset_mode : {"NextStep", "SameStep", "Disabled"} or AutoresetMode
        Gymnasium's autoreset modes. ``NextStep`` (the default, as
        ``SyncVectorEnv``): the step after an episode's end resets that
        sub-env (its action is ignored; reward 0; the info holds the reset's
        ``state``, ``output``, ``reference`` and ``time``). ``SameStep``: the
        sub-env resets within the step that ended its episode; the step's
        info describes the final step and ``info["final_obs"]`` holds its
        last observation. ``Disabled``: ``reset(options={"reset_mask": ...})``
        is the caller's job; stepping an ended sub-env raises.
    infos : {"full", "lean"}
        ``"full"``: every key of the single env's info as a batched array with
        Gymnasium's ``_key`` masks (``violations`` a dict of arrays).
        ``"lean"``: only what autoreset needs (``final_obs`` in ``SameStep``).
    **kwargs
        The single env's arguments (``reference``, ``parameter_spread``,
        ``measurement_noise``, ...), the same for every sub-env; each draws its
        own episode from its own seed.

    Raises
    ------
    ValueError
        For ``num_envs < 1``, an unknown mode, or ``render_mode`` (a batch has no picture).
    """

    env_class: ClassVar[type[TrackingEnv]]
    """The single env this batches."""

    def __init__(
        self,
        num_envs: int = 1,
        *,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        infos: str = "full",
        **kwargs: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"`num_envs` must be an integer >= 1, got {num_envs!r}")
        if infos not in INFO_MODES:
            raise ValueError(f"`infos` must be one of {list(INFO_MODES)}, got {infos!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            valid = [m.value for m in AutoresetMode]
            raise ValueError(f"`autoreset_mode` must be one of {valid}, got {autoreset_mode!r}") from None
        if kwargs.get("render_mode") is not None:
            raise ValueError("the batched env does not render; use gym.make(...) for one env with render_mode='rgb_array'")
        kwargs.pop("render_mode", None)
        self.num_envs = n = int(num_envs)
        self.envs = [self.env_class(**kwargs) for _ in range(n)]
        """The sub-envs: each draws its own episodes at reset (they do not step; this env does)."""
        first = self.envs[0]
        self.single_observation_space, self.single_action_space = first.observation_space, first.action_space
        self.observation_space = batch_space(first.observation_space, n)
        self.action_space = batch_space(first.action_space, n)
        self.metadata = {"autoreset_mode": mode, "render_modes": []}
        self.render_mode = None
        self.autoreset_mode, self.infos = mode, infos
        plant, limits = first.plant, first.limits
        self.plant, self.limits, self.observation_layout, self.params = plant, limits, first.observation_layout, first.params
        self.dt, self.episode_steps = first.dt, first.episode_steps
        self._nx, self._nu, self._ny, self._nw = plant.n_states, plant.n_inputs, plant.n_outputs, plant.n_disturbances
        self._preview = first.reference_preview
        self._observe = first.observe
        box = first.observation_space
        assert isinstance(box, spaces.Box)  # every TrackingEnv's
        low, high = box.low.astype(np.float64), box.high.astype(np.float64)
        measured = first.observation_layout[first.observe]
        self._measured_low, self._measured_high = low[measured], high[measured]
        self._u_low, self._u_half = limits.input_lower.copy(), 0.5 * (limits.input_upper - limits.input_lower)
        self._cost = first.step_cost  # the single env's scoring, on rows of the batch
        self._terminate = first.terminate_on_violation
        self._stack = type(first.simulated_params.simulator()).stack([e.simulated_params.simulator() for e in self.envs])
        length = first.episode_steps + self._preview + 1
        # Feature-major (one row per state or input, one column per sub-env): numpy's loops run along the batch.
        self._x = np.zeros((self._nx, n))
        self._u_prev = np.zeros((self._nu, n))
        self._k = np.full(n, first.episode_steps)
        self._reference = np.zeros((n, length * self._ny))
        self._disturbance = np.zeros((length, self._nw, n))
        self._noise: NDArray[np.float64] | None = None  # (steps, nx, N)
        self._done = np.ones(n, dtype=bool)
        self._started = False
        self._rows = np.arange(n)
        self._preview_index = np.arange(self._preview * self._ny)

    # ------------------------------------------------------------------ reset
    def _reset_one(
        self, index: int, seed: int | None, options: dict[str, Any] | None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        env = self.envs[index]
        obs, info = env.reset(seed=seed, options=options)
        data = env.hand_over()
        self._x[:, index], self._u_prev[:, index], self._k[index] = data.state, data.u_prev, 0
        self._reference[index] = data.reference.ravel()
        self._disturbance[:, :, index] = data.disturbance
        if data.noise is not None:
            if self._noise is None:
                self._noise = np.zeros((self.episode_steps, self._nx, self.num_envs))
            self._noise[:, :, index] = data.noise
        self._stack.set(index, data.simulator)
        self._done[index] = False
        return obs, info

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset every sub-env (or those of ``options["reset_mask"]``).

        Parameters
        ----------
        seed : int, list of int or None, optional
            An int seeds sub-env ``i`` with ``seed + i`` (as ``SyncVectorEnv``); a list gives one seed per sub-env.
        options : dict, optional
            The single env's reset options (``x0``, ``reference``) for every
            reset sub-env, and ``reset_mask`` (bool per sub-env) to reset only some.

        Returns
        -------
        observations : ndarray of float32, shape (N, obs_dim)
        infos : dict
            The reset infos, batched with ``_key`` masks.

        Raises
        ------
        ValueError
            For a seed list or mask of the wrong length.
        """
        n = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * n
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"`seed` must be an int or a list of {n} seeds, got {len(seeds)}")
        options = dict(options or {})
        mask = np.asarray(options.pop("reset_mask", np.ones(n, dtype=bool)), dtype=bool)
        if mask.shape != (n,):
            raise ValueError(f"`reset_mask` must have one bool per sub-env ({n}), got shape {mask.shape}")
        observations = self._observations()
        infos: dict[str, Any] = {}
        for index in np.flatnonzero(mask).tolist():
            obs, info = self._reset_one(index, seeds[index], options or None)
            observations[index] = obs
            infos = self._add_info(infos, info, index)
        self._started = True
        return observations, infos

    # ------------------------------------------------------------------ step
    def _observations(self) -> NDArray[np.float32]:
        x, k, ny = self._x, self._k, self._ny
        lockstep = bool(k[0] == k[-1]) and bool((k == k[0]).all())  # the usual case: slices, not gathers
        if self._noise is not None:
            if lockstep:
                x = x + self._noise[int(k[0]) - 1] if k[0] > 0 else x + 0.0
            else:
                rows = np.maximum(np.minimum(k, self.episode_steps) - 1, 0)
                x = x + np.where(k > 0, self._noise[rows, :, self._rows].T, 0.0)
        if self._observe == "output":
            x = self._stack.output(x, self._u_prev)
        nm, nu = x.shape[0], self._nu
        obs = np.empty((self.num_envs, nm + nu + self._preview * ny), dtype=np.float32)
        # The single env's clip into the observation space, as minimum(maximum()): equal, NaN included.
        obs[:, :nm] = np.minimum(np.maximum(x, self._measured_low[:, None]), self._measured_high[:, None]).T
        obs[:, nm : nm + nu] = self._u_prev.T
        if lockstep:
            start = (int(k[0]) + 1) * ny
            obs[:, nm + nu :] = self._reference[:, start : start + self._preview * ny]
        else:
            obs[:, nm + nu :] = self._reference[self._rows[:, None], ((k + 1) * ny)[:, None] + self._preview_index]
        return obs

    def step(
        self, actions: ArrayLike
    ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        """Step every sub-env (``NextStep`` autoreset: ended ones reset instead).

        Parameters
        ----------
        actions : array_like, shape (N, nu)
            Normalized actions in [-1, 1]; beyond it the actuators saturate.

        Returns
        -------
        observations, rewards, terminations, truncations, infos

        Raises
        ------
        ValueError
            For actions of the wrong shape or with NaN or inf.
        RuntimeError
            Before :meth:`reset`, or (``Disabled`` autoreset) stepping an ended sub-env.
        """
        if not self._started:
            raise RuntimeError("step() called before reset()")
        n, nu, nx, ny = self.num_envs, self._nu, self._nx, self._ny
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (n, nu):
            if a.shape == (n,) and nu == 1:
                a = a.reshape(n, 1)
            else:
                raise ValueError(f"actions must have shape ({n}, {nu}), got {a.shape}")
        a = a.T  # feature-major
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a).all(axis=0)).tolist()
            raise ValueError(f"actions must be finite; sub-envs {bad} got {a.T[bad].tolist()}")
        done = self._done
        any_done = bool(done.any())
        restart = done.copy() if any_done and self.autoreset_mode == AutoresetMode.NEXT_STEP else None
        if any_done and self.autoreset_mode == AutoresetMode.DISABLED:
            raise RuntimeError(f"sub-envs {np.flatnonzero(done).tolist()} ended; reset them (options={{'reset_mask': ...}})")
        k = self._k
        if any_done:
            k = np.minimum(k, self.episode_steps - 1)  # ended sub-envs compute a throwaway step
        lockstep = bool(k[0] == k[-1]) and bool((k == k[0]).all())
        clipped = np.minimum(np.maximum(a, -1.0), 1.0)
        saturated = (clipped != a).any(axis=0)
        u = self._u_low[:, None] + (clipped + 1.0) * self._u_half[:, None]
        u_prev = self._u_prev
        z = np.empty((nx + nu + self._nw + 1, n))
        z[:nx], z[nx : nx + nu], z[-1] = self._x, u, 1.0
        if lockstep:
            k0 = int(k[0])
            z[nx + nu : -1] = self._disturbance[k0]
            r = self._reference[:, (k0 + 1) * ny : (k0 + 2) * ny].T
        else:
            z[nx + nu : -1] = self._disturbance[k, :, self._rows].T
            r = self._reference[self._rows[:, None], ((k + 1) * ny)[:, None] + np.arange(ny)].T
        xy = self._stack.step(z)
        x, y = xy[:nx], xy[nx:]
        rewards, penalty, violations = self._cost.score(x, y, r, u, u_prev, ARRAYS)
        penalty = np.broadcast_to(penalty, (n,))  # 0.0 when nothing is constrained
        step_k = k + 1
        self._x, self._u_prev, self._k = x, u, step_k
        terminated = (penalty > 0.0) if self._terminate else np.zeros(n, dtype=bool)
        truncated = (step_k >= self.episode_steps) & ~terminated
        infos: dict[str, Any] = {}
        if self.infos == "full":
            requested = self._u_low[:, None] + (a + 1.0) * self._u_half[:, None]
            if lockstep:
                reference = self._reference[:, (k0 + 1) * ny : (k0 + 2) * ny].copy()  # an autoreset writes into infos
            else:
                reference = self._reference[self._rows[:, None], (step_k * ny)[:, None] + np.arange(ny)]
            infos = step_info(
                x.T, y.T, reference, u.T, np.where(saturated, requested, u).T, saturated, violations,
                z[nx + nu : -1].T, step_k * self.dt,
            )  # fmt: skip
        self._done = terminated | truncated
        observations = self._observations()
        if self.infos == "full":
            infos = self._with_masks(infos, np.ones(n, dtype=bool) if restart is None else ~restart)
        if restart is not None:
            rewards[restart], terminated[restart], truncated[restart] = 0.0, False, False
            self._done[restart] = False
            # The reset writes rows of these: the infos returned keep this step's values.
            self._x, self._u_prev = self._x.copy(), self._u_prev.copy()
            for index in np.flatnonzero(restart).tolist():
                obs, info = self._reset_one(index, None, None)
                observations[index] = obs
                if self.infos == "full":
                    infos = self._add_info(infos, info, index)
        if self.autoreset_mode == AutoresetMode.SAME_STEP and self._done.any():
            final, ended = np.full(n, None, dtype=object), self._done.copy()
            self._x, self._u_prev = self._x.copy(), self._u_prev.copy()
            for index in np.flatnonzero(ended).tolist():
                final[index] = observations[index].copy()
                observations[index] = self._reset_one(index, None, None)[0]
            infos["final_obs"], infos["_final_obs"] = final, ended
        return observations, rewards, terminated, truncated, infos

    def _with_masks(self, infos: dict[str, Any], mask: NDArray[np.bool_]) -> dict[str, Any]:
        # Gymnasium's `_key` masks; one array per key, as _add_info sets entries of a key's mask alone.
        out: dict[str, Any] = {}
        for key, value in infos.items():
            out[key] = self._with_masks(value, mask) if isinstance(value, dict) else value
            out[f"_{key}"] = mask.copy()
        return out

    def close_extras(self, **kwargs: Any) -> None:
        """Close the sub-envs.

        Parameters
        ----------
        **kwargs
            Unused (Gymnasium's signature).
        """
        for env in self.envs:
            env.close()


class DCMotorVectorEnv(TrackingVectorEnv):
    """``DCMotor-v0`` batched (its ``vector_entry_point``)."""

    env_class = DCMotorEnv


class PAMVectorEnv(TrackingVectorEnv):
    """``PAM-v0`` batched (its ``vector_entry_point``)."""

    env_class = PAMEnv


class PAMNonlinearVectorEnv(TrackingVectorEnv):
    """``PAMNonlinear-v0`` batched (its ``vector_entry_point``)."""

    env_class = PAMNonlinearEnv
