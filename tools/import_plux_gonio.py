"""Convert PLUX's goniometer sample of arm flexion (in the ``biosignalsnotebooks`` wheel, MIT) into ``pam_envs/data/elbow_angle.mat``.

    pip download biosignalsnotebooks==0.6.14 --no-deps -d /tmp/plux && unzip -q /tmp/plux/*.whl -d /tmp/plux
    pip install h5py   # for this conversion only: pam_envs reads the .mat it writes with scipy
    python tools/import_plux_gonio.py /tmp/plux/biosignalsnotebooks/notebook_files/osf_files/signal_samples/gonio_arm_flex.h5

The source is an OpenSignals HDF5 file of a biosignalsplux device: two goniometer channels at 1000 Hz and 16 bits,
recorded on 2018-07-06 (its ``gonio_arm_flex_info.json``: "A conventional goniometer signal containing events related
with flexion/extension movements and ulnar/radial deviations"). Channel 1 is the flexion angle: four cycles from about
5 deg to about 122 deg and back in 18.75 s. Its raw counts become degrees with the transfer function of PLUX's GON
sensor datasheet, as the biosignalsnotebooks notebook "Goniometer Sensor - Unit Conversion" writes it:
``(VCC / (2**n - 1) * ADC - VCC / 2) / (VCC / 2 * 606e-5)``, VCC = 3 V. The angle is then averaged over 10 ms blocks
(100 Hz, the elbow's control rate; the movement has no content near 50 Hz) and written with the source's SHA-256.
"""

from __future__ import annotations

from pathlib import Path

import scipy.io
from _opensignals import arguments, read_channel

OUTPUT = Path(__file__).resolve().parents[1] / "pam_envs" / "data" / "elbow_angle.mat"
VCC = 3.0
BLOCK = 10  # samples of 1 ms averaged into one of 10 ms


def main() -> None:
    args = arguments(__doc__.splitlines()[0], "gonio_arm_flex.h5", OUTPUT)
    raw, rate, bits, digest = read_channel(args.source, "channel_1", "GONIO")
    degrees = (VCC / (2**bits - 1) * raw.ravel() - VCC / 2) / (VCC / 2 * 606e-5)
    blocks = degrees[: degrees.size // BLOCK * BLOCK].reshape(-1, BLOCK).mean(axis=1)
    scipy.io.savemat(args.output, {"angle_deg": blocks, "frequency": rate / BLOCK, "source_sha256": digest}, do_compression=True)
    print(f"{args.output}: {blocks.size} samples at {rate / BLOCK:g} Hz, {blocks.min():.1f} to {blocks.max():.1f} deg")


if __name__ == "__main__":
    main()
