"""Koopman MPC: EDMD with control (thin-plate RBF lifting) and a condensed linear MPC on the lifted model."""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers._base import LinearPolicy, env_model, weight_matrix
from controllers.mpc import (
    OSQP_SETTINGS,
    QP,
    SOLVERS,
    _DAQPSolver,
    _OSQPSolver,
    _Rows,
    check_horizons,
    hold_pattern,
    move_differences,
    preset_horizons,
)

__all__ = ["KoopmanMPCPolicy", "KoopmanModel", "ThinPlateLifting", "delay_windows", "edmdc", "random_input_trajectories"]


def edmdc(lifted: ArrayLike, inputs: ArrayLike, lifted_next: ArrayLike, ridge: float = 0.0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """EDMD with control: the least-squares ``(A, B)`` with ``z_{k+1} ~ A z_k + B u_k`` over samples in rows.

    One least-squares solve, ``[A B] = Z+ [Z; U]^+``, optionally Tikhonov-regularized
    (``ridge`` times the squared largest singular value of ``[Z U]``).

    Raises
    ------
    ValueError
        On mismatched or non-finite arrays, fewer samples than unknowns per row
        (``n_lifted + n_inputs``), or rank-deficient data (a lifted coordinate
        or input that never varies independently) without ``ridge``.
    """
    z, u, z_next = (np.atleast_2d(np.asarray(v, dtype=np.float64)) for v in (lifted, inputs, lifted_next))
    if u.shape[0] == 1 and z.shape[0] != 1:
        u = u.T
    if not (z.shape[0] == u.shape[0] == z_next.shape[0]) or z.shape[1] != z_next.shape[1]:
        raise ValueError(f"lifted {z.shape}, inputs {u.shape} and lifted_next {z_next.shape} must be (samples, n) with one row per sample")
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(u)) and np.all(np.isfinite(z_next))):
        raise ValueError("EDMDc data must be finite")
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"`ridge` must be a finite number >= 0, got {ridge}")
    n_samples, n_lifted = z.shape
    regressors = np.hstack([z, u])
    unknowns = regressors.shape[1]
    if n_samples < unknowns:
        raise ValueError(f"too little data for EDMDc: {n_samples} samples for {unknowns} unknowns per row ({n_lifted} lifted + {u.shape[1]} inputs); collect more steps or use fewer centers")
    singular = np.linalg.svd(regressors, compute_uv=False)
    if ridge == 0.0:
        rank = int(np.sum(singular > singular[0] * max(regressors.shape) * np.finfo(float).eps))
        if rank < unknowns:
            raise ValueError(
                f"rank-deficient EDMDc data: [lifted, inputs] has rank {rank} < {unknowns}; excite every input and state "
                "(random inputs over the whole range), drop duplicate centers, or pass ridge > 0"
            )
        solution = np.linalg.lstsq(regressors, z_next, rcond=None)[0]
    else:
        damping = ridge * singular[0] ** 2
        solution = np.linalg.solve(regressors.T @ regressors + damping * np.eye(unknowns), regressors.T @ z_next)
    return solution[:n_lifted].T, solution[n_lifted:].T


def delay_windows(states: ArrayLike, inputs: ArrayLike, delays: int) -> NDArray[np.float64]:
    """Rows ``[x_k, x_{k-1}, ..., x_{k-d}, u_{k-1}, ..., u_{k-d}]`` for ``k = d .. n-1`` of one trajectory."""
    x, u = np.asarray(states, dtype=np.float64), np.asarray(inputs, dtype=np.float64).reshape(len(states), -1)
    n = x.shape[0]
    parts = [x[delays - i : n - i] for i in range(delays + 1)] + [u[delays - i : n - i] for i in range(1, delays + 1)]
    return np.hstack(parts)


@dataclass(frozen=True, eq=False)
class ThinPlateLifting:
    """``psi(w) = [x, phi_1(w), ..., phi_N(w), 1]`` with ``phi_j = r^2 log r`` and ``r = |(w - c_j) / scale|``.

    ``w`` is the (possibly delay-embedded) window, ``x`` its first ``n_states`` entries.
    """

    centers: NDArray[np.float64]
    shift: NDArray[np.float64]
    scale: NDArray[np.float64]
    n_states: int

    @property
    def size(self) -> int:
        return self.n_states + self.centers.shape[0] + 1

    def __call__(self, window: ArrayLike) -> NDArray[np.float64]:
        """Lift one window ``(n_window,)`` or a batch ``(n, n_window)``."""
        w = np.asarray(window, dtype=np.float64)
        batch = np.atleast_2d(w)
        normalized = (batch - self.shift) / self.scale
        squared = np.maximum(((normalized[:, None, :] - self.centers[None, :, :]) ** 2).sum(axis=2), 1e-300)
        rbf = 0.5 * squared * np.log(squared)  # r^2 log r = r^2 log(r^2) / 2
        lifted = np.hstack([batch[:, : self.n_states], rbf, np.ones((batch.shape[0], 1))])
        return lifted[0] if w.ndim == 1 else lifted


@dataclass(frozen=True, eq=False)
class KoopmanModel:
    """A lifted linear model ``z+ = A z + B u``, ``z = psi(window)``, ``x = z[:n_states]``.

    Attributes
    ----------
    a, b : ndarray
        Lifted dynamics.
    lifting : ThinPlateLifting
    delays : int
        Past states and inputs in the window (0: the current state alone).
    dt : float
        Sample time [s].
    """

    a: NDArray[np.float64]
    b: NDArray[np.float64]
    lifting: ThinPlateLifting
    delays: int
    dt: float

    @property
    def n_states(self) -> int:
        return self.lifting.n_states

    @classmethod
    def fit(
        cls,
        trajectories: list[tuple[ArrayLike, ArrayLike]],
        dt: float,
        *,
        n_centers: int = 40,
        delays: int = 0,
        ridge: float = 0.0,
        seed: int = 0,
    ) -> KoopmanModel:
        """Fit on trajectories ``(states (n+1, n_x), inputs (n, n_u))`` (``inputs[k]`` moves ``states[k]`` to ``states[k+1]``).

        Centers: k-means of the normalized windows (``scipy.cluster.vq.kmeans2``).

        Raises
        ------
        ValueError
            As :func:`edmdc`, or if no trajectory is longer than ``delays`` steps.
        """
        from scipy.cluster.vq import kmeans2

        if isinstance(delays, bool) or not isinstance(delays, (int, np.integer)) or delays < 0:
            raise ValueError(f"`delays` must be an integer >= 0, got {delays!r}")
        if isinstance(n_centers, bool) or not isinstance(n_centers, (int, np.integer)) or n_centers < 0:
            raise ValueError(f"`n_centers` must be an integer >= 0, got {n_centers!r}")
        windows, next_windows, moves = [], [], []
        n_states = None
        for states, inputs in trajectories:
            x, u = np.asarray(states, dtype=np.float64), np.asarray(inputs, dtype=np.float64)
            u = u.reshape(u.shape[0], -1) if u.ndim else u.reshape(1, 1)
            if x.ndim != 2 or x.shape[0] != u.shape[0] + 1:
                raise ValueError(f"a trajectory needs one more state than inputs, got {x.shape[0]} states and {u.shape[0]} inputs")
            n_states = x.shape[1]
            if x.shape[0] <= delays + 1:
                continue
            # Windows at k = d .. n: u padded with its last value so that window k+1 exists for the last move.
            padded = np.vstack([u, u[-1:]])
            w = delay_windows(x, padded, delays)
            windows.append(w[:-1])
            next_windows.append(w[1:])
            moves.append(u[delays:])
        if not windows:
            raise ValueError(f"too little data for EDMDc: no trajectory is longer than the {delays} delays")
        w, w_next, u = np.vstack(windows), np.vstack(next_windows), np.vstack(moves)
        shift = w.mean(axis=0)
        scale = np.where(w.std(axis=0) > 0, w.std(axis=0), 1.0)
        if n_centers:
            if w.shape[0] < n_centers:
                raise ValueError(f"too little data for EDMDc: {w.shape[0]} samples for {n_centers} centers")
            centers, _ = kmeans2((w - shift) / scale, n_centers, seed=seed, minit="++")
        else:
            centers = np.zeros((0, w.shape[1]))
        lifting = ThinPlateLifting(centers, shift, scale, int(n_states))
        a, b = edmdc(lifting(w), u, lifting(w_next), ridge=ridge)
        return cls(a, b, lifting, int(delays), float(dt))

    def lift(self, window: ArrayLike) -> NDArray[np.float64]:
        return self.lifting(window)

    def predict(self, window: ArrayLike, inputs: ArrayLike) -> NDArray[np.float64]:
        """States ``x_1 .. x_n`` predicted from one window under ``inputs (n, n_u)``."""
        z = self.lift(window)
        out = []
        for u in np.asarray(inputs, dtype=np.float64).reshape(-1, self.b.shape[1]):
            z = self.a @ z + self.b @ u
            out.append(z[: self.n_states])
        return np.array(out)

    def save(self, path: str | Path) -> Path:
        """Write a ``.npz`` (a few tens of KB)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        lifting = self.lifting
        np.savez(path, a=self.a, b=self.b, centers=lifting.centers, shift=lifting.shift, scale=lifting.scale, n_states=lifting.n_states, delays=self.delays, dt=self.dt)
        return path

    @classmethod
    def load(cls, path: str | Path) -> KoopmanModel:
        """Read a model written by :meth:`save`.

        Raises
        ------
        FileNotFoundError
            Naming the path and the fitting command.
        ValueError
            If the file lacks a field or is not an npz.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no Koopman model at {path}; fit one with `python fit_koopman.py --output {path}`")
        try:
            with np.load(path) as data:
                fields = {k: data[k] for k in data.files}
        except Exception as error:
            raise ValueError(f"cannot read {path} as a Koopman model (.npz of fit_koopman.py): {error}") from None
        missing = {"a", "b", "centers", "shift", "scale", "n_states", "delays", "dt"} - set(fields)
        if missing:
            raise ValueError(f"{path} lacks {sorted(missing)}; it was not written by KoopmanModel.save")
        lifting = ThinPlateLifting(fields["centers"], fields["shift"], fields["scale"], int(fields["n_states"]))
        return cls(fields["a"], fields["b"], lifting, int(fields["delays"]), float(fields["dt"]))


class KoopmanMPCPolicy(LinearPolicy):
    """Condensed linear MPC on a lifted Koopman model, with SB3's ``predict``.

    Each step lifts the observed window, ``z_0 = psi(x_k, ...)``, and solves,
    with ``y = C x = C z[:n_x]`` and moves ``u_0 .. u_{m-1}`` held after m::

        min  sum_{i=1..p} |y_i - r_{k+i}|_Q^2 + sum_{j<m} |u_j - u_{j-1}|_{R_delta}^2
        s.t. z_{i+1} = A z_i + B u_i,  u_min <= u_j <= u_max,  |u_j - u_{j-1}| <= rate dt,
             x_min <= z_i[:n_x] <= x_max   (hard; dropped on a failed solve)

    The predictions are linear in ``z_0`` and the moves, so ``z_0`` enters
    only the linear cost and the bounds: the QP has the m moves as variables,
    is set up once, and each step updates its vectors (as :class:`MPCPolicy`).
    There is no input-level weight: the move weight and the lifted model's
    own steady state decide the input, so tracking is offset-free as far as
    the model is right. A failed solve never crashes an episode: the QP
    without state bounds, then the previous input held.

    Parameters
    ----------
    plant, limits, observation_layout
        As :class:`~controllers._base.LinearPolicy` (the plant gives sizes and ``C``).
    model : KoopmanModel
    horizon, control_horizon : int
    q : array_like
        Output-error weight (per output): 1e6 per m^2, 1 per mm, as the PAM presets' contraction weight.
    r_delta : array_like
        Move weight (per input): 0.04 per V^2, a 5 V move costing as much as a
        1 mm error. Lower tracks closer and moves the valve more: on
        PAMNonlinear-v0's EMG episodes (seeds 100-102) 0.1 / 0.04 / 0.01 / 0.004
        gave 3.8 / 3.5 / 3.2 / 3.0 % NRMSE at a mean |du/dt| of 73 / 85 / 98 / 109
        V/s, against 60 V/s for the linear MPCs.
    solver : {"osqp", "daqp"}
    """

    def __init__(
        self,
        plant: Any,
        limits: Any,
        observation_layout: Mapping[str, slice],
        *,
        model: KoopmanModel,
        horizon: int = 10,
        control_horizon: int = 3,
        q: ArrayLike = 1e6,
        r_delta: ArrayLike = 0.04,
        solver: str = "osqp",
        solver_settings: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(plant, limits, observation_layout)
        if self._outputs_only:
            raise ValueError("KoopmanMPCPolicy lifts the measured state: make the env with observe='state'")
        if model.n_states != plant.n_states or model.b.shape[1] != plant.n_inputs:
            raise ValueError(f"the Koopman model has {model.n_states} states and {model.b.shape[1]} inputs, the env's plant {plant.n_states} and {plant.n_inputs}")
        if not np.isclose(model.dt, plant.dt):
            raise ValueError(f"the Koopman model was fitted at dt = {model.dt} s, the env steps at {plant.dt} s")
        check_horizons(horizon, control_horizon)
        if solver not in SOLVERS:
            raise ValueError(f"`solver` must be one of {list(SOLVERS)}, got {solver!r}")
        self.model, self.horizon, self.control_horizon, self.solver = model, int(horizon), int(control_horizon), solver
        self.q = weight_matrix(q, "q", plant.n_outputs, positive_definite=False)
        self.r_delta = weight_matrix(r_delta, "r_delta", plant.n_inputs, positive_definite=True)
        self.qp = self._build(state_bounds=True)
        self.relaxed_qp = self._build(state_bounds=False)
        if solver == "osqp":
            self._solver_class, defaults = _OSQPSolver, OSQP_SETTINGS
        else:
            self._solver_class, defaults = _DAQPSolver, {}
        self.solver_settings = {**defaults, **(solver_settings or {})}
        self._solvers: list[Any] = []
        self._relaxed_solvers: list[Any] = []
        self._windows: list[list[NDArray[np.float64]] | None] = []
        self.fallback_counts: dict[str, int] = {"relaxed": 0, "hold": 0}

    @classmethod
    def from_env(cls, env: Any, model: KoopmanModel | str | Path, **options: Any) -> KoopmanMPCPolicy:
        """Build from an env and a model (or the path of its ``.npz``); horizons default to the params'."""
        plant, limits, layout, params = env_model(env)
        if not isinstance(model, KoopmanModel):
            model = KoopmanModel.load(model)
        return cls(plant, limits, layout, model=model, **preset_horizons(params, options))

    def _build(self, state_bounds: bool) -> QP:
        """The QP in the moves normalized to [-1, 1], affine in ``theta = [z_0, u_prev, r_{k+1..k+P}]``."""
        model, plant, limits = self.model, self.plant, self.limits
        a, b = model.a, model.b
        nz, nu, ny, nx = a.shape[0], b.shape[1], plant.n_outputs, plant.n_states
        p, m, preview = self.horizon, self.control_horizon, self.reference_preview
        half = 0.5 * (limits.input_upper - limits.input_lower)
        centre = 0.5 * (limits.input_upper + limits.input_lower)
        select = np.zeros((nx, nz))
        select[:, :nx] = np.eye(nx)
        # Predicted states X_i = Phi_i z0 + sum_j Gamma_ij u_j (moves held after m).
        phi = np.zeros((p * nx, nz))
        gamma = np.zeros((p * nx, m * nu))
        power = np.eye(nz)
        impulses = []  # select A^d B for d = 0 .. p-1
        for d in range(p):
            impulses.append(select @ power @ b)
            power = a @ power
            phi[d * nx : (d + 1) * nx] = select @ power
        for i in range(p):
            for d in range(i + 1):  # u_{i-d} moves x_{i+1} through A^d B
                j = min(i - d, m - 1)
                gamma[i * nx : (i + 1) * nx, j * nu : (j + 1) * nu] += impulses[d]
        hb = np.kron(np.eye(m), np.diag(half))
        c1 = np.tile(centre, m)
        out = np.kron(np.eye(p), plant.c)  # Y = out X (D u ignored: the plants here have D = 0)
        q_bar = np.kron(np.eye(p), self.q)
        hold_r = np.kron(hold_pattern(p, preview), np.eye(ny))
        difference, first = move_differences(m, nu)
        rd_bar = np.kron(np.eye(m), self.r_delta)
        g = out @ gamma  # Y = out phi z0 + g U
        hessian = hb @ (g.T @ q_bar @ g + difference.T @ rd_bar @ difference) @ hb
        hessian = 0.5 * (hessian + hessian.T)
        n_theta = nz + nu + preview * ny
        linear_map = np.hstack([hb @ g.T @ q_bar @ out @ phi, -hb @ difference.T @ rd_bar @ first, -hb @ g.T @ q_bar @ hold_r])
        linear0 = hb @ (g.T @ q_bar @ g @ c1 + difference.T @ rd_bar @ first @ centre)
        rows = _Rows(m * nu)
        rows.add(np.eye(m * nu), np.full(m * nu, -1.0), np.zeros((m * nu, n_theta)), np.full(m * nu, 1.0), np.zeros((m * nu, n_theta)))
        rated = np.flatnonzero(np.isfinite(limits.input_rate))
        if rated.size:
            picks = np.concatenate([np.arange(j, m * nu, nu) for j in rated])
            step = np.tile(limits.input_rate * plant.dt, m)[picks]
            rate_map = np.zeros((picks.size, n_theta))
            rate_map[:, nz : nz + nu] = first[picks]
            offset = (first @ centre)[picks]
            rows.add((difference @ hb)[picks], -step - offset, rate_map, step - offset, rate_map)
        bounded = np.flatnonzero(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper)) if state_bounds else np.array([], dtype=int)
        if bounded.size:
            picks = np.concatenate([i * nx + bounded for i in range(p)])
            state_map = np.zeros((picks.size, n_theta))
            state_map[:, :nz] = -phi[picks]
            base = (gamma @ c1)[picks]
            rows.add((gamma @ hb)[picks], np.tile(limits.state_lower[bounded], p) - base, state_map, np.tile(limits.state_upper[bounded], p) - base, state_map)
        return rows.qp(hessian, linear0, linear_map, input_index=0, n_moves=m)

    def _grow(self, n: int) -> None:
        nominal = np.zeros(self.qp.n_parameters)
        nominal[: self.model.a.shape[0]] = self.model.lift(self.model.lifting.shift)
        while len(self._solvers) < n:
            self._solvers.append(self._solver_class(self.qp, self.solver_settings, nominal))
            self._relaxed_solvers.append(None)
            self._windows.append(None)
        self._nominal_parameters = nominal
        super()._grow(n)

    def _reset(self, index: int) -> None:
        self._windows[index] = None

    def window(self, index: int, x: NDArray[np.float64], u_prev: NDArray[np.float64]) -> NDArray[np.float64]:
        """The delay window of env ``index`` after observing ``x`` (and ``u_prev``, the input that led to it)."""
        delays = self.model.delays
        if delays == 0:
            return x
        history = self._windows[index]
        if history is None:  # at rest before the episode: the first state and input repeated
            history = [x] * (delays + 1) + [u_prev] * delays
        else:
            states, inputs = history[: delays + 1], history[delays + 1 :]
            history = [x, *states[:-1], u_prev, *inputs[:-1]]
        self._windows[index] = history
        return np.concatenate(history)

    def _action(self, index: int, observation: NDArray[np.float64]) -> tuple[NDArray[np.float64], dict[str, Any]]:
        start = time.perf_counter()
        x, u_prev, reference = self.split(observation)
        theta = np.concatenate([self.model.lift(self.window(index, x, u_prev)), u_prev, reference.ravel()])
        solution, status, iterations = self._solvers[index].solve(theta)
        fallback = None
        if solution is None:
            if self._relaxed_solvers[index] is None:
                self._relaxed_solvers[index] = self._solver_class(self.relaxed_qp, self.solver_settings, self._nominal_parameters)
            solution, status, more = self._relaxed_solvers[index].solve(theta)
            iterations += more
            fallback = "relaxed"
        if solution is None:
            fallback = "hold"
            action = self.to_action(u_prev)
        else:
            action = solution[: self.plant.n_inputs]
        if fallback is not None:
            self.fallback_counts[fallback] += 1
        return action, {"solve_time": time.perf_counter() - start, "status": status, "iterations": iterations, "fallback": fallback}


def random_input_trajectories(env: Any, episodes: int, seed: int = 0, hold: tuple[float, float] = (0.05, 1.0), progress: bool = False) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Excite an env with random piecewise-constant actions over the whole range; one ``(states, inputs)`` per episode.

    Each level is drawn uniformly in [-1, 1] and held a uniform ``hold`` time [s];
    ``states`` are ``info["state"]`` (true, noise-free), ``inputs`` the applied inputs.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"`episodes` must be an integer >= 1, got {episodes!r}")
    rng = np.random.default_rng(seed)
    core = env.unwrapped
    iterator: Any = range(episodes)
    if progress:
        from tqdm import tqdm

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
