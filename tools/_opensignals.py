"""What the PLUX import scripts share: their command line and one channel of an OpenSignals HDF5 file."""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np
from numpy.typing import NDArray


def arguments(description: str, source: str, output: Path) -> argparse.Namespace:
    """``source`` (the file the script converts, named in the help) and ``--output`` (default ``output``)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("source", type=Path, help=f"{source} of biosignalsnotebooks 0.6.14")
    parser.add_argument("--output", type=Path, default=output)
    return parser.parse_args()


def read_channel(source: Path, channel: str, sensor: str) -> tuple[NDArray[np.float64], float, int, str]:
    """One channel's raw counts, its sampling rate [Hz], its bits and the file's SHA-256 (h5py, for the conversion only).

    The channel's ``sensor`` attribute must be ``sensor`` (``EMG``, ``GONIO``): a file of another sensor is refused.
    """
    import h5py

    with h5py.File(source) as stream:
        (device,) = stream.values()
        data = device["raw"][channel]
        if data.attrs["sensor"] != sensor:
            raise SystemExit(f"{source}: {channel} is a {data.attrs['sensor']} channel, not {sensor}")
        raw = np.asarray(data, dtype=np.float64)
        rate = float(device.attrs["sampling rate"])
        channels = sorted(k for k in device["raw"] if k.startswith("channel_"))
        bits = int(device.attrs["resolution"][channels.index(channel)])  # one resolution per recorded channel
    return raw, rate, bits, hashlib.sha256(source.read_bytes()).hexdigest()
