"""A fixed run's numbers must not move: ``episodes.csv`` against a stored one.

``tests/data/fixed_run_episodes.csv`` holds DCMotor-v0, PAM-v0 and
PAMNonlinear-v0, scenarios step and emg, every controller each env can run
plus the shipped agents, seeds 0-2. Timing columns are not compared.

It is regenerated only when a change means to move these numbers
(``python tests/test_fixed_run.py``), and each time the reason is written here:

- 34ea6d0: written by evaluate.py before the redesign (the redesign reproduced it).
- Issue 13: ``mpc-of`` and ``lqr-of`` estimate the presets' load disturbance
  (``Tuning.disturbance_model="load"``) instead of output offsets, and the
  muscle presets' MPCs weigh valve moves (``Weights.input_rate = (0.1,)``):
  every mpc-of / lqr-of row and the muscles' MPC, adaptive and scheduled
  MPC rows moved; LQR, PID and the agents stayed exact and Koopman MPC
  within 6.5e-8 relative (checked against the previous file before it was replaced).
  Then, in the same issue, the offset-free estimators measure the plant's
  outputs instead of every state (robust to electrical model errors on the
  motor): only the mpc-of and lqr-of rows moved.
- Issue 18: DAQP is the MPC family's default solver (OSQP before). Against the
  previous file: LQR, PID and the agents exact; MPC, mpc-of, adaptive,
  scheduled and Koopman MPC within 2.8e-5 relative on every metric but two
  kinds: the DC motor's current violations of mpc and mpc-of on one step
  episode went from 0.002 of the steps (excesses within OSQP's 1e-6
  tolerance) to none, and adaptive MPC's steady-state error on a step moved
  from 1.13804e-9 to 1.13866e-9 mm (5.4e-4 relative of a value at rounding level).
  Then, in the same issue, the linear envs sum ``[x+, y+] = M z`` term by term
  (the batched env's identity with the single env) instead of by BLAS: the
  nonlinear muscle's rows and every metric above 1e-6 stayed within 2e-13
  relative; the DC motor's steady-state errors, about -1.8e-7 rad/s, moved by
  1.7e-14 rad/s (9.5e-7 relative).
- 2026-12-21: the file was written on an Intel machine, whose kernels (OpenBLAS's
  SkylakeX, MKL's Intel path) an AMD EPYC does not take: there 58 metrics
  differed by 1e-9 to 1.1e-3 relative (agents most, float32 networks in closed
  loop), with no code changed. The tests now pin the kernels (``tests/kernels.py``:
  OpenBLAS Haswell, ``MKL_CBWR=COMPATIBLE``, torch AVX2) and the file was
  rewritten under them: against the Intel file, LQR within 6.2e-9 relative (a
  steady-state error at rounding level), PID, adaptive, scheduled and Koopman MPC
  within 2.1e-13, MPC and mpc-of within 2.7e-9, lqr-of within 2.0e-5, the agents within 3.4e-3 (TD3 on the
  muscle's EMG, mean |du/dt|). With numpy's AVX-512 loops switched off
  (``NPY_DISABLE_CPU_FEATURES``) the pinned run was equal to the bit.
- Issue 18: the ``emg`` reference draws each episode from a 300 s pool of
  simulated EMG made once per process (``EMGReference(pool=POOL_SECONDS)``,
  the default now) instead of simulating it afresh (``emg-fresh``): every
  ``emg`` row moved, every ``step`` row stayed exact (timing columns aside).

It must be run with those kernels: ``python -m pytest`` loads them from
``conftest.py``, and ``python tests/test_fixed_run.py`` (regenerating) imports ``kernels`` first.
"""

import kernels  # noqa: F401, I001  (first: the pinned BLAS kernels, also when run as a script)

import csv
import math
import sys
from pathlib import Path

import pytest

if __name__ == "__main__":  # run as a script (regenerating): the repository root holds evaluate.py
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import evaluate
from controllers.registry import display_name

STORED = "tests/data/fixed_run_episodes.csv"
RUNS = {
    "linear": ["--envs", "DCMotor-v0", "PAM-v0", "--controllers", "lqr", "mpc", "pid", "mpc-of", "lqr-of"],
    "nonlinear": [
        "--envs",
        "PAMNonlinear-v0",
        "--controllers",
        "lqr",
        "mpc",
        "pid",
        "mpc-of",
        "lqr-of",
        "adaptive-mpc",
        "scheduled-mpc",
        "koopman-mpc",
    ],
}
COMMON = ["--scenarios", "step", "emg", "--seeds", "3", "--no-plots", "--workers", "2"]
EXACT = {"lqr", "lqr-of", "pid"}
"""Closed-form controllers: equal to 1e-9 relative. The rest solve QPs to 1e-6 (or run float32 networks): 1e-6."""
KEYS = ("env", "scenario", "controller", "seed")


def read(path):
    with open(path) as stream:
        return {tuple(display_name(r[k]) if k == "controller" else r[k] for k in KEYS): r for r in csv.DictReader(stream)}


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fixed")
    rows = {}
    for run, arguments in RUNS.items():
        assert evaluate.main([*arguments, *COMMON, "--output", str(folder), "--run", run]) == 0
        rows.update(read(folder / run / "episodes.csv"))
    return rows


def test_the_fixed_run_has_the_stored_episodes(fresh):
    stored = read(STORED)
    assert sorted(fresh) == sorted(stored), set(fresh) ^ set(stored)


def test_every_metric_of_the_fixed_run_equals_the_stored_one(fresh):
    stored = read(STORED)
    worst = {}
    for key, old in stored.items():
        new = fresh[key]
        tolerance = 1e-9 if key[2] in EXACT else 1e-6
        for column, before in old.items():
            if column in KEYS or column.startswith("predict_") or before == "":
                continue
            after = new.get(column, "")
            assert after != "", f"{key}: column {column} is missing"
            x, y = float(before), float(after)
            if math.isnan(x) or math.isnan(y):
                assert math.isnan(x) and math.isnan(y), f"{key} {column}: {x} before, {y} now"
                continue
            error = abs(x - y) / max(abs(x), abs(y), 1e-300) if x != y else 0.0
            assert error <= tolerance, f"{key} {column}: {x!r} before, {y!r} now ({error:.2e} relative, {tolerance:g} allowed)"
            worst[key[2]] = max(worst.get(key[2], 0.0), error)
    assert set(worst) >= {"lqr", "mpc", "pid", "adaptive-mpc", "scheduled-mpc", "koopman-mpc", "sb3:sac"}


def regenerate(path=STORED):
    """Write the stored file from this checkout (after a change meant to move the numbers)."""
    import tempfile

    rows, columns = [], []
    with tempfile.TemporaryDirectory() as folder:
        for run, arguments in RUNS.items():
            assert evaluate.main([*arguments, *COMMON, "--output", folder, "--run", run]) == 0
            with open(Path(folder) / run / "episodes.csv") as stream:
                reader = csv.DictReader(stream)
                columns += [c for c in reader.fieldnames or [] if c not in columns]
                rows += list(reader)
    with open(path, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {len(rows)} episodes to {path}")


if __name__ == "__main__":
    regenerate()
