"""The shared vocabulary of envs and controllers: linear plants, their limits, and a preset's tuning.

A :class:`LinearPlant` is continuous-time data ``(A, B, C, D)`` plus a sample
time, names and units, an operating point and an optional disturbance input;
it carries its exact zero-order-hold discretization. A :class:`Limits` holds
the named bounds an environment monitors and a controller respects. A
:class:`Tuning` is what a preset suggests to the controllers (weights,
horizons); controllers read all three through duck-typed env attributes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm

__all__ = ["Limits", "LinearPlant", "Tuning", "Weights", "check_interval", "check_positive", "zoh"]


def _as_matrix(value: ArrayLike, name: str, shape: tuple[int, ...]) -> NDArray[np.float64]:
    """Return ``value`` as a finite float64 array of exactly ``shape``.

    Raises
    ------
    ValueError
        If the shape differs or an entry is NaN or infinite; the message names
        ``name``, the expected and the actual shape.
    """
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"`{name}` must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"`{name}` must be finite, got {array.tolist()}")
    return array


def zoh(a: ArrayLike, b: ArrayLike, dt: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Exact zero-order-hold discretization of ``x' = A x + B u``.

    Parameters
    ----------
    a : array_like, shape (nx, nx)
        Continuous-time state matrix A.
    b : array_like, shape (nx, nu)
        Continuous-time input matrix B.
    dt : float
        Sample time [s].

    Returns
    -------
    ad, bd : ndarray, shapes (nx, nx) and (nx, nu)
        ``Ad = e^{A dt}`` and ``Bd = int_0^dt e^{A s} ds B``, read off the
        exponential of the block matrix ``[[A, B], [0, 0]] dt``.

    Raises
    ------
    ValueError
        If the exponential overflows (entries far outside any physical model's).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    nx, nu = b.shape
    block = np.zeros((nx + nu, nx + nu))
    block[:nx, :nx] = a
    block[:nx, nx:] = b
    with np.errstate(over="ignore", invalid="ignore"):
        exponential = expm(block * dt)
    if not np.all(np.isfinite(exponential)):
        raise ValueError(
            f"the model's discretization overflowed (largest |A dt| entry {np.abs(a).max() * dt:.3g}, |B dt| {np.abs(b).max() * dt:.3g}): "
            "its parameters are far outside any physical range"
        )
    return exponential[:nx, :nx], exponential[:nx, nx:]


def _unset(value: object) -> bool:
    """An optional array field left at its default: None or empty."""
    return value is None or np.size(value) == 0  # type: ignore[arg-type]


def _names(value: Sequence[str], name: str, count: int) -> tuple[str, ...]:
    names = tuple(value)
    if len(names) != count:
        raise ValueError(f"`{name}` must have {count} entries, got {len(names)}: {names}")
    return names


@dataclass(frozen=True, eq=False)
class LinearPlant:
    """A continuous-time LTI plant about an operating point, sampled with ZOH.

    The model acts on deviations from the operating point ``(x_op, u_op)``::

        d/dt (x - x_op) = A (x - x_op) + B (u - u_op) + E w
        y = y_op + C (x - x_op) + D (u - u_op),   y_op = C x_op + D u_op

    where ``w`` is an optional disturbance input (a load torque or force).

    Parameters
    ----------
    a, b, c, d : array_like, shapes (nx, nx), (nx, nu), (ny, nx), (ny, nu)
        Continuous-time matrices A, B, C, D.
    dt : float
        Sample time [s] of the discretization.
    state_names, input_names, output_names : sequence of str
        Names of states, inputs and outputs (constraint and ``info`` keys).
    state_units, input_units, output_units : sequence of str
        Their physical units.
    x_op : array_like, shape (nx,), optional
        State at the operating point (absolute physical units); zeros if omitted.
    u_op : array_like, shape (nu,), optional
        Input at the operating point; zeros if omitted.
    e : array_like, shape (nx, nw), optional
        Disturbance input matrix E; no disturbance input if omitted.
    disturbance_names, disturbance_units : sequence of str
        Names and units of the disturbance inputs.

    Attributes
    ----------
    ad, bd, ed : ndarray
        Exact ZOH discretization ``x+ = Ad x + Bd u + Ed w`` (deviations).
    y_op : ndarray, shape (ny,)
        Output at the operating point.
    """

    # The annotations are what the attributes hold after __post_init__ (float64 arrays, tuples);
    # the constructor also takes anything array_like, as documented above.
    a: NDArray[np.float64]
    b: NDArray[np.float64]
    c: NDArray[np.float64]
    d: NDArray[np.float64]
    dt: float
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_units: tuple[str, ...]
    output_units: tuple[str, ...]
    # An empty array (the default; None works too) means zeros, or no disturbance input for `e`.
    x_op: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    u_op: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    e: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    disturbance_names: tuple[str, ...] = ()
    disturbance_units: tuple[str, ...] = ()
    ad: NDArray[np.float64] = field(init=False, repr=False)
    bd: NDArray[np.float64] = field(init=False, repr=False)
    ed: NDArray[np.float64] = field(init=False, repr=False)
    y_op: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        a = np.asarray(self.a, dtype=np.float64)
        if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] == 0:
            raise ValueError(f"`a` must be a non-empty square matrix, got shape {a.shape}")
        nx = a.shape[0]
        b = np.asarray(self.b, dtype=np.float64)
        if b.ndim != 2 or b.shape[0] != nx or b.shape[1] == 0:
            raise ValueError(f"`b` must have shape ({nx}, nu) with nu >= 1, got {b.shape}")
        nu = b.shape[1]
        c = np.asarray(self.c, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != nx or c.shape[0] == 0:
            raise ValueError(f"`c` must have shape (ny, {nx}) with ny >= 1, got {c.shape}")
        ny = c.shape[0]
        e = np.zeros((nx, 0)) if _unset(self.e) else np.asarray(self.e, dtype=np.float64)
        if e.ndim != 2 or e.shape[0] != nx:
            raise ValueError(f"`e` must have shape ({nx}, nw), got {e.shape}")
        nw = e.shape[1]
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"`dt` must be a positive finite sample time [s], got {self.dt}")
        values: dict[str, Any] = {
            "a": _as_matrix(a, "a", (nx, nx)),
            "b": _as_matrix(b, "b", (nx, nu)),
            "c": _as_matrix(c, "c", (ny, nx)),
            "d": _as_matrix(self.d, "d", (ny, nu)),
            "e": _as_matrix(e, "e", (nx, nw)),
            "x_op": _as_matrix(np.zeros(nx) if _unset(self.x_op) else self.x_op, "x_op", (nx,)),
            "u_op": _as_matrix(np.zeros(nu) if _unset(self.u_op) else self.u_op, "u_op", (nu,)),
            "dt": float(self.dt),
            "state_names": _names(self.state_names, "state_names", nx),
            "state_units": _names(self.state_units, "state_units", nx),
            "input_names": _names(self.input_names, "input_names", nu),
            "input_units": _names(self.input_units, "input_units", nu),
            "output_names": _names(self.output_names, "output_names", ny),
            "output_units": _names(self.output_units, "output_units", ny),
            "disturbance_names": _names(self.disturbance_names, "disturbance_names", nw),
            "disturbance_units": _names(self.disturbance_units, "disturbance_units", nw),
        }
        # B and E through one exponential: the disturbance is held over the sample like the input.
        ad, bed = zoh(values["a"], np.hstack([values["b"], values["e"]]), values["dt"])
        values.update(
            ad=ad,
            bd=bed[:, :nu],
            ed=bed[:, nu:],
            y_op=values["c"] @ values["x_op"] + values["d"] @ values["u_op"],
        )
        # Frozen all the way down: a shared plant's arrays cannot be changed by one controller under another.
        for name, value in values.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def n_states(self) -> int:
        """Number of states nx."""
        return int(self.ad.shape[0])

    @property
    def n_inputs(self) -> int:
        """Number of inputs nu."""
        return int(self.bd.shape[1])

    @property
    def n_outputs(self) -> int:
        """Number of outputs ny."""
        return int(self.c.shape[0])

    @property
    def n_disturbances(self) -> int:
        """Number of disturbance inputs nw."""
        return int(self.ed.shape[1])

    @property
    def units(self) -> dict[str, str]:
        """The unit of every state, input and output, by name."""
        return {
            **dict(zip(self.state_names, self.state_units)),
            **dict(zip(self.input_names, self.input_units)),
            **dict(zip(self.output_names, self.output_units)),
        }

    def with_dt(self, dt: float) -> LinearPlant:
        """The same plant sampled at another rate.

        Parameters
        ----------
        dt : float
            Sample time [s].

        Returns
        -------
        LinearPlant
        """
        return replace(self, dt=dt)

    def steady_state_gains(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return ``(Nx, Nu)``: the equilibrium in deviations is ``dx = Nx dy``, ``du = Nu dy``.

        Solves ``[[Ad - I, Bd], [C, D]] [Nx; Nu] = [0; I]`` (unique when the
        plant is square and has no transmission zero at 1).

        Returns
        -------
        nx_gain : ndarray, shape (nx, ny)
        nu_gain : ndarray, shape (nu, ny)

        Raises
        ------
        ValueError
            If some output has no equilibrium (the equations have no exact solution).
        """
        nx, ny = self.n_states, self.n_outputs
        lhs = np.block([[self.ad - np.eye(nx), self.bd], [self.c, self.d]])
        rhs = np.vstack([np.zeros((nx, ny)), np.eye(ny)])
        # A square plant has a unique equilibrium per output unless (Ad, Bd, C, D) has a zero at 1.
        if ny == self.n_inputs:  # square: one LU solve (adaptive MPC calls this every step)
            try:
                solution = np.linalg.solve(lhs, rhs)
                return solution[:nx], solution[nx:]
            except np.linalg.LinAlgError:
                pass  # singular: least squares decides below whether an exact solution exists
        # Non-square or singular: least squares, accepted only if it solves the equations exactly.
        solution, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
        if not np.allclose(lhs @ solution, rhs, rtol=0.0, atol=1e-9):
            raise ValueError(
                f"the plant has no equilibrium for every output {list(self.output_names)}: "
                "[[Ad - I, Bd], [C, D]] is singular on them (a zero at 1, or more outputs than inputs)"
            )
        return solution[:nx], solution[nx:]

    def steady_state(self, y: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return the absolute equilibrium ``(x_ss, u_ss)`` whose output equals ``y``.

        Parameters
        ----------
        y : array_like, shape (ny,)
            Output in absolute physical units.

        Returns
        -------
        x_ss : ndarray, shape (nx,)
        u_ss : ndarray, shape (nu,)

        Raises
        ------
        ValueError
            If the plant has no equilibrium for its outputs (see :meth:`steady_state_gains`).
        """
        y = _as_matrix(np.atleast_1d(y), "y", (self.n_outputs,))
        nx_gain, nu_gain = self.steady_state_gains()
        return self.x_op + nx_gain @ (y - self.y_op), self.u_op + nu_gain @ (y - self.y_op)


def _interval(value: float | tuple[float, float] | None, name: str) -> tuple[float, float]:
    """Turn a bound spec (symmetric magnitude, ``(low, high)`` or None) into an interval."""
    if value is None:
        return (-np.inf, np.inf)
    try:
        bounds = np.asarray(value, dtype=np.float64)
    except OverflowError:  # an int past float's range
        raise ValueError(f"bound `{name}` must be finite or None, got a number beyond float's range (1.8e308)") from None
    except (TypeError, ValueError):
        bounds = np.zeros(3)  # refused below
    if bounds.shape not in ((), (2,)) or isinstance(value, (bool, str)):
        raise TypeError(f"bound `{name}` must be a magnitude v (for [-v, v]), a pair (low, high) or None, got {value!r}")
    if bounds.ndim == 0:
        magnitude = float(bounds)
        if not magnitude > 0:
            raise ValueError(f"bound `{name}` given as a magnitude must be positive, got {value}")
        return (-magnitude, magnitude)
    low, high = (float(v) for v in bounds)
    if np.isnan(low) or np.isnan(high) or not low < high:
        raise ValueError(f"bound `{name}` must satisfy low < high, got ({low}, {high})")
    return (low, high)


@dataclass(frozen=True, eq=False)
class Limits:
    """Named operating limits of a plant, in absolute physical units.

    Input bounds are hard (the actuator saturates). State bounds and the
    input-rate bound are constraints that environments monitor and
    controllers may respect.

    Parameters
    ----------
    input_names : sequence of str
        Names of the inputs, in order.
    input_lower, input_upper : array_like, shape (nu,)
        Finite actuator range of each input.
    state_names : sequence of str
        Names of the states, in order.
    state_lower, state_upper : array_like, shape (nx,)
        State bounds; ``-inf`` / ``inf`` where a state is unconstrained.
    input_rate : array_like, shape (nu,), optional
        Bound on ``|du/dt|`` per input [input unit / s]; ``inf`` (the
        default) for none. A controller running at ``dt`` turns it into a
        per-step bound ``input_rate * dt``.

    Notes
    -----
    Constraint names are the state names and ``"<input>_rate"``; a
    :meth:`replace` call and the environments' ``info["violations"]`` use them.
    """

    # What the attributes hold after __post_init__; the constructor takes any sequences and array_likes.
    input_names: tuple[str, ...]
    input_lower: NDArray[np.float64]
    input_upper: NDArray[np.float64]
    state_names: tuple[str, ...]
    state_lower: NDArray[np.float64]
    state_upper: NDArray[np.float64]
    input_rate: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))  # empty (or None): no rate bounds

    def __post_init__(self) -> None:
        input_names = tuple(self.input_names)
        state_names = tuple(self.state_names)
        nu, nx = len(input_names), len(state_names)
        input_lower = np.asarray(self.input_lower, dtype=np.float64).reshape(-1)
        input_upper = np.asarray(self.input_upper, dtype=np.float64).reshape(-1)
        for name, low, high in zip(input_names, input_lower, input_upper):
            if not (np.isfinite(low) and np.isfinite(high) and low < high):
                raise ValueError(f"input bounds of `{name}` must be finite with low < high, got ({low}, {high})")
        state_lower = np.asarray(self.state_lower, dtype=np.float64).reshape(-1)
        state_upper = np.asarray(self.state_upper, dtype=np.float64).reshape(-1)
        for name, low, high in zip(state_names, state_lower, state_upper):
            if np.isnan(low) or np.isnan(high) or not low < high:
                raise ValueError(f"state bounds of `{name}` must satisfy low < high, got ({low}, {high})")
        rate = np.full(nu, np.inf) if _unset(self.input_rate) else np.asarray(self.input_rate, dtype=np.float64).reshape(-1)
        for name, value in zip(input_names, rate):
            if not value > 0:
                raise ValueError(f"input-rate bound of `{name}` must be positive (inf for none), got {value}")
        for label, array, size in [
            ("input_lower", input_lower, nu),
            ("input_upper", input_upper, nu),
            ("state_lower", state_lower, nx),
            ("state_upper", state_upper, nx),
            ("input_rate", rate, nu),
        ]:
            if array.shape != (size,):
                raise ValueError(f"`{label}` must have {size} entries, got {array.shape[0]}")
            array.setflags(write=False)
            object.__setattr__(self, label, array)
        object.__setattr__(self, "input_names", input_names)
        object.__setattr__(self, "state_names", state_names)

    @property
    def constraint_names(self) -> tuple[str, ...]:
        """Names of the monitored constraints: bounded states, then rate-bounded inputs."""
        states = tuple(
            n for n, lo, hi in zip(self.state_names, self.state_lower, self.state_upper) if np.isfinite(lo) or np.isfinite(hi)
        )
        rates = tuple(f"{n}_rate" for n, r in zip(self.input_names, self.input_rate) if np.isfinite(r))
        return states + rates

    def moved_in(self, margin: ArrayLike, setting: str) -> Limits:
        """Return a copy with every finite state bound moved inwards by its state's margin.

        Constraint tightening (an MPC's back-off, a robust MPC's or a safety filter's room for a disturbance) is this
        one move; infinite bounds stay infinite.

        Parameters
        ----------
        margin : array_like, shape (nx,)
            Per state, in its units (>= 0).
        setting : str
            The setting that asked for the margin, as the user gave it (``"`backoff` (2.0)"``), for the refusal.

        Returns
        -------
        Limits

        Raises
        ------
        ValueError
            For margins that are not one finite value >= 0 per state (NaN, inf), or that leave a state no room
            between its bounds; it names ``setting`` and the states.
        """
        margin = np.asarray(margin, dtype=np.float64).reshape(-1)
        if margin.shape != self.state_lower.shape or not np.all(np.isfinite(margin) & (margin >= 0)):
            raise ValueError(
                f"{setting} gives the margins {margin.tolist()}: they must be {self.state_lower.size} finite values >= 0, one per "
                f"state {list(self.state_names)}"
            )
        lower = np.where(np.isfinite(self.state_lower), self.state_lower + margin, self.state_lower)
        upper = np.where(np.isfinite(self.state_upper), self.state_upper - margin, self.state_upper)
        closed = [name for name, low, high in zip(self.state_names, lower, upper) if not low < high]
        if closed:
            raise ValueError(f"{setting} closes the bounds of {closed} (margins {margin.tolist()}): use a smaller one")
        return replace(self, state_lower=lower, state_upper=upper)

    def replace(self, overrides: Mapping[str, float | tuple[float, float] | None]) -> Limits:
        """Return a copy with some bounds replaced, addressed by name.

        Parameters
        ----------
        overrides : mapping
            Keys are state names, input names or ``"<input>_rate"``. A value
            is a magnitude ``v`` (meaning ``[-v, v]``), a pair ``(low, high)``,
            or None to drop a state or rate bound. Rate bounds take a single
            positive number [input unit / s].

        Returns
        -------
        Limits

        Raises
        ------
        ValueError
            For an unknown name (the message lists the valid ones) or an
            invalid bound.
        TypeError
            For a bound that is not a number, a pair of numbers or None.
        """
        state_lower, state_upper = self.state_lower.copy(), self.state_upper.copy()
        input_lower, input_upper = self.input_lower.copy(), self.input_upper.copy()
        rate = self.input_rate.copy()
        rate_names = [f"{n}_rate" for n in self.input_names]
        for key, value in overrides.items():
            if key in self.state_names:
                i = self.state_names.index(key)
                state_lower[i], state_upper[i] = _interval(value, key)
            elif key in self.input_names:
                if value is None:
                    raise ValueError(f"input `{key}` must stay bounded; give (low, high) or a magnitude, got None")
                i = self.input_names.index(key)
                input_lower[i], input_upper[i] = _interval(value, key)
            elif key in rate_names:
                i = rate_names.index(key)
                if value is not None and (isinstance(value, (bool, str)) or np.ndim(value) != 0):
                    raise ValueError(f"rate bound `{key}` must be one positive number [unit/s] or None, got {value!r}")
                try:
                    rate[i] = np.inf if value is None else float(value)  # type: ignore[arg-type]
                except OverflowError:
                    raise ValueError(
                        f"rate bound `{key}` must be a positive number or None, got one beyond float's range"
                    ) from None
            else:
                valid = list(self.state_names) + list(self.input_names) + rate_names
                raise ValueError(f"unknown limit name {key!r}; valid names are {valid}")
        return Limits(self.input_names, input_lower, input_upper, self.state_names, state_lower, state_upper, rate)


def check_positive(owner: object, *names: str) -> None:
    """Check that fields of a params dataclass are positive finite numbers.

    Parameters
    ----------
    owner : object
        The dataclass instance whose fields are checked.
    *names : str
        Field names to check, in order.

    Raises
    ------
    ValueError
        Naming the first field (``Owner.field``) that is not a positive finite number, with its value.
    """
    for name in names:
        value = getattr(owner, name)
        if not (isinstance(value, (int, float, np.floating, np.integer)) and np.isfinite(value) and value > 0):
            raise ValueError(f"{type(owner).__name__}.{name} must be a positive finite number, got {value!r}")


def check_interval(owner: object, *names: str, optional: bool = False) -> None:
    """Check that fields of a params dataclass are finite intervals ``(low, high)`` with ``low < high``.

    Parameters
    ----------
    owner : object
        The dataclass instance whose fields are checked.
    *names : str
        Field names to check, in order.
    optional : bool
        Accept None (no bound) for these fields.

    Raises
    ------
    ValueError
        Naming the first field that is not such a pair, with its value.
    """
    for name in names:
        value = getattr(owner, name)
        if value is None and optional:
            continue
        try:
            low, high = (float(v) for v in value)
        except (TypeError, ValueError):
            raise ValueError(f"{type(owner).__name__}.{name} must be a pair (low, high), got {value!r}") from None
        if not (np.isfinite(low) and np.isfinite(high) and low < high):
            raise ValueError(f"{type(owner).__name__}.{name} must be finite with low < high, got {value!r}")


@dataclass(frozen=True)
class Weights:
    """Diagonal quadratic weights a preset suggests for a controller: ``Q`` on states, ``R`` on inputs.

    Parameters
    ----------
    state : tuple of float, shape (nx,)
        Diagonal of Q (>= 0), per state in the plant's units (cost per unit^2).
    input : tuple of float, shape (nu,)
        Diagonal of R (> 0), per input.
    input_rate : tuple of float, shape (nu,), optional
        Diagonal of R_delta (>= 0) on the moves ``u_k - u_{k-1}``, per input
        (MPC only; LQR has no moves). None: the controller's default (none).

    Raises
    ------
    ValueError
        If a state or rate weight is negative or not finite, or an input weight is not positive.
    """

    state: tuple[float, ...]
    input: tuple[float, ...]
    input_rate: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if not all(np.isfinite(v) and v >= 0 for v in self.state):
            raise ValueError(f"Weights.state must be finite and >= 0, got {self.state}")
        if not all(np.isfinite(v) and v > 0 for v in self.input):
            raise ValueError(f"Weights.input must be finite and > 0, got {self.input}")
        if self.input_rate is not None and not (
            len(self.input_rate) == len(self.input) and all(np.isfinite(v) and v >= 0 for v in self.input_rate)
        ):
            raise ValueError(
                f"Weights.input_rate must be one finite weight >= 0 per input ({len(self.input)}), got {self.input_rate}"
            )


@dataclass(frozen=True)
class Tuning:
    """The controller defaults a preset suggests: the one place each of them lives.

    A field left None hands the choice to the controller's own default
    (Bryson's rule for weights, ``MPCSettings``' horizons), so a preset
    states only what it tunes.

    Parameters
    ----------
    lqr : Weights, optional
        Diagonal Q and R of LQR.
    mpc : Weights, optional
        Diagonal Q and R of MPC (and of the MPC variants built on it).
    horizon : int, optional
        MPC prediction horizon p.
    control_horizon : int, optional
        MPC control horizon m (``1 <= m <= p``).
    disturbance_model : {"output", "input", "load"}, optional
        Where offset-free controllers assume the unmeasured constant
        disturbance enters (``controllers.estimation``): an offset on the
        measured outputs, on the inputs, or the plant's own disturbance input
        (a load torque, an external force); the controllers' default
        (``"output"``) if None.
    measured : tuple of str, optional
        The states an offset-free estimator measures; the plant's outputs if
        None. A plant whose outputs cannot see its whole state needs more: the
        elbow's angle cannot tell its two muscles' co-contraction apart.

    Raises
    ------
    ValueError
        If a horizon is not an integer >= 1 or ``control_horizon > horizon``.
    """

    lqr: Weights | None = None
    mpc: Weights | None = None
    horizon: int | None = None
    control_horizon: int | None = None
    disturbance_model: str | None = None
    measured: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("horizon", "control_horizon"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
                raise ValueError(f"Tuning.{name} must be an integer >= 1 or None, got {value!r}")
        if self.disturbance_model is not None and not isinstance(self.disturbance_model, str):
            raise ValueError(f"Tuning.disturbance_model must be a model name or None, got {self.disturbance_model!r}")
        if self.horizon is not None and self.control_horizon is not None and self.control_horizon > self.horizon:
            raise ValueError(f"Tuning.control_horizon must be <= horizon ({self.horizon}), got {self.control_horizon}")
