"""Convert PLUX's biceps EMG sample (shipped in the ``biosignalsnotebooks`` wheel, MIT) into ``pam_envs/data/biceps_emg.mat``.

    pip download biosignalsnotebooks==0.6.14 --no-deps -d /tmp/plux && unzip -q /tmp/plux/*.whl -d /tmp/plux
    pip install h5py   # for this conversion only: pam_envs reads the .mat it writes with scipy
    python tools/import_plux_emg.py /tmp/plux/biosignalsnotebooks/notebook_files/osf_files/signal_samples/emg_fatigue.h5

The source is an OpenSignals HDF5 file: one EMG channel of a bioplux device at 1000 Hz and 12 bits, recorded on
2017-05-30 on the biceps brachii during cyclic flexion and extension of the elbow (its ``emg_fatigue_info.json``).
Its raw ADC counts become millivolts with PLUX's EMG transfer function as ``biosignalsnotebooks.conversion.raw_to_phy``
writes it for a bioplux (``(raw * VCC / 2**bits - VCC / 2) / gain``, VCC = 3 V, gain 1); the .mat file has the
NinaPro layout :func:`pam_envs.recordings.load_recording` reads (``emg``: samples x channels, ``frequency`` [Hz]) and
the source's SHA-256, which ``pam_envs/data/README.md`` quotes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io
from _opensignals import arguments, read_channel

OUTPUT = Path(__file__).resolve().parents[1] / "pam_envs" / "data" / "biceps_emg.mat"
VCC, GAIN = 3.0, 1.0


def main() -> None:
    args = arguments(__doc__.splitlines()[0], "emg_fatigue.h5", OUTPUT)
    raw, rate, bits, digest = read_channel(args.source, "channel_2", "EMG")
    millivolts = (raw * VCC / 2**bits - VCC / 2) / GAIN
    scipy.io.savemat(
        args.output,
        {"emg": millivolts.astype(np.float32), "frequency": rate, "source_sha256": digest},
        do_compression=True,
    )
    print(
        f"{args.output}: {millivolts.shape[0]} samples at {rate:g} Hz ({millivolts.shape[0] / rate:.1f} s), source sha256 {digest}"
    )


if __name__ == "__main__":
    main()
