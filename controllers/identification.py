"""System identification for Koopman MPC: EDMD with control on a thin-plate RBF lifting (optionally delay-embedded)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["KoopmanModel", "ThinPlateLifting", "delay_windows", "edmdc"]


def edmdc(
    lifted: ArrayLike, inputs: ArrayLike, lifted_next: ArrayLike, ridge: float = 0.0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """EDMD with control: the least-squares ``(A, B)`` with ``z_{k+1} ~ A z_k + B u_k`` over samples in rows.

    One least-squares solve, ``[A B] = Z+ [Z; U]^+``, optionally Tikhonov-regularized
    (``ridge`` times the squared largest singular value of ``[Z U]``).

    Parameters
    ----------
    lifted : array_like, shape (n_samples, n_lifted)
        Lifted states ``z_k``, one per row.
    inputs : array_like, shape (n_samples, n_inputs)
        Inputs ``u_k``.
    lifted_next : array_like, shape (n_samples, n_lifted)
        Lifted successors ``z_{k+1}``.
    ridge : float
        Tikhonov regularization (0: plain least squares).

    Returns
    -------
    a : ndarray, shape (n_lifted, n_lifted)
    b : ndarray, shape (n_lifted, n_inputs)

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
        raise ValueError(
            f"lifted {z.shape}, inputs {u.shape} and lifted_next {z_next.shape} must be (samples, n) with one row per sample"
        )
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(u)) and np.all(np.isfinite(z_next))):
        raise ValueError("EDMDc data must be finite")
    if not (np.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"`ridge` must be a finite number >= 0, got {ridge}")
    n_samples, n_lifted = z.shape
    regressors = np.hstack([z, u])
    unknowns = regressors.shape[1]
    if n_samples < unknowns:
        raise ValueError(
            f"too little data for EDMDc: {n_samples} samples for {unknowns} unknowns per row ({n_lifted} lifted + {u.shape[1]} inputs); collect more steps or use fewer centers"
        )
    singular = np.linalg.svd(regressors, compute_uv=False)
    if ridge == 0.0:
        rank = int(np.sum(singular > singular[0] * max(regressors.shape) * np.finfo(float).eps))
        if rank < unknowns:
            raise ValueError(
                f"rank-deficient EDMDc data: [lifted, inputs] has rank {rank} < {unknowns}; excite every input and state "
                "(random inputs over the whole range), drop duplicate centers, or pass ridge > 0"
            )
        # [A B] = Z+ [Z; U]^+ as one least-squares solve of all lifted coordinates at once.
        solution: NDArray[Any] = np.linalg.lstsq(regressors, z_next, rcond=None)[0]
    else:
        damping = ridge * singular[0] ** 2
        solution = np.linalg.solve(regressors.T @ regressors + damping * np.eye(unknowns), regressors.T @ z_next)
    return solution[:n_lifted].T, solution[n_lifted:].T


def delay_windows(states: ArrayLike, inputs: ArrayLike, delays: int) -> NDArray[np.float64]:
    """The delay-embedded windows of one trajectory.

    Parameters
    ----------
    states : array_like, shape (n, nx)
    inputs : array_like, shape (n, nu) or (n,)
        ``inputs[k]`` is applied at ``states[k]``.
    delays : int
        Past states and inputs d in a window.

    Returns
    -------
    ndarray, shape (n - d, (d + 1) nx + d nu)
        Rows ``[x_k, x_{k-1}, ..., x_{k-d}, u_{k-1}, ..., u_{k-d}]`` for ``k = d .. n-1``.
    """
    x = np.asarray(states, dtype=np.float64)
    u = np.asarray(inputs, dtype=np.float64).reshape(x.shape[0], -1)
    n = x.shape[0]
    parts = [x[delays - i : n - i] for i in range(delays + 1)] + [u[delays - i : n - i] for i in range(1, delays + 1)]
    return np.hstack(parts)


@dataclass(frozen=True, eq=False)
class ThinPlateLifting:
    """``psi(w) = [x, phi_1(w), ..., phi_N(w), 1]`` with ``phi_j = r^2 log r`` and ``r = |(w - c_j) / scale|``.

    ``w`` is the (possibly delay-embedded) window, ``x`` its first ``n_states`` entries.

    Parameters
    ----------
    centers : ndarray, shape (N, n_window)
        RBF centers, in normalized window coordinates.
    shift, scale : ndarray, shape (n_window,)
        The normalization ``(w - shift) / scale``.
    n_states : int
        nx: the window's leading entries that are the state (kept as lifted coordinates).
    """

    centers: NDArray[np.float64]
    shift: NDArray[np.float64]
    scale: NDArray[np.float64]
    n_states: int

    @property
    def size(self) -> int:
        """Number of lifted coordinates ``nx + N + 1``."""
        return int(self.n_states + self.centers.shape[0] + 1)

    def __call__(self, window: ArrayLike) -> NDArray[np.float64]:
        """Lift windows.

        Parameters
        ----------
        window : array_like, shape (n_window,) or (n, n_window)

        Returns
        -------
        ndarray, shape (size,) or (n, size)
        """
        w = np.asarray(window, dtype=np.float64)
        batch = np.atleast_2d(w)
        normalized = (batch - self.shift) / self.scale
        # r^2 floored: r^2 log r is 0 at the center, but log(0) is not.
        squared = np.maximum(((normalized[:, None, :] - self.centers[None, :, :]) ** 2).sum(axis=2), 1e-300)
        rbf = 0.5 * squared * np.log(squared)  # r^2 log r = r^2 log(r^2) / 2
        lifted = np.hstack([batch[:, : self.n_states], rbf, np.ones((batch.shape[0], 1))])
        return lifted[0] if w.ndim == 1 else lifted


@dataclass(frozen=True, eq=False)
class KoopmanModel:
    """A lifted linear model ``z+ = A z + B u``, ``z = psi(window)``, ``x = z[:n_states]``.

    Parameters
    ----------
    a, b : ndarray, shapes (nz, nz) and (nz, nu)
        Lifted dynamics.
    lifting : ThinPlateLifting
        ``psi``.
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
        """nx of the original state."""
        return self.lifting.n_states

    @classmethod
    def fit(
        cls,
        trajectories: Sequence[tuple[ArrayLike, ArrayLike]],
        dt: float,
        *,
        n_centers: int = 40,
        delays: int = 0,
        ridge: float = 0.0,
        seed: int = 0,
    ) -> KoopmanModel:
        """Fit by EDMDc on trajectories.

        Centers: k-means of the normalized windows (``scipy.cluster.vq.kmeans2``).

        Parameters
        ----------
        trajectories : list of (array_like, array_like)
            ``(states (n+1, nx), inputs (n, nu))`` each; ``inputs[k]`` moves ``states[k]`` to ``states[k+1]``.
        dt : float
            Their sample time [s].
        n_centers : int
            RBF centers N.
        delays : int
            Past states and inputs in the window.
        ridge : float
            Tikhonov regularization of :func:`edmdc`.
        seed : int
            Seed of k-means.

        Returns
        -------
        KoopmanModel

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
                raise ValueError(
                    f"a trajectory needs one more state than inputs, got {x.shape[0]} states and {u.shape[0]} inputs"
                )
            n_states = x.shape[1]
            if x.shape[0] <= delays + 1:
                continue
            # Windows at k = d .. n: u padded with its last value so that window k+1 exists for the last move.
            # The last input repeated, so that the window after the last move exists (its input never enters the fit).
            padded = np.vstack([u, u[-1:]])
            w = delay_windows(x, padded, delays)
            windows.append(w[:-1])
            next_windows.append(w[1:])
            moves.append(u[delays:])
        if not windows or n_states is None:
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
        """``psi(window)``.

        Parameters
        ----------
        window : array_like, shape (n_window,) or (n, n_window)

        Returns
        -------
        ndarray
        """
        return self.lifting(window)

    def predict(self, window: ArrayLike, inputs: ArrayLike) -> NDArray[np.float64]:
        """The states the model predicts from one window.

        Parameters
        ----------
        window : array_like, shape (n_window,)
            The window at the start.
        inputs : array_like, shape (n, nu)
            The inputs applied, in order.

        Returns
        -------
        ndarray, shape (n, nx)
            ``x_1 .. x_n``.
        """
        z = self.lift(window)
        out = []
        for u in np.asarray(inputs, dtype=np.float64).reshape(-1, self.b.shape[1]):
            z = self.a @ z + self.b @ u
            out.append(z[: self.n_states])
        return np.array(out)

    def save(self, path: str | Path) -> Path:
        """Write the model as a ``.npz`` (a few tens of KB).

        Parameters
        ----------
        path : str or Path

        Returns
        -------
        Path
            The file written (its folder is created).
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        lifting = self.lifting
        np.savez(
            path,
            a=self.a,
            b=self.b,
            centers=lifting.centers,
            shift=lifting.shift,
            scale=lifting.scale,
            n_states=lifting.n_states,
            delays=self.delays,
            dt=self.dt,
        )
        return path

    @classmethod
    def load(cls, path: str | Path) -> KoopmanModel:
        """Read a model written by :meth:`save`.

        Parameters
        ----------
        path : str or Path

        Returns
        -------
        KoopmanModel

        Raises
        ------
        FileNotFoundError
            Naming the path and the fitting command.
        ValueError
            If the file lacks a field, is not an npz, or holds NaN or inf.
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
        broken = sorted(k for k, v in fields.items() if np.issubdtype(v.dtype, np.number) and not np.all(np.isfinite(v)))
        if broken:
            raise ValueError(f"{path} holds NaN or inf in {broken}; refit it with `python fit_koopman.py --output {path}`")
        lifting = ThinPlateLifting(fields["centers"], fields["shift"], fields["scale"], int(fields["n_states"]))
        return cls(fields["a"], fields["b"], lifting, int(fields["delays"]), float(fields["dt"]))
