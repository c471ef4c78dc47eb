"""An env's observation: its parts (:class:`ObservationLayout`) and the finite bounds a stable plant cannot leave (:func:`observation_bounds`)."""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator, Mapping

import numpy as np
from numpy.typing import NDArray

from pam_envs.plant import Limits, LinearPlant

__all__ = ["MAX_BOUND_STEPS", "ObservationLayout", "observation_bounds"]

MAX_BOUND_STEPS = 100_000
"""The most steps the observation bounds' peak gain sums (the plant's slowest mode decaying to 1e-12: 0.5 s here)."""


class ObservationLayout(Mapping[str, slice]):
    """A read-only mapping from observation part (``"state"`` or ``"output"``, ``"u_prev"``, ``"reference"``) to its slice.

    Unlike :class:`types.MappingProxyType` it pickles and deep-copies, so an env can be sent to a worker process.

    Parameters
    ----------
    parts : mapping of str to slice
        The slices, in observation order.
    bounds : (ndarray, ndarray), optional
        The range every observation lies in (the observation space's ``low`` and ``high``, float64): a
        safety filter or a compiled controller treats a reading outside it as a broken sensor's.

    Attributes
    ----------
    bounds : (ndarray, ndarray) or None
    """

    __slots__ = ("_parts", "bounds")
    _parts: dict[str, slice]
    bounds: tuple[NDArray[np.float64], NDArray[np.float64]] | None

    def __init__(self, parts: Mapping[str, slice], bounds: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None) -> None:
        object.__setattr__(self, "_parts", dict(parts))
        object.__setattr__(self, "bounds", bounds)

    def __getitem__(self, key: str) -> slice:
        return self._parts[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._parts)

    def __len__(self) -> int:
        return len(self._parts)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("ObservationLayout is read-only")

    def __reduce__(
        self,
    ) -> tuple[type[ObservationLayout], tuple[dict[str, slice], tuple[NDArray[np.float64], NDArray[np.float64]] | None]]:
        return (ObservationLayout, (self._parts, self.bounds))

    def __repr__(self) -> str:
        return f"ObservationLayout({self._parts!r})"


@functools.lru_cache(maxsize=64)
def _peak_gain(ad: bytes, ad_shape: tuple[int, ...], drive: bytes, drive_shape: tuple[int, ...]) -> NDArray[np.float64]:
    """``sum_j |Ad^j [Bd Ed]|`` until the terms fall below 1e-12 of the first, for a stable ``Ad`` (read-only).

    Cached per model: on the motor's slow mode the sum takes about 2000
    terms, 9 ms, which every env's construction paid (the evaluator makes an
    env per episode). The arrays come as bytes so that the key hashes.
    """
    a = np.frombuffer(ad, dtype=np.float64).reshape(ad_shape)
    power = np.frombuffer(drive, dtype=np.float64).reshape(drive_shape).copy()
    gain = np.zeros(drive_shape)
    scale = np.abs(power).max()
    for _ in range(1_000_000):
        gain += np.abs(power)
        power = a @ power
        if np.abs(power).max() <= 1e-12 * scale:
            break
    gain.setflags(write=False)
    return gain


def observation_bounds(
    plant: LinearPlant, limits: Limits, disturbance_range: tuple[float, float] | None = None, margin: float = 2.0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Finite bounds on the state that a stable plant driven within its limits cannot leave.

    From rest at the equilibrium of the mid-range input, the peak-to-peak gain
    ``sum_j |Ad^j Bd|`` bounds how far inputs within their range (and
    disturbances within theirs) move each state. That interval, joined with the
    state bounds and the operating point, is widened ``margin`` times about its
    centre.

    Parameters
    ----------
    plant : LinearPlant
        The nominal model.
    limits : Limits
        Input range and state bounds.
    disturbance_range : (float, float), optional
        Range of every disturbance input; none if None.
    margin : float
        Widening factor about the interval's centre.

    Returns
    -------
    low, high : ndarray, shape (nx,)
        Finite bounds per state.

    Raises
    ------
    ValueError
        If the plant is not asymptotically stable and a state has no finite bound.
    """
    ad = plant.ad
    drive = np.hstack([plant.bd, plant.ed])
    low_in = np.concatenate(
        [
            limits.input_lower,
            [disturbance_range[0]] * plant.n_disturbances if disturbance_range else np.zeros(plant.n_disturbances),
        ]
    )
    high_in = np.concatenate(
        [
            limits.input_upper,
            [disturbance_range[1]] * plant.n_disturbances if disturbance_range else np.zeros(plant.n_disturbances),
        ]
    )
    centre_in, half_in = 0.5 * (low_in + high_in), 0.5 * (high_in - low_in)
    offset = np.concatenate([plant.u_op, np.zeros(plant.n_disturbances)])
    lows = [limits.state_lower, plant.x_op]
    highs = [limits.state_upper, plant.x_op]
    radius = float(np.max(np.abs(np.linalg.eigvals(ad))))
    if radius < 1.0:
        decay = math.log(1e-12) / math.log(radius) if radius > 0 else 1.0
        if decay > MAX_BOUND_STEPS:
            raise ValueError(
                f"the plant's slowest mode (spectral radius {radius:.10f} per {plant.dt:g} s step) takes {decay:,.0f} steps to "
                f"settle, more than {MAX_BOUND_STEPS:,}: it is too lightly damped for its observation to be bounded "
                "(a damping or resistance near 0); give it more damping"
            )
        centre = plant.x_op + np.linalg.solve(np.eye(plant.n_states) - ad, drive @ (centre_in - offset))
        reach = _peak_gain(ad.tobytes(), ad.shape, drive.tobytes(), drive.shape) @ half_in
        lows.append(centre - reach)
        highs.append(centre + reach)
    low = np.min([np.where(np.isfinite(v), v, np.inf) for v in lows], axis=0)
    high = np.max([np.where(np.isfinite(v), v, -np.inf) for v in highs], axis=0)
    unbounded = ~(np.isfinite(low) & np.isfinite(high) & (high > low))
    if unbounded.any():
        names = [n for n, u in zip(plant.state_names, unbounded) if u]
        raise ValueError(
            f"cannot bound the observation of states {names}: the plant is not stable; give them finite state bounds"
        )
    centre, half = 0.5 * (low + high), 0.5 * (high - low)
    return centre - margin * half, centre + margin * half
