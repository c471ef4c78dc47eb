"""Reference generators: the signal an environment asks its output to track.

A generator returns the whole reference of an episode at reset, drawn from the
environment's random generator, so the same seed gives the same reference for
every policy. Every generator keeps its values inside ``[low, high]`` of the
:class:`ReferenceSpec` it is given (the env's ``reference_range``).

This module knows nothing of EMG: :class:`~pam_envs.emg.EMGReference` builds
on it, and :mod:`pam_envs.signals` names them all. The same generators serve
as disturbance signals (a load-torque step, a random force): the env hands
them a spec whose range is the disturbance range.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from pam_envs._checks import array, number

__all__ = [
    "ArrayReference",
    "RandomReference",
    "ReferenceGenerator",
    "ReferenceSpec",
    "Sine",
    "Step",
    "Steps",
    "rate_limit",
]


@dataclass(frozen=True)
class ReferenceSpec:
    """What an environment asks of a reference for one episode.

    Parameters
    ----------
    n_samples : int
        Number of samples, at times ``0, dt, ..., (n_samples - 1) dt``.
    dt : float
        Sample time [s].
    low, high : ndarray, shape (n,)
        Range each channel must stay in (physical units).
    start : ndarray, shape (n,)
        Value at time 0 (the output at the initial state), clipped to the range.
    max_rate : ndarray, shape (n,)
        Largest rate of change a smooth reference should ask for [unit / s].
    """

    n_samples: int
    dt: float
    low: NDArray[np.float64]
    high: NDArray[np.float64]
    start: NDArray[np.float64]
    max_rate: NDArray[np.float64]

    @property
    def duration(self) -> float:
        """Time spanned by the samples [s]."""
        return (self.n_samples - 1) * self.dt

    @property
    def times(self) -> NDArray[np.float64]:
        """Sample times [s]."""
        return np.arange(self.n_samples, dtype=np.float64) * self.dt


class ReferenceGenerator(ABC):
    """Interface: ``generate(spec, rng)`` returns an array of shape ``(spec.n_samples, n)``."""

    @abstractmethod
    def generate(self, spec: ReferenceSpec, rng: np.random.Generator) -> NDArray[np.float64]:
        """The reference of one episode.

        Parameters
        ----------
        spec : ReferenceSpec
            Length, sample time, range, start value and rate limit.
        rng : numpy.random.Generator
            The env's generator for this episode (the same seed, the same reference).

        Returns
        -------
        ndarray, shape (spec.n_samples, n)
            Inside ``[spec.low, spec.high]``.
        """


def _levels(
    value: float | ArrayLike | None, spec: ReferenceSpec, rng: np.random.Generator, name: str = "level"
) -> NDArray[np.float64]:
    if value is None:
        return rng.uniform(spec.low, spec.high)
    return array(name, value, shape=spec.low.shape)


def _optional(owner: object, name: str, **checks: Any) -> None:
    """Check a field that may be None: a number within ``checks``' range (:func:`~pam_envs._checks.number`)."""
    value = getattr(owner, name)
    if value is not None:
        number(f"{type(owner).__name__} `{name}`", value, **checks)


def rate_limit(values: ArrayLike, max_step: ArrayLike, start: ArrayLike) -> NDArray[np.float64]:
    """Rate-limit a signal, starting at ``start``.

    The result stays inside the hull of ``start`` and ``values``, so a bounded
    signal stays bounded.

    Parameters
    ----------
    values : array_like, shape (n, channels)
    max_step : array_like, shape (channels,) or ()
        Largest change per sample.
    start : array_like, shape (channels,) or ()
        The value before the first sample.

    Returns
    -------
    ndarray, shape (n, channels)
    """
    values = np.asarray(values, dtype=np.float64)
    steps = np.broadcast_to(np.asarray(max_step, dtype=np.float64), values.shape[1:]).tolist()
    starts = np.broadcast_to(np.asarray(start, dtype=np.float64), values.shape[1:]).tolist()
    out = np.empty_like(values)
    for channel, (step, current) in enumerate(zip(steps, starts)):
        out[:, channel] = _rate_limit(values[:, channel], step, current)
    return out


def _rate_limit(target: NDArray[np.float64], step: float, current: float) -> NDArray[np.float64]:
    """One channel of :func:`rate_limit`: copied where it follows the target, stepped in Python only where it lags.

    Where the output has caught up with the target, it follows it until the
    target itself moves more than ``step`` in a sample: those stretches are one
    slice copy. Where it lags, it ramps one ``step`` per sample toward the
    target until the target is no longer a step ahead: a vector operation too.
    """
    out = np.empty_like(target)
    n = target.size
    # Where the target moves faster than the limit (beyond rounding: a rate-limited target's ramps step by step +- 1 ulp).
    jumps = (np.flatnonzero(np.abs(np.diff(target)) > step * (1 + 1e-9)) + 1).tolist()
    # Samples are read one by one only where the output lags: Python floats when that is often, else
    # the array itself (a list of all n samples costs more than the few reads of a target that rarely jumps).
    values: Any = target.tolist() if len(jumps) > n // 64 else target
    jumps.append(n)
    next_jump = 0
    i = 0
    while i < n:
        if abs(values[i] - current) <= step * (1 + 1e-9):  # caught up: follow the target to its next jump
            while jumps[next_jump] <= i:
                next_jump += 1
            following = jumps[next_jump]
            out[i:following] = target[i:following]
            current = float(values[following - 1])
            i = following
            continue
        # Lagging: one step per sample toward the target. Short lags on Python floats,
        # long ones as a vector ramp, until the target is no longer a step ahead.
        end = min(n, i + 16)
        while i < end:
            change = values[i] - current
            if -step <= change <= step:
                break
            current += step if change > step else -step
            out[i] = current
            i += 1
        if i == n or -step <= values[i] - current <= step:
            continue
        direction = step if values[i] > current else -step
        window = min(n - i, 256)
        k = np.arange(window, dtype=np.float64)
        ahead = (target[i : i + window] - (current + direction * k)) * np.sign(direction) > step
        length = window if ahead.all() else int(np.argmin(ahead))
        out[i : i + length] = current + direction * (k[:length] + 1.0)
        current = current + direction * length
        i += length
    return out


@dataclass(frozen=True)
class Step(ReferenceGenerator):
    """A single step from the start value to ``level`` at ``time``.

    Parameters
    ----------
    level : float or array_like, optional
        Final value (physical units); drawn uniformly from the range if None.
    time : float, optional
        Step time [s]; a tenth of the episode if None.
    initial : float or array_like, optional
        Value before the step; the spec's start value (the initial output) if None.
    """

    level: float | ArrayLike | None = None
    time: float | None = None
    initial: float | ArrayLike | None = None

    def __post_init__(self) -> None:
        for name in ("level", "initial"):
            if getattr(self, name) is not None:
                array(f"Step `{name}`", getattr(self, name))
        _optional(self, "time", low=0.0, unit="s")

    def generate(self, spec: ReferenceSpec, rng: np.random.Generator) -> NDArray[np.float64]:
        """The step.

        Parameters
        ----------
        spec : ReferenceSpec
        rng : numpy.random.Generator
            Draws the level when none is given.

        Returns
        -------
        ndarray, shape (spec.n_samples, n)
        """
        initial = spec.start if self.initial is None else _levels(self.initial, spec, rng, "Step `initial`")
        level = _levels(self.level, spec, rng, "Step `level`")
        time = 0.1 * spec.duration if self.time is None else self.time
        # A step at a sample time lands on that sample despite rounding in t = k dt.
        after = spec.times[:, None] >= time - 1e-9 * spec.dt
        return np.where(after, level, initial)


@dataclass(frozen=True)
class Steps(ReferenceGenerator):
    """A sequence of held levels.

    Parameters
    ----------
    levels : sequence, optional
        Levels in order (physical units; a sequence of arrays for several
        channels). If None, ``n_levels`` levels are drawn uniformly from the range.
    interval : float, optional
        Hold time of each level [s]; if None the levels share the episode
        after ``start_time`` equally.
    start_time : float, optional
        Time of the first change [s]; the first interval if None. Before it
        the reference holds the start value.
    n_levels : int
        Number of random levels when ``levels`` is None.
    relative : bool
        ``levels`` are fractions of the range (0: its low end, 1: its high
        end), so one sequence serves every env and the disturbance's range too.
    phase : float
        Delay of every change, as a fraction of the interval (0.5 puts a
        change half-way through another sequence's holds).
    jitter : float
        Each given level moves by a uniform draw in ``[-jitter, jitter]`` (in
        the levels' units: fractions of the range if ``relative``), so every
        episode seed holds its own levels near the given ones.
    """

    levels: Sequence[float] | ArrayLike | None = None
    interval: float | None = None
    start_time: float | None = None
    n_levels: int = 5
    relative: bool = False
    phase: float = 0.0
    jitter: float = 0.0

    def __post_init__(self) -> None:
        if self.levels is not None:
            levels = array("Steps `levels`", self.levels)
            if levels.ndim == 0 or levels.shape[0] == 0:
                raise ValueError(f"Steps `levels` must be a non-empty sequence of levels, got {self.levels!r}")
        _optional(self, "interval", low=0.0, low_open=True, unit="s")
        _optional(self, "start_time", low=0.0, unit="s")
        number("Steps `n_levels`", self.n_levels, low=1, integer=True)
        number("Steps `phase`", self.phase)
        number("Steps `jitter`", self.jitter, low=0.0)
        if not isinstance(self.relative, (bool, np.bool_)):
            raise TypeError(f"Steps `relative` must be True or False, got {self.relative!r}")

    def generate(self, spec: ReferenceSpec, rng: np.random.Generator) -> NDArray[np.float64]:
        """The held levels.

        Parameters
        ----------
        spec : ReferenceSpec
        rng : numpy.random.Generator
            Draws the levels when none are given, or their jitter.

        Returns
        -------
        ndarray, shape (spec.n_samples, n)

        Raises
        ------
        ValueError
            For ``n_levels < 1``, a negative jitter or a non-positive interval.
        """
        if self.levels is None:
            if self.n_levels < 1:
                raise ValueError(f"`n_levels` must be >= 1, got {self.n_levels}")
            levels = rng.uniform(spec.low, spec.high, size=(self.n_levels, spec.low.size))
        else:
            levels = np.asarray(self.levels, dtype=np.float64)
            levels = levels.reshape(levels.shape[0], -1)
            levels = np.broadcast_to(levels, (levels.shape[0], spec.low.size))
            if not (np.isfinite(self.jitter) and self.jitter >= 0):
                raise ValueError(f"`jitter` must be finite and >= 0, got {self.jitter}")
            if self.jitter > 0:
                levels = levels + rng.uniform(-self.jitter, self.jitter, size=levels.shape)
            if self.relative:
                levels = spec.low + levels * (spec.high - spec.low)
        count = levels.shape[0]
        interval = self.interval
        start_time = self.start_time
        if interval is None:
            interval = spec.duration / (count + 1) if start_time is None else (spec.duration - start_time) / count
        if start_time is None:
            start_time = interval
        start_time += self.phase * interval
        if not interval > 0:
            raise ValueError(f"`interval` must be positive [s], got {interval}")
        # The level index of each sample; the tolerance keeps a change on its nominal sample.
        index = np.floor((spec.times - start_time) / interval + 1e-9).astype(int)
        out = np.where((index < 0)[:, None], spec.start, levels[np.clip(index, 0, count - 1)])
        return out


@dataclass(frozen=True)
class Sine(ReferenceGenerator):
    """A sinusoid ``offset + amplitude sin(2 pi f t + phase)``.

    Parameters
    ----------
    frequency : float, optional
        Frequency [Hz]; two periods per episode if None.
    amplitude : float, optional
        Amplitude (physical units); 80 % of the half range if None, less if
        needed to keep the rate within the spec's ``max_rate``.
    offset : float, optional
        Centre; the middle of the range if None.
    phase : float, optional
        Phase [rad]; drawn uniformly from the RNG if None.
    """

    frequency: float | None = None
    amplitude: float | None = None
    offset: float | None = None
    phase: float | None = None

    def __post_init__(self) -> None:
        _optional(self, "frequency", low=0.0, low_open=True, unit="Hz")
        _optional(self, "amplitude")
        _optional(self, "offset")
        _optional(self, "phase", unit="rad")

    def generate(self, spec: ReferenceSpec, rng: np.random.Generator) -> NDArray[np.float64]:
        """The sinusoid.

        Parameters
        ----------
        spec : ReferenceSpec
        rng : numpy.random.Generator
            Draws the phase when none is given.

        Returns
        -------
        ndarray, shape (spec.n_samples, n)
        """
        frequency = 2.0 / spec.duration if self.frequency is None else self.frequency
        offset = 0.5 * (spec.low + spec.high) if self.offset is None else self.offset
        if self.amplitude is None:
            # 80 % of the half range, less if the sine's peak rate would exceed what the plant can follow.
            amplitude = np.minimum(0.4 * (spec.high - spec.low), spec.max_rate / (2 * np.pi * frequency))
        else:
            amplitude = np.asarray(self.amplitude, dtype=np.float64)
        phase = rng.uniform(0, 2 * np.pi) if self.phase is None else self.phase
        wave = np.sin(2 * np.pi * frequency * spec.times + phase)[:, None]
        return np.broadcast_to(offset + amplitude * wave, (spec.n_samples, spec.low.size)).copy()


@dataclass(frozen=True)
class RandomReference(ReferenceGenerator):
    """Band-limited, rate-limited random signal filling the range.

    White noise is low-passed (Butterworth, zero phase), scaled so that its
    extremes reach ``fill`` of the range, then rate-limited from the start value.

    Parameters
    ----------
    bandwidth : float, optional
        Cut-off frequency [Hz]; five per episode duration if None.
    max_rate : float, optional
        Rate limit [unit / s]; the spec's ``max_rate`` if None.
    fill : float
        Fraction of the range that the signal's extremes span, in (0, 1].
    """

    bandwidth: float | None = None
    max_rate: float | None = None
    fill: float = 0.9

    def __post_init__(self) -> None:
        _optional(self, "bandwidth", low=0.0, low_open=True, unit="Hz")
        _optional(self, "max_rate", low=0.0, low_open=True, unit="unit/s")
        number("RandomReference `fill`", self.fill, low=0.0, low_open=True, high=1.0)

    def generate(self, spec: ReferenceSpec, rng: np.random.Generator) -> NDArray[np.float64]:
        """The band-limited random signal.

        Parameters
        ----------
        spec : ReferenceSpec
        rng : numpy.random.Generator
            Draws the noise.

        Returns
        -------
        ndarray, shape (spec.n_samples, n)

        Raises
        ------
        ValueError
            For ``fill`` outside (0, 1] or a bandwidth outside (0, Nyquist).
        """
        if not 0 < self.fill <= 1:
            raise ValueError(f"`fill` must be in (0, 1], got {self.fill}")
        bandwidth = 5.0 / spec.duration if self.bandwidth is None else self.bandwidth
        nyquist = 0.5 / spec.dt
        if not 0 < bandwidth < nyquist:
            raise ValueError(f"`bandwidth` must be in (0, {nyquist}) Hz for dt={spec.dt}, got {bandwidth}")
        noise = rng.standard_normal((spec.n_samples, spec.low.size))
        sos = signal.butter(2, bandwidth, fs=1.0 / spec.dt, output="sos")
        padlen = min(spec.n_samples - 1, 3 * (2 * sos.shape[0] + 1))
        # Zero phase: the reference is generated whole at reset, nothing causal is needed here.
        smooth = signal.sosfiltfilt(sos, noise, axis=0, padlen=padlen)
        low, high = smooth.min(axis=0), smooth.max(axis=0)
        unit = (smooth - low) / np.where(high > low, high - low, 1.0)
        centre, half = 0.5 * (spec.low + spec.high), 0.5 * self.fill * (spec.high - spec.low)
        values = centre + (2 * unit - 1) * half
        max_rate = spec.max_rate if self.max_rate is None else self.max_rate
        return rate_limit(values, np.asarray(max_rate) * spec.dt, spec.start)


@dataclass(frozen=True, eq=False)
class ArrayReference(ReferenceGenerator):
    """A given signal: the array itself, or resampled from its own sample time.

    Parameters
    ----------
    values : array_like, shape (n,) or (n, channels)
        Samples in physical units. Shorter than the episode: the last value is held.
    dt : float, optional
        Sample time of ``values`` [s]; the env's dt if None. Otherwise the
        signal is linearly interpolated onto the env's time grid.

    Notes
    -----
    The env rejects, at reset, values outside its reference range.
    """

    values: NDArray[np.float64]  # any array_like is taken; stored as float64 of shape (n, channels)
    dt: float | None = None

    def __post_init__(self) -> None:
        given = np.asarray(self.values, dtype=np.float64)
        values = given[:, None] if given.ndim == 1 else given
        if values.ndim != 2 or values.shape[0] == 0:
            raise ValueError(f"reference array must have shape (n,) or (n, channels) with n >= 1, got {given.shape}")
        if not np.all(np.isfinite(values)):
            raise ValueError("reference array must be finite; it contains NaN or inf")
        if self.dt is not None and not self.dt > 0:
            raise ValueError(f"`dt` of a reference array must be positive [s], got {self.dt}")
        object.__setattr__(self, "values", values)

    def generate(self, spec: ReferenceSpec, rng: np.random.Generator) -> NDArray[np.float64]:
        """The given samples on the env's time grid.

        Parameters
        ----------
        spec : ReferenceSpec
        rng : numpy.random.Generator
            Unused.

        Returns
        -------
        ndarray, shape (spec.n_samples, n)

        Raises
        ------
        ValueError
            If the array has another number of channels than the env's outputs.
        """
        values = self.values
        if values.shape[1] != spec.low.size:
            raise ValueError(f"reference array must have {spec.low.size} channel(s), got {values.shape[1]}")
        if self.dt is None:
            index = np.minimum(np.arange(spec.n_samples), values.shape[0] - 1)
            out = values[index]
        else:
            source = np.arange(values.shape[0]) * self.dt
            out = np.column_stack([np.interp(spec.times, source, column) for column in values.T])
        return out
