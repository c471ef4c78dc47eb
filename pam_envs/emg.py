"""Surface EMG: simulation, the processing chain, and the reference it yields (files: :mod:`pam_envs.recordings`).

The chain, in order (docs/design.md, "References and EMG"): band-pass 20-450 Hz
(Butterworth, order 4, SOS) -> optional 50/60 Hz notch -> full-wave
rectification -> linear envelope (2nd-order Butterworth low-pass, 4 Hz causal
inside an env, 6 Hz zero-phase offline) -> MVC normalization, clip to [0, 1]
-> electromechanical delay (60 ms) -> mapping onto the plant's reference
range (one channel: rest at the bottom of the range, or at zero if the range
is signed; two channels: agonist minus antagonist, signed) -> resampling to
the env's dt -> rate limit. Recordings that are already envelopes (NinaPro
DB1, 100 Hz) skip the band-pass, notch and rectification.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, cast

import numpy as np
import scipy.io
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from pam_envs._checks import array, number
from pam_envs.recordings import PYTHON_NAMES, SAMPLE_RECORDING, EMGRecording, load_recording
from pam_envs.references import ReferenceGenerator, ReferenceSpec, rate_limit

__all__ = [
    "EMG_RATE",
    "POOL_SECONDS",
    "EMGChain",
    "EMGProcessing",
    "EMGReference",
    "butter_sos",
    "process",
    "simulate_activation",
    "simulate_emg",
    "write_sample_recording",
]

EMG_RATE = 2000.0
"""Sampling rate of simulated EMG [Hz]."""
EMG_STD_AT_MVC = 1.0
"""Standard deviation of simulated EMG at full activation [mV]."""


MAX_DELAY, MAX_WARMUP, MAX_POOL = 10.0, 60.0, 3600.0
"""The longest electromechanical delay, filter warm-up and simulated pool [s] the chain accepts: each is simulated
at 2 kHz per episode or per process (an hour of pool is 14 M samples, 115 MB a channel)."""


@dataclass(frozen=True)
class EMGProcessing:
    """Settings of the processing chain.

    Parameters
    ----------
    band : (float, float)
        Band-pass edges [Hz] (Butterworth, order ``band_order``, as SOS).
    band_order : int
        Order of the band-pass.
    notch : float or None
        Mains frequency to notch out [Hz] (50 or 60), or None.
    notch_quality : float
        Quality factor of the notch.
    envelope_cutoff : float or None
        Low-pass cut-off of the linear envelope [Hz]; 4 Hz causal, 6 Hz offline if None.
    delay : float
        Electromechanical delay added to the reference [s].
    mvc : float, sequence of float, or None
        Envelope level of a maximum voluntary contraction per channel
        (signal units); the 99.5th percentile of the recording's envelope if None.
    """

    band: tuple[float, float] = (20.0, 450.0)
    band_order: int = 4
    notch: float | None = 50.0
    notch_quality: float = 30.0
    envelope_cutoff: float | None = None
    delay: float = 0.06
    mvc: float | Sequence[float] | None = None

    def __post_init__(self) -> None:
        band = array("EMGProcessing.band", self.band)
        if band.shape != (2,):
            raise ValueError(f"EMGProcessing.band must be two edges (low, high) [Hz], got {self.band!r}")
        low, high = band
        number("EMGProcessing.band_order", self.band_order, low=1, integer=True)
        number("EMGProcessing.notch_quality", self.notch_quality, low=0.0, low_open=True)
        for name in ("notch", "envelope_cutoff"):
            if getattr(self, name) is not None:
                number(f"EMGProcessing.{name}", getattr(self, name), unit="Hz")
        # An electromechanical delay is 40-100 ms; past a few seconds it only asks for that much more EMG per episode.
        number("EMGProcessing.delay", self.delay, high=MAX_DELAY, unit="s")
        if self.mvc is not None and not np.all(array("EMGProcessing.mvc", self.mvc) > 0):
            raise ValueError(f"EMGProcessing.mvc must be positive envelope levels (signal units) or None, got {self.mvc!r}")
        if not 0 < low < high:
            raise ValueError(f"EMGProcessing.band must satisfy 0 < low < high [Hz], got {self.band}")
        if self.notch is not None and not self.notch > 0:
            raise ValueError(f"EMGProcessing.notch must be a positive frequency [Hz] or None, got {self.notch}")
        if self.envelope_cutoff is not None and not self.envelope_cutoff > 0:
            raise ValueError(f"EMGProcessing.envelope_cutoff must be positive [Hz] or None, got {self.envelope_cutoff}")
        if not self.delay >= 0:
            raise ValueError(f"EMGProcessing.delay must be >= 0 [s], got {self.delay}")

    def cutoff(self, causal: bool) -> float:
        """The envelope's low-pass cut-off.

        Parameters
        ----------
        causal : bool
            Whether the envelope is filtered causally (inside an env) or zero-phase (offline).

        Returns
        -------
        float
            ``envelope_cutoff`` if given, else 4 Hz causal and 6 Hz offline [Hz].
        """
        if self.envelope_cutoff is not None:
            return self.envelope_cutoff
        return 4.0 if causal else 6.0


def simulate_activation(duration: float, rate: float, rng: np.random.Generator) -> NDArray[np.float64]:
    """A smooth random activation profile in [0, 1]: rest, holds, ramps and repeated contractions.

    The profile is a sequence of segments (0.5-2.5 s each) of four kinds drawn
    from ``rng``, joined by raised-cosine transitions and smoothed below 3 Hz.

    Parameters
    ----------
    duration : float
        Length [s].
    rate : float
        Sampling rate [Hz].
    rng : numpy.random.Generator
        Draws the segments.

    Returns
    -------
    ndarray, shape (round(duration * rate),)
    """
    n = max(1, round(duration * rate))
    out = np.empty(0)
    level = 0.0
    while out.size < n:
        length = int(rng.uniform(0.5, 2.5) * rate)
        t = np.arange(length) / rate
        kind = rng.choice(["rest", "hold", "ramp", "repeat"], p=[0.25, 0.3, 0.2, 0.25])
        if kind == "rest":
            target = np.zeros(length)
        elif kind == "hold":
            target = np.full(length, rng.uniform(0.2, 0.9))
        elif kind == "ramp":
            target = np.linspace(rng.uniform(0.0, 0.4), rng.uniform(0.5, 1.0), length)
        else:
            peak, frequency = rng.uniform(0.4, 0.9), rng.uniform(0.5, 1.5)
            target = peak * 0.5 * (1 - np.cos(2 * np.pi * frequency * t))
        blend = min(length, int(0.3 * rate))
        weight = 0.5 * (1 - np.cos(np.pi * np.arange(blend) / blend))
        target[:blend] = level * (1 - weight) + target[:blend] * weight
        out = np.concatenate([out, target])
        level = out[-1]
    return np.clip(signal.sosfiltfilt(butter_sos(2, 3.0, rate), out[:n]), 0.0, 1.0)


def simulate_emg(
    activation: ArrayLike, rate: float, rng: np.random.Generator, *, baseline: float = 0.01, mains: float = 0.05
) -> NDArray[np.float64]:
    """Surface EMG [mV] for activation profiles ``(n,)`` or ``(n, channels)``.

    Activation-modulated Gaussian noise band-limited to 20-450 Hz (standard
    deviation ``EMG_STD_AT_MVC`` at full activation), plus white baseline
    noise of standard deviation ``baseline`` and a 50 Hz mains line of
    amplitude ``mains``.

    Parameters
    ----------
    activation : array_like, shape (n,) or (n, channels)
        Muscle activation in [0, 1] per sample.
    rate : float
        Sampling rate [Hz].
    rng : numpy.random.Generator
        Draws the noise and the mains phase.
    baseline : float
        Standard deviation of the baseline noise [mV].
    mains : float
        Amplitude of the 50 Hz line [mV].

    Returns
    -------
    ndarray, shaped like ``activation``
    """
    activation = np.asarray(activation, dtype=np.float64)
    shape = activation.shape
    activation = activation.reshape(shape[0], -1)
    carrier = signal.sosfilt(butter_sos(4, (20.0, 450.0), rate, "bandpass"), rng.standard_normal(activation.shape), axis=0)
    # Unit variance after the band-pass, so that the activation alone sets the amplitude.
    carrier /= carrier.std(axis=0)
    t = np.arange(shape[0])[:, None] / rate
    phase = rng.uniform(0, 2 * np.pi, activation.shape[1])
    emg = (
        EMG_STD_AT_MVC * activation * carrier
        + baseline * rng.standard_normal(activation.shape)
        + mains * np.sin(2 * np.pi * 50.0 * t + phase)
    )
    return emg.reshape(shape)


def butter_sos(order: int, cutoff: float | tuple[float, float], rate: float, btype: str = "lowpass") -> NDArray[np.float64]:
    """A Butterworth filter as second-order sections; the design is cached (it costs more than filtering an episode).

    Parameters
    ----------
    order : int
        Filter order.
    cutoff : float or (float, float)
        Cut-off [Hz], or band edges for a band-pass.
    rate : float
        Sampling rate [Hz].
    btype : str
        ``"lowpass"``, ``"highpass"`` or ``"bandpass"`` (``scipy.signal.butter``).

    Returns
    -------
    ndarray, shape (n_sections, 6)
        A writable copy (``sosfilt`` wants one).
    """
    return _butter_sos(order, cutoff, rate, btype).copy()  # scipy's sosfilt wants a writable array


@lru_cache(maxsize=64)
def _butter_sos(order: int, cutoff: float | tuple[float, float], rate: float, btype: str) -> NDArray[np.float64]:
    return signal.butter(order, cutoff, btype=btype, fs=rate, output="sos")


@lru_cache(maxsize=16)
def _notch_sos(frequency: float, quality: float, rate: float) -> NDArray[np.float64]:
    return signal.tf2sos(*signal.iirnotch(frequency, quality, fs=rate))


def _filter(sos: NDArray[np.float64], x: NDArray[np.float64], causal: bool) -> NDArray[np.float64]:
    return signal.sosfilt(sos, x, axis=0) if causal else signal.sosfiltfilt(sos, x, axis=0)


def process(
    emg: ArrayLike, rate: float, processing: EMGProcessing = EMGProcessing(), *, causal: bool = True, enveloped: bool = False
) -> dict[str, NDArray[np.float64]]:
    """Run the chain up to the unnormalized envelope; return every stage.

    Parameters
    ----------
    emg : array_like, shape (n,) or (n, channels)
        Raw EMG (or envelopes, with ``enveloped``).
    rate : float
        Sampling rate [Hz].
    processing : EMGProcessing
        Band, notch and envelope settings.
    causal : bool
        ``sosfilt`` (as inside an env) or zero-phase ``sosfiltfilt`` (offline).
    enveloped : bool
        The data are already envelopes: skip band-pass, notch and rectification.

    Returns
    -------
    dict
        ``raw``, ``filtered`` (band-passed and notched), ``rectified`` and ``envelope``.

    Raises
    ------
    ValueError
        If the band-pass reaches the recording's Nyquist frequency (an enveloped recording not marked as such).
    """
    raw = np.asarray(emg, dtype=np.float64)
    if enveloped:
        filtered = rectified = raw
    else:
        low, high = processing.band
        if high >= rate / 2:
            raise ValueError(
                f"a {rate:g} Hz recording cannot be band-passed up to {high:g} Hz; mark it `enveloped` or lower EMGProcessing.band"
            )
        filtered = _filter(butter_sos(processing.band_order, (low, high), rate, "bandpass"), raw, causal)
        if processing.notch is not None:
            filtered = _filter(_notch_sos(processing.notch, processing.notch_quality, rate).copy(), filtered, causal)
        rectified = np.abs(filtered)
    cutoff = processing.cutoff(causal)
    envelope = _filter(butter_sos(2, cutoff, rate), rectified, causal)
    return {"raw": raw, "filtered": filtered, "rectified": rectified, "envelope": envelope}


@dataclass(frozen=True, eq=False)
class EMGChain:
    """Every stage of one episode's EMG reference, for plots and tests.

    Parameters
    ----------
    rate : float
        EMG sampling rate [Hz] of the stages below ``reference``.
    raw, filtered, envelope : ndarray, shape (n, channels)
        The recording (or simulation), band-passed and notched, and its unnormalized envelope.
    activation : ndarray, shape (n, channels)
        The normalized envelope in [0, 1].
    true_activation : ndarray or None
        The simulated activation (None for recordings).
    dt : float
        The env's sample time [s].
    reference : ndarray, shape (n_samples, 1)
        The reference on the env's time base.
    source : str
        Where the EMG came from: ``"simulated EMG"``, the report's demo, or the recording's file, channels and segment.
    channels : tuple of str
        What each column of the EMG stages is: a recording's channel numbers (``"channel 2"``, with
        ``"(agonist)"``/``"(antagonist)"`` on a signed range), or the simulated muscles.
    """

    rate: float
    raw: NDArray[np.float64]
    filtered: NDArray[np.float64]
    envelope: NDArray[np.float64]
    activation: NDArray[np.float64]
    true_activation: NDArray[np.float64] | None
    dt: float
    reference: NDArray[np.float64]
    source: str = "simulated EMG"
    channels: tuple[str, ...] = ()


def _map(activation: NDArray[np.float64], low: NDArray[np.float64], high: NDArray[np.float64]) -> NDArray[np.float64]:
    """Normalized activations ``(n, 1 or 2)`` onto the range (rest at its bottom, or at zero when it is signed)."""
    rest = np.where((low < 0) & (high > 0), 0.0, low)
    if activation.shape[1] >= 2:  # agonist minus antagonist
        drive = activation[:, :1] - activation[:, 1:2]
        return rest + np.where(drive >= 0, drive * (high - rest), drive * (rest - low))
    return rest + activation[:, :1] * (high - rest)


POOL_SECONDS = 300.0
"""The default ``EMGReference(pool=...)``: 300 s of simulated EMG (30 PAM episodes), about 0.4 s to make, 17 MB a channel."""


@dataclass(frozen=True, eq=False)
class _Pool:
    """Every stage of a long simulated recording (display stages in float32), computed once per process."""

    raw: NDArray[np.float32]
    filtered: NDArray[np.float32]
    envelope: NDArray[np.float32]
    normalized: NDArray[np.float64]
    true_activation: NDArray[np.float64]


@dataclass(frozen=True)
class _Hashable:
    """An EMGProcessing as a cache key (its ``mvc`` may be a list)."""

    processing: EMGProcessing
    text: str = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "text", repr(self.processing))  # once: an episode's reset looks the pool up by it

    def __hash__(self) -> int:
        return hash(self.text)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Hashable) and other.text == self.text


@lru_cache(maxsize=4)
def _simulated_pool(channels: int, seconds: float, seed: int, key: _Hashable, causal: bool) -> _Pool:
    processing = key.processing
    rng = np.random.default_rng(seed)
    n = int(np.ceil(seconds * EMG_RATE)) + 1
    true_activation = np.column_stack([simulate_activation(n / EMG_RATE, EMG_RATE, rng) for _ in range(channels)])
    raw = simulate_emg(true_activation, EMG_RATE, rng)
    stages = process(raw, EMG_RATE, processing, causal=causal)
    if processing.mvc is not None:
        mvc = array("EMGProcessing.mvc", processing.mvc, shape=(channels,))
    else:
        mvc = np.full(channels, EMG_STD_AT_MVC * np.sqrt(2 / np.pi))  # the envelope of full activation, in closed form
    normalized = np.clip(stages["envelope"] / mvc, 0.0, 1.0)
    for values in (normalized, true_activation):
        values.setflags(write=False)
    return _Pool(
        raw.astype(np.float32),
        stages["filtered"].astype(np.float32),
        stages["envelope"].astype(np.float32),
        normalized,
        true_activation,
    )


@lru_cache(maxsize=16)
def _pool_reference(
    pool: _Pool, dt: float, low: tuple[float, ...], high: tuple[float, ...], max_rate: float, delay: float
) -> NDArray[np.float64]:
    """A pool's whole reference on an env's time base: delayed, mapped onto the range, rate-limited (cached per env)."""
    times = np.arange(int((pool.normalized.shape[0] - 1) / EMG_RATE / dt) + 1) * dt
    emg_times = np.arange(pool.normalized.shape[0]) / EMG_RATE
    delayed = np.column_stack([np.interp(times - delay, emg_times, column) for column in pool.normalized.T])
    mapped = _map(delayed, np.asarray(low), np.asarray(high))
    reference = rate_limit(mapped, max_rate * dt, mapped[0])
    reference.setflags(write=False)
    return reference


@dataclass(frozen=True, eq=False)
class EMGReference(ReferenceGenerator):
    """A reference derived from EMG through the processing chain.

    Parameters
    ----------
    source : {"simulated", "report"} or EMGRecording
        ``"simulated"``: random activation profiles (one channel, or an
        agonist/antagonist pair when the range is signed) through
        :func:`simulate_emg`. ``"report"``: the report's demo signal, three sinc
        bursts plus ``randn`` noise, low-passed (20 Hz) and smoothed (150 ms). A recording: a
        segment of it, its start drawn from the env's RNG.
    processing : EMGProcessing
        Chain settings.
    causal : bool
        Causal filtering (the default: an env cannot look ahead); False for
        zero-phase offline processing.
    warmup : float
        EMG processed before the episode starts and discarded, so causal
        filters have settled [s].
    pool : float or None
        Simulated EMG only: seconds of EMG simulated and processed once per
        process (from ``pool_seed``; the default, :data:`POOL_SECONDS`), from
        which each episode draws its segment as it would from a recording, its
        reference on the env's time base cached; a reset then costs the time of
        about 20-25 steps instead of 400-490. None simulates every episode
        afresh (``"emg-fresh"``): what ``train.py`` trains on, so that an agent
        never sees the segments the evaluator scores it on.
    pool_seed : int
        Seed of the pool (the same pool in every process: paired episodes stay paired across workers).

    Raises
    ------
    ValueError
        For an unknown source, a negative warm-up, or a recording of more than two channels (choose them).
    """

    source: str | EMGRecording = "simulated"
    processing: EMGProcessing = field(default_factory=EMGProcessing)
    causal: bool = True
    warmup: float = 1.0
    pool: float | None = POOL_SECONDS
    pool_seed: int = 0
    _pool_key: _Hashable = field(init=False, repr=False, compare=False)  # the pool's cache key, set once in __post_init__

    def __post_init__(self) -> None:
        if isinstance(self.source, str) and self.source not in ("simulated", "report"):
            raise ValueError(f"EMGReference source must be 'simulated', 'report' or an EMGRecording, got {self.source!r}")
        if not number("EMGReference `warmup`", self.warmup, high=MAX_WARMUP, unit="s") >= 0:
            raise ValueError(f"`warmup` must be >= 0 [s], got {self.warmup}")
        if not isinstance(self.causal, (bool, np.bool_)):
            raise TypeError(f"EMGReference `causal` must be True or False, got {self.causal!r}")
        if self.pool is not None:
            number("EMGReference `pool`", self.pool, low=0.0, low_open=True, high=MAX_POOL, unit="s")
        number("EMGReference `pool_seed`", self.pool_seed, low=0, integer=True)
        object.__setattr__(self, "_pool_key", _Hashable(self.processing))
        if isinstance(self.source, EMGRecording) and self.source.emg.shape[1] > 2:
            raise ValueError(_too_many_channels(self.source, PYTHON_NAMES) + " (load_recording or EMGReference.from_file)")

    @classmethod
    def from_file(
        cls,
        path: str | Path = SAMPLE_RECORDING,
        *,
        channels: Sequence[int] | None = None,
        rate: float | None = None,
        enveloped: bool | None = None,
        names: Mapping[str, str] = PYTHON_NAMES,
        **options: Any,
    ) -> EMGReference:
        """A reference from a recording on disk.

        Parameters
        ----------
        path : str or Path
            The file (:func:`~pam_envs.recordings.load_recording`); the shipped sample by default.
        channels : sequence of int, optional
            Columns to keep.
        rate : float, optional
            Sampling rate [Hz] when the file does not say.
        enveloped : bool, optional
            Whether the data are already envelopes.
        names : mapping of str to str
            How messages name the arguments (:func:`~pam_envs.recordings.load_recording`).
        **options
            The other fields of :class:`EMGReference` (``processing``, ``causal``, ``warmup``).

        Returns
        -------
        EMGReference

        Raises
        ------
        ValueError
            As :func:`~pam_envs.recordings.load_recording`, or for more than two channels.
        """
        recording = load_recording(path, channels=channels, rate=rate, enveloped=enveloped, names=names)
        if recording.emg.shape[1] > 2:
            raise ValueError(_too_many_channels(recording, names))
        return cls(source=recording, **options)

    def generate(self, spec: ReferenceSpec, rng: np.random.Generator) -> NDArray[np.float64]:
        """One episode's reference: :meth:`chain`'s last stage.

        Parameters
        ----------
        spec : ReferenceSpec
            Length, sample time, range and rate limit.
        rng : numpy.random.Generator
            Draws the simulated EMG, or the segment of a recording.

        Returns
        -------
        ndarray, shape (spec.n_samples, 1)
        """
        if self.source == "simulated" and self.pool is not None and spec.low.size == 1:
            return self._pooled(spec, rng, stages=False).reference  # the chain's reference, without its display stages
        return self.chain(spec, rng).reference

    def chain(self, spec: ReferenceSpec, rng: np.random.Generator) -> EMGChain:
        """Run the whole chain for one episode and keep every stage.

        Parameters
        ----------
        spec : ReferenceSpec
            What the env asks for (one output).
        rng : numpy.random.Generator
            Draws the simulated EMG, or the segment of a recording.

        Returns
        -------
        EMGChain

        Raises
        ------
        ValueError
            For an env with several outputs, or a recording shorter than one episode (with warm-up and delay).
        """
        if spec.low.size != 1:
            raise ValueError(f"EMG references drive one output, the env has {spec.low.size}")
        if self.source == "report":
            return self._report_chain(spec, rng)
        signed = bool(spec.low[0] < 0 < spec.high[0])
        processing = self.processing
        span = spec.duration + spec.dt + processing.delay
        true_activation = None
        if isinstance(self.source, EMGRecording):
            recording = self.source
            rate = recording.rate
            start, needed = self._draw_start(spec, rng)
            # A signed range takes agonist and antagonist; one muscle (a one-sided range) the first channel alone.
            raw = recording.emg[start : start + needed, : 2 if signed else 1]
            enveloped = recording.enveloped
        elif self.pool is not None:
            return self._pooled(spec, rng, stages=True)
        else:
            rate = EMG_RATE
            needed = int(np.ceil((span + self.warmup) * rate)) + 1
            true_activation = np.column_stack([simulate_activation(needed / rate, rate, rng) for _ in range(2 if signed else 1)])
            raw = simulate_emg(true_activation, rate, rng)
            enveloped = False
        stages = process(raw, rate, processing, causal=self.causal, enveloped=enveloped)
        envelope = stages["envelope"]
        if processing.mvc is not None:
            mvc = array("EMGProcessing.mvc", processing.mvc, shape=(envelope.shape[1],))
        elif isinstance(self.source, EMGRecording):
            mvc = np.percentile(
                process(self.source.emg[:, : envelope.shape[1]], rate, processing, causal=self.causal, enveloped=enveloped)[
                    "envelope"
                ],
                99.5,
                axis=0,
            )
        else:
            # Simulated EMG: the envelope of full activation is known in closed form.
            mvc = np.full(envelope.shape[1], EMG_STD_AT_MVC * np.sqrt(2 / np.pi))  # mean of |N(0, s^2)|
        normalized = np.clip(envelope / mvc, 0.0, 1.0)
        # The episode starts after the warm-up; the delay shifts the activation later in time.
        # The warm-up lets the causal filters settle before the episode's first sample.
        first = round(self.warmup * rate)
        emg_times = (np.arange(normalized.shape[0]) - first) / rate
        delayed = np.column_stack([np.interp(spec.times - processing.delay, emg_times, column) for column in normalized.T])
        # The rate limit last: no EMG transient asks the plant for more than its params' reference_max_rate.
        reference = rate_limit(_map(delayed, spec.low, spec.high), spec.max_rate * spec.dt, spec.start)
        window = slice(first, first + round(spec.duration * rate) + 1)
        truth = None if true_activation is None else true_activation[window]
        described = "simulated EMG"
        channels = _roles(envelope.shape[1], signed, None)
        if isinstance(self.source, EMGRecording):
            begin = (start + first) / rate
            channels = _roles(envelope.shape[1], signed, cast(tuple[int, ...], self.source.channels))
            described = f"{Path(self.source.source).name}, {' and '.join(channels)}, {begin:.2f}-{begin + spec.duration:.2f} s"
        return EMGChain(
            rate,
            raw[window],
            stages["filtered"][window],
            envelope[window],
            normalized[window],
            truth,
            spec.dt,
            np.clip(reference, spec.low, spec.high),
            described,
            channels,
        )

    def _pooled(self, spec: ReferenceSpec, rng: np.random.Generator, stages: bool) -> EMGChain:
        """An episode's segment of the process's simulated pool (:data:`POOL_SECONDS`), drawn from ``rng``.

        The pool's reference on this env's time base (delayed, mapped onto the
        range and rate-limited) is computed once per env and cached; an
        episode takes a segment of it, rate-limited again from the env's start
        value (a ramp until it meets the segment, which it then follows).
        """
        signed = bool(spec.low[0] < 0 < spec.high[0])
        key = self._pool_key
        pool = _simulated_pool(2 if signed else 1, cast(float, self.pool), self.pool_seed, key, self.causal)
        base = _pool_reference(pool, spec.dt, tuple(spec.low), tuple(spec.high), float(spec.max_rate[0]), self.processing.delay)
        first = int(np.ceil(self.warmup / spec.dt))  # the pool's first warm-up is its filters' settling time
        if base.shape[0] - first < spec.n_samples:
            raise ValueError(
                f"EMGReference pool of {self.pool:g} s is shorter than one episode ({spec.duration:.3g} s plus "
                f"{self.warmup:g} s warm-up and {self.processing.delay:g} s delay); give a longer `pool`"
            )
        start = int(rng.integers(first, base.shape[0] - spec.n_samples + 1))
        reference = rate_limit(base[start : start + spec.n_samples], spec.max_rate * spec.dt, spec.start)
        begin = start * spec.dt
        window = slice(round(begin * EMG_RATE), round(begin * EMG_RATE) + round(spec.duration * EMG_RATE) + 1)
        window = window if stages else slice(0, 0)
        return EMGChain(
            EMG_RATE,
            pool.raw[window].astype(np.float64),
            pool.filtered[window].astype(np.float64),
            pool.envelope[window].astype(np.float64),
            pool.normalized[window],
            pool.true_activation[window],
            spec.dt,
            np.clip(reference, spec.low, spec.high),
            f"simulated EMG, {begin:.2f}-{begin + spec.duration:.2f} s of a {self.pool:g} s pool",
            _roles(pool.normalized.shape[1], signed, None),
        )

    def _draw_start(self, spec: ReferenceSpec, rng: np.random.Generator) -> tuple[int, int]:
        """The first sample of a recording's segment (warm-up included) drawn from ``rng``, and the segment's length."""
        recording = cast(EMGRecording, self.source)
        needed = int(np.ceil((spec.duration + spec.dt + self.processing.delay + self.warmup) * recording.rate)) + 1
        if recording.emg.shape[0] < needed:
            raise ValueError(
                f"EMG recording {recording.source} lasts {recording.duration:.3g} s, shorter than one episode "
                f"({spec.duration:.3g} s plus {self.warmup:g} s warm-up and {self.processing.delay:g} s delay); "
                "use a longer recording or a shorter `duration`"
            )
        return int(rng.integers(0, recording.emg.shape[0] - needed + 1)), needed

    def segment(self, spec: ReferenceSpec, rng: np.random.Generator) -> tuple[float, float] | None:
        """Where in the recording an episode's reference comes from: what :meth:`chain` draws from the same ``rng``.

        Parameters
        ----------
        spec : ReferenceSpec
        rng : numpy.random.Generator
            In the state :meth:`generate` gets it (e.g. ``default_rng(env.stream_seeds["reference"])``).

        Returns
        -------
        (float, float) or None
            Start and end [s] in the recording of the reference's samples (after the warm-up, preview included); None for simulated EMG.
        """
        if not isinstance(self.source, EMGRecording):
            return None
        start, _ = self._draw_start(spec, rng)
        begin = (start + round(self.warmup * self.source.rate)) / self.source.rate
        return begin, begin + spec.duration

    def _report_chain(self, spec: ReferenceSpec, rng: np.random.Generator) -> EMGChain:
        """The report's demo: three sinc bursts plus randn noise, low-passed (20 Hz) and smoothed (150 ms moving average)."""
        rate = 1000.0
        t = np.arange(round(spec.duration * rate) + 1) / rate
        centres, widths, heights = (0.25, 0.5, 0.75), (0.08, 0.05, 0.1), (1.0, -0.7, 0.8)
        bursts = np.sum([h * np.sinc((t - c * spec.duration) / w) for c, w, h in zip(centres, widths, heights)], axis=0)
        raw = bursts + 0.3 * rng.standard_normal(t.size)
        filtered = signal.sosfiltfilt(butter_sos(4, 20.0, rate), raw)
        smooth = np.convolve(filtered, np.ones(150) / 150, mode="same")
        centre, half = 0.5 * (spec.low + spec.high), 0.45 * (spec.high - spec.low)
        scaled = centre + half * smooth / np.abs(smooth).max()
        reference = np.interp(spec.times, t, scaled)[:, None]
        return EMGChain(
            rate,
            raw[:, None],
            filtered[:, None],
            smooth[:, None],
            (smooth / np.abs(smooth).max())[:, None],
            bursts[:, None],
            spec.dt,
            np.clip(reference, spec.low, spec.high),
            "the report's demo signal",
            ("demo signal",),
        )


def _roles(count: int, signed: bool, channels: tuple[int, ...] | None) -> tuple[str, ...]:
    """What each EMG column is: a recording's channel number (its role on a signed range), or a simulated muscle."""
    roles = ("agonist", "antagonist") if signed else ("muscle",)
    if channels is None:
        return roles[:count]
    return tuple(f"channel {channels[j]}" + (f" ({roles[j]})" if signed else "") for j in range(count))


def _too_many_channels(recording: EMGRecording, names: Mapping[str, str]) -> str:
    """The message for a recording of more than two channels, naming what to pass in the caller's words."""
    return (
        f"EMG recording {recording.source} has {recording.emg.shape[1]} channels; the reference uses one (two, agonist "
        f"and antagonist, for a signed range): choose them with {names['channel']} or {names['channels']}"
    )


def write_sample_recording(path: str | Path = SAMPLE_RECORDING, *, seed: int = 0, duration: float = 12.0) -> Path:
    """Write the shipped sample: simulated agonist/antagonist EMG, NinaPro layout (``emg``, ``stimulus``, ``restimulus``, ``frequency``).

    Parameters
    ----------
    path : str or Path
        The ``.mat`` to write (its folder is created).
    seed : int
        Seed of the simulation (0 made the shipped file).
    duration : float
        Length [s].

    Returns
    -------
    Path
    """
    rng = np.random.default_rng(seed)
    n = int(duration * EMG_RATE)
    activation = np.column_stack([simulate_activation(duration, EMG_RATE, rng) for _ in range(2)])
    emg = simulate_emg(activation, EMG_RATE, rng)
    moving = (activation.max(axis=1) > 0.1).astype(np.int8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scipy.io.savemat(
        path,
        {"emg": emg.astype(np.float32), "stimulus": moving[:n, None], "restimulus": moving[:n, None], "frequency": EMG_RATE},
        do_compression=True,
    )
    return path
