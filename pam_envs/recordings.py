"""EMG recordings: loading files (NinaPro-style ``.mat``, ``.csv``, ``.npy``) into :class:`EMGRecording`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.io
from numpy.typing import NDArray

__all__ = ["SAMPLE_RECORDING", "EMGRecording", "load_recording"]

SAMPLE_RECORDING = Path(__file__).parent / "data" / "sample_emg.mat"
"""A 12 s, 2-channel (agonist, antagonist) recording at 2 kHz made by ``emg.write_sample_recording`` (NinaPro layout)."""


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

    Raises
    ------
    ValueError
        For an empty array, a NaN or infinite sample, a constant channel, or a non-positive rate.
    """

    emg: NDArray[np.float64]
    rate: float
    enveloped: bool = False
    stimulus: NDArray[np.int_] | None = None
    source: str = "array"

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
        if not self.rate > 0:
            raise ValueError(f"EMG sampling rate must be positive [Hz], got {self.rate}")
        flat = [int(c) for c in np.flatnonzero(np.ptp(emg, axis=0) == 0)]
        if flat and emg.shape[0] > 1:
            # A constant channel has no envelope: its MVC is 0 and the normalized activation 0 / 0.
            raise ValueError(
                f"EMG in {self.source} is constant in channel(s) {flat} (e.g. all zero: an unplugged electrode); "
                "it carries no EMG: choose other channels"
            )
        object.__setattr__(self, "emg", emg)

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

    Returns
    -------
    EMGRecording

    Raises
    ------
    ValueError
        For an unknown extension, a missing key or rate, an empty array, a
        NaN sample, a constant channel, a channel that does not exist, or a
        file that cannot be read (truncated, another format); each message names the file and says what is expected.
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
    try:
        return _load(path, suffix, channels, rate, enveloped, key)
    except (OSError, EOFError, UnicodeDecodeError, scipy.io.matlab.MatReadError) as error:
        raise ValueError(
            f"cannot read the EMG recording {path} ({type(error).__name__}: {error}); is it complete and of its extension's format?"
        ) from None


def _load(
    path: Path, suffix: str, channels: Sequence[int] | None, rate: float | None, enveloped: bool | None, key: str
) -> EMGRecording:
    stimulus = None
    if suffix == ".mat":
        data = scipy.io.loadmat(path)
        if key not in data:
            found = sorted(k for k in data if not k.startswith("__"))
            raise ValueError(
                f"{path.name} has no key {key!r}: a NinaPro-style .mat needs '{key}' (samples x channels), optionally 'frequency' and 'stimulus'/'restimulus'; found {found}"
            )
        emg = data[key]
        if rate is None and "frequency" in data:
            rate = float(np.squeeze(data["frequency"]))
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
            emg = np.load(path)
        except ValueError as error:
            raise ValueError(f"cannot read the EMG recording {path} as a .npy array: {error}") from None
    if rate is None:
        raise ValueError(f"the sampling rate of {path.name} is unknown: pass `rate` [Hz] (or store 'frequency' in the .mat)")
    emg = np.asarray(emg, dtype=np.float64)
    if emg.ndim == 2 and channels is not None:
        missing = [c for c in channels if not -emg.shape[1] <= c < emg.shape[1]]
        if missing:
            raise ValueError(f"{path.name} has {emg.shape[1]} channel(s); channels {missing} do not exist")
        emg = emg[:, list(channels)]
    if enveloped is None:
        enveloped = rate < 1000.0
    return EMGRecording(emg, float(rate), bool(enveloped), stimulus, source=path.name)
