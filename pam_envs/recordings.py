"""EMG recordings: loading files (NinaPro-style ``.mat``, ``.csv``, ``.npy``) into :class:`EMGRecording`."""

from __future__ import annotations

import math
import pickle
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import scipy.io
from numpy.typing import NDArray

from pam_envs.references import ReferenceGenerator, ReferenceSpec

__all__ = [
    "PYTHON_NAMES",
    "RECORDED_EMG",
    "RECORDED_JOINT",
    "SAMPLE_RECORDING",
    "EMGRecording",
    "JointRecording",
    "load_recording",
]

PYTHON_NAMES: Mapping[str, str] = {
    "rate": "`rate=` [Hz]",
    "channel": "`channels=[k]`",
    "channels": "`channels=[agonist, antagonist]`",
}
"""How messages name what to pass, in Python's words; ``evaluate.py`` passes its flags' (``--emg-rate``, ``--emg-channel``)."""

SAMPLE_RECORDING = Path(__file__).parent / "data" / "sample_emg.mat"
"""A 12 s, 2-channel (agonist, antagonist) simulated sample at 2 kHz made by ``emg.write_sample_recording`` (NinaPro
layout): not a recording of anyone, despite the scenario's name (``emg-file``)."""
RECORDED_EMG = Path(__file__).parent / "data" / "biceps_emg.mat"
"""A recorded surface EMG: the biceps brachii of one person during 24 cycles of elbow flexion and extension, 126.9 s
at 1 kHz, one channel (PLUX's ``emg_fatigue`` sample of ``biosignalsnotebooks`` 0.6.14, MIT; provenance, licence and
conversion in ``pam_envs/data/README.md``). The benchmark's ``emg-file`` task runs it."""
RECORDED_JOINT = Path(__file__).parent / "data" / "elbow_angle.mat"
"""A recorded joint angle: four cycles of arm flexion from about 5 to 122 deg and back in 18.75 s, a goniometer at
1 kHz averaged to 100 Hz (PLUX's ``gonio_arm_flex`` sample of ``biosignalsnotebooks`` 0.6.14, MIT; provenance, licence
and conversion in ``pam_envs/data/README.md``). The ``joint-file`` reference (:class:`JointRecording`) plays it."""


@lru_cache(maxsize=4)
def _joint_angle(path: str) -> tuple[NDArray[np.float64], float]:
    data = scipy.io.loadmat(path)
    return np.asarray(data["angle_deg"], dtype=np.float64).ravel(), float(np.asarray(data["frequency"]).ravel()[0])


@dataclass(frozen=True)
class JointRecording(ReferenceGenerator):
    """A recorded joint angle as the reference (``"joint-file"``): each episode a segment, scaled onto the reference range.

    The segment's start is drawn from the env's RNG; past the recording's end the last sample is held. The recording's
    own range (its least to its largest angle) maps onto the env's reference range, so on ``PAMExo-v0`` (15-125 deg)
    the recorded 4-124 deg flexion is the elbow's angle within 8 %, and on the other envs it is the movement's shape.
    It is not rate-limited: the recorded flexion reaches about 150 deg/s, past the elbow's 90 deg/s bound.

    Parameters
    ----------
    path : str
        A ``.mat`` file with ``angle_deg`` (samples) and ``frequency`` [Hz] (:data:`RECORDED_JOINT`'s layout).
    """

    path: str = str(RECORDED_JOINT)

    def generate(self, spec: ReferenceSpec, rng: np.random.Generator) -> NDArray[np.float64]:
        """A segment of the recording on the env's time grid and in its reference range.

        Parameters
        ----------
        spec : ReferenceSpec
        rng : numpy.random.Generator
            Draws the segment's start.

        Returns
        -------
        ndarray, shape (spec.n_samples, n)
        """
        angle, rate = _joint_angle(self.path)
        recorded = angle.size / rate
        start = rng.uniform(0.0, max(recorded - spec.duration, 0.0))
        values = np.interp(start + spec.times, np.arange(angle.size) / rate, angle)
        unit = (values - angle.min()) / (angle.max() - angle.min())
        return spec.low + unit[:, None] * (spec.high - spec.low)


@dataclass(frozen=True, eq=False)
class EMGRecording:
    """EMG samples of one recording.

    Parameters
    ----------
    emg : ndarray, shape (n, channels) or (n,)
        The samples (signal units, e.g. mV).
    rate : float
        Sampling rate [Hz].
    enveloped : bool
        Already rectified and smoothed (NinaPro DB1): the chain skips band-pass, notch and rectification.
    stimulus : ndarray of int, optional
        Movement labels per sample (NinaPro ``stimulus``/``restimulus``).
    source : str
        Where the samples came from, for messages.
    channels : tuple of int, optional
        Which of the source's channels (columns) each column is (``(0, 1, ...)`` if None): what figures and summaries call them.

    Raises
    ------
    ValueError
        For an empty array, a NaN or infinite sample, a constant channel, or a rate that is not a finite positive number.
    """

    emg: NDArray[np.float64]
    rate: float
    enveloped: bool = False
    stimulus: NDArray[np.int_] | None = None
    source: str = "array"
    channels: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        emg = np.asarray(self.emg, dtype=np.float64)
        emg = emg[:, None] if emg.ndim == 1 else emg
        if emg.ndim != 2 or emg.size == 0:
            raise ValueError(f"EMG in {self.source} is empty or not (samples, channels): shape {np.shape(self.emg)}")
        bad = np.argwhere(~np.isfinite(emg))
        if bad.size:
            raise ValueError(
                f"EMG in {self.source} has a NaN or infinite sample at (sample, channel) = {tuple(bad[0].tolist())}; clean or interpolate it first"
            )
        if not (isinstance(self.rate, (int, float, np.integer, np.floating)) and math.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"EMG sampling rate of {self.source} must be a finite positive number [Hz], got {self.rate!r}")
        flat = [int(c) for c in np.flatnonzero(np.ptp(emg, axis=0) == 0)]
        if flat and emg.shape[0] > 1:
            # A constant channel has no envelope: its MVC is 0 and the normalized activation 0 / 0.
            raise ValueError(
                f"EMG in {self.source} is constant in channel(s) {flat} (e.g. all zero: an unplugged electrode); "
                "it carries no EMG: choose other channels"
            )
        object.__setattr__(self, "emg", emg)
        channels = tuple(range(emg.shape[1])) if self.channels is None else tuple(int(c) for c in self.channels)
        if len(channels) != emg.shape[1]:
            raise ValueError(f"`channels` must name each of the {emg.shape[1]} columns of {self.source}, got {self.channels}")
        object.__setattr__(self, "channels", channels)

    @property
    def duration(self) -> float:
        """Length [s]."""
        return self.emg.shape[0] / self.rate


def load_recording(
    path: str | Path,
    *,
    channels: Sequence[int] | None = None,
    rate: float | None = None,
    enveloped: bool | None = None,
    key: str = "emg",
    names: Mapping[str, str] = PYTHON_NAMES,
) -> EMGRecording:
    """Load EMG from ``.mat`` (NinaPro layout), ``.csv`` or ``.npy``.

    Parameters
    ----------
    path : str or Path
        The file. A ``.mat`` file needs the key ``key`` (samples x channels)
        and may hold ``frequency`` [Hz] and ``stimulus`` / ``restimulus``
        (movement labels); ``.csv`` (comma-separated, optional header row) and
        ``.npy`` hold the samples only.
    channels : sequence of int, optional
        Columns to keep; all if None.
    rate : float, optional
        Sampling rate [Hz]; required unless a ``.mat`` file has ``frequency``.
    enveloped : bool, optional
        Whether the data are already envelopes; by default, when the rate is
        below 1 kHz (NinaPro DB1's 100 Hz), which leaves no room for the 20-450 Hz band.
    key : str
        The samples' key in a ``.mat`` file.
    names : mapping of str to str
        How messages name what to pass: ``"rate"``, ``"channel"`` (one) and
        ``"channels"`` (two); :data:`PYTHON_NAMES` by default.

    Returns
    -------
    EMGRecording

    Raises
    ------
    ValueError
        For an unknown extension, a missing key or rate, a rate that is not a
        finite positive number, an empty array, a NaN sample, a constant
        channel, a channel that does not exist or is not an integer, or a file
        that cannot be read (truncated, corrupt, another format); each message
        names the file and says what is expected.
    FileNotFoundError
        For a path with no file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".mat", ".csv", ".npy"):
        raise ValueError(
            f"unknown EMG file extension {path.suffix!r} of {path.name}; expected .mat (NinaPro layout), .csv or .npy"
        )
    if not path.is_file():
        raise FileNotFoundError(f"no EMG recording at {path}")
    if channels is not None:
        picked = list(channels)
        if not picked or any(isinstance(c, bool) or not isinstance(c, (int, np.integer)) for c in picked):
            raise ValueError(
                f"channels of {path.name} must be column numbers (integers), got {picked}: give {names['channel']} or {names['channels']}"
            )
    return _load(path, suffix, channels, rate, enveloped, key, names)


_CORRUPT = (OSError, EOFError, UnicodeDecodeError, ValueError, TypeError, KeyError, IndexError, zlib.error, struct.error)
"""What a reader raises on a file it cannot parse (scipy's .mat reader alone raises most of these on a garbled file)."""


def _kind(error: BaseException) -> str:
    """An error's type as its module names it (``zlib.error``, not ``error``)."""
    kind = type(error)
    return kind.__name__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__name__}"


def _load(
    path: Path,
    suffix: str,
    channels: Sequence[int] | None,
    rate: float | None,
    enveloped: bool | None,
    key: str,
    names: Mapping[str, str],
) -> EMGRecording:
    stimulus = None
    if suffix == ".mat":
        try:
            data = scipy.io.loadmat(path)
        except (*_CORRUPT, scipy.io.matlab.MatReadError) as error:
            raise ValueError(
                f"cannot read the EMG recording {path} ({_kind(error)}: {error}); is it a complete MATLAB .mat file?"
            ) from None
        if key not in data:
            found = sorted(k for k in data if not k.startswith("__"))
            raise ValueError(
                f"{path.name} has no key {key!r}: a NinaPro-style .mat needs '{key}' (samples x channels), optionally 'frequency' and 'stimulus'/'restimulus'; found {found}"
            )
        emg = data[key]
        if rate is None and "frequency" in data:
            try:
                rate = float(np.squeeze(data["frequency"]))
            except (TypeError, ValueError):
                raise ValueError(f"{path.name}'s 'frequency' is not one number: {data['frequency']!r}") from None
            if not (math.isfinite(rate) and rate > 0):
                raise ValueError(
                    f"{path.name}'s 'frequency' is {rate:g}, not a sampling rate [Hz]; give the right one with {names['rate']}"
                )
        for label in ("restimulus", "stimulus"):
            if label in data:
                stimulus = np.asarray(data[label]).reshape(-1)
                break
    elif suffix == ".csv":
        try:
            emg = np.loadtxt(path, delimiter=",", ndmin=2)
        except ValueError:
            try:  # a header row
                emg = np.loadtxt(path, delimiter=",", ndmin=2, skiprows=1)
            except ValueError as error:
                raise ValueError(f"cannot read the EMG recording {path} as comma-separated numbers: {error}") from None
    else:
        try:
            emg = np.load(path, allow_pickle=False)
        except (*_CORRUPT, pickle.UnpicklingError) as error:
            raise ValueError(f"cannot read the EMG recording {path} as a .npy array ({_kind(error)}: {error})") from None
    if rate is None:
        raise ValueError(
            f"the sampling rate of {path.name} is unknown: give it with {names['rate']} (or store 'frequency' in a .mat)"
        )
    try:
        emg = np.asarray(emg, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path.name} does not hold numbers (samples x channels)") from None
    emg = emg[:, None] if emg.ndim == 1 else emg
    picked = list(range(emg.shape[1])) if emg.ndim == 2 else []
    if emg.ndim == 2 and channels is not None:
        missing = [c for c in channels if not 0 <= c < emg.shape[1]]
        if missing:
            raise ValueError(
                f"{path.name} has {emg.shape[1]} channel(s), numbered 0-{emg.shape[1] - 1}; channel(s) {missing} do not exist: "
                f"give {names['channel']} or {names['channels']} with numbers among them"
            )
        picked = [int(c) for c in channels]
        emg = emg[:, picked]
    if enveloped is None:
        enveloped = rate < 1000.0
    return EMGRecording(emg, float(rate), bool(enveloped), stimulus, source=path.name, channels=tuple(picked) or None)
