"""One set of floating-point kernels for the tests on every x86-64 machine; import before numpy or torch.

OpenBLAS (numpy's and SciPy's BLAS and LAPACK) picks its kernels by CPU at
load (Haswell, SkylakeX, Zen, ...), and MKL (torch's BLAS) takes other code
paths on Intel and AMD; their last bits differ, and a closed loop with
saturation or active constraints carries a last-bit difference into the
fourth or fifth digit of its metrics (measured: an AMD EPYC with OpenBLAS's
Zen kernels moved 58 metrics of tests/data/fixed_run_episodes.csv, written
on an Intel machine, by 1e-9 to 1.1e-3 relative; with ``OPENBLAS_CORETYPE=SkylakeX``
every row but the agents' was equal again). Pinned here: OpenBLAS's Haswell
kernels (any x86-64 CPU with AVX2 runs them), MKL's conditional numerical
reproducibility (``MKL_CBWR=COMPATIBLE``, the same results on Intel and AMD)
and torch's AVX2 kernels. The variables are read when the libraries load,
so this module runs first (``conftest.py``, and ``test_fixed_run.py`` as a
script). A value already set in the environment wins.
"""

import os

PINNED = {"OPENBLAS_CORETYPE": "Haswell", "MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "avx2"}

for _name, _value in PINNED.items():
    os.environ.setdefault(_name, _value)
