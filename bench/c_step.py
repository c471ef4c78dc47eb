"""The compiled MPC step against Python's predict and against DAQP's own C floor, on one recorded closed loop, in one run.

    python -m bench.c_step [--rounds 5]

DCMotor-v0's stress scenario (the current bound binds on every swing), MPC
at p 10, m 3: one closed-loop episode of the Python policy is recorded (2000
observations), then each contender acts on the same observations in
interleaved rounds, every call timed:

- ``pam_step`` of the exported controller (double), from a C main (``-O2``);
- the floor: the same QP's vectors (the observation-to-QP mat-vec), DAQP's
  ``daqp_update_ldp`` and ``daqp_solve``, from the same C main: the raw
  DAQP C API, nothing of the controller around it;
- ``CPolicy.predict`` (the compiled step through ctypes, Python's overhead included);
- ``MPCPolicy.predict`` with DAQP and with OSQP.

Prints medians and p99s. Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

import pam_envs  # noqa: F401  (registers the ids)
from controllers import MPCPolicy
from controllers.export import CPolicy, export_c
from pam_envs.evaluation import SCENARIOS
from pam_envs.evaluation.backends import limit_blas_threads

BENCH_MAIN = r"""#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "pam_controller.c"  /* its data and solve_qp, for the floor */

static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }

int main(int argc, char **argv) {
    int steps = atoi(argv[2]), rounds = atoi(argv[3]);
    pam_real *obs = malloc(sizeof(pam_real) * PAM_N_OBS * steps);
    FILE *f = fopen(argv[1], "rb");
    if (fread(obs, sizeof(pam_real), (size_t)PAM_N_OBS * steps, f) != (size_t)PAM_N_OBS * steps) return 2;
    fclose(f);
    double *step_t = malloc(sizeof(double) * steps * rounds), *floor_t = malloc(sizeof(double) * steps * rounds);
    pam_state controller, floor_state;
    if (pam_init(&controller) < 0 || pam_init(&floor_state) < 0) return 3;
    const pam_qp_view floor_view = PAM_VIEW(floor_state.hard);
    pam_real action[PAM_N_U];
    double checksum = 0;
    for (int r = 0; r < rounds; r++) {
        pam_reset(&controller);
        for (int k = 0; k < steps; k++) {
            double t0 = now();
            pam_step(&controller, obs + (size_t)k * PAM_N_OBS, action);
            step_t[r * steps + k] = now() - t0;
            checksum += action[0];
        }
        for (int k = 0; k < steps; k++) {
            int its;
            double t0 = now();
            solve_qp(&HARD, &floor_view, obs + (size_t)k * PAM_N_OBS, &its);
            floor_t[r * steps + k] = now() - t0;
            checksum += floor_state.hard.x[0];
        }
    }
    for (int i = 0; i < steps * rounds; i++) printf("%.9e %.9e\n", step_t[i], floor_t[i]);
    fprintf(stderr, "checksum %g\n", checksum);
    return 0;
}
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    limit_blas_threads()
    env = SCENARIOS["stress"].make_env("DCMotor-v0")
    recorder = MPCPolicy.from_env(env)
    obs, _ = env.reset(seed=0)
    observations, done, start = [], False, True
    while not done:
        observations.append(np.asarray(obs, dtype=np.float64))
        action, _ = recorder.predict(obs, episode_start=np.array([start]))
        start = False
        obs, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    trajectory = np.array(observations)
    steps = len(trajectory)
    with tempfile.TemporaryDirectory() as directory:
        work = Path(directory)
        folder = export_c(MPCPolicy.from_env(env), work / "export")
        (folder / "bench_main.c").write_text(BENCH_MAIN)
        binary = work / "bench"
        sources = [folder / "bench_main.c", *sorted((folder / "daqp" / "src").glob("*.c"))]
        subprocess.run(
            [
                "cc",
                "-O2",
                "-std=c99",
                f"-I{folder}",
                f"-I{folder / 'daqp' / 'include'}",
                *map(str, sources),
                "-o",
                str(binary),
                "-lm",
            ],
            check=True,
        )
        trajectory.astype(np.float64).tofile(work / "obs.bin")
        python_policies = {
            "CPolicy.predict (ctypes)": CPolicy(folder),
            "MPCPolicy.predict, DAQP": MPCPolicy.from_env(env, solver="daqp"),
            "MPCPolicy.predict, OSQP": MPCPolicy.from_env(env, solver="osqp"),
        }
        times: dict[str, list[float]] = {"pam_step (C main)": [], "DAQP C API floor (C main)": []}
        times.update({name: [] for name in python_policies})
        for _ in range(args.rounds):
            out = subprocess.run(
                [str(binary), str(work / "obs.bin"), str(steps), "1"], capture_output=True, text=True, check=True
            )
            pairs = np.array([line.split() for line in out.stdout.splitlines()], dtype=float)
            times["pam_step (C main)"] += pairs[:, 0].tolist()
            times["DAQP C API floor (C main)"] += pairs[:, 1].tolist()
            for name, policy in python_policies.items():
                for k, row in enumerate(trajectory):
                    began = time.perf_counter()
                    policy.predict(row.astype(np.float32), episode_start=np.array([k == 0]))
                    times[name].append(time.perf_counter() - began)
    floor = np.median(times["DAQP C API floor (C main)"])
    print(f"DCMotor-v0 stress, MPC p 10 m 3, {steps} recorded observations x {args.rounds} rounds")
    print(f"{'contender':28s} {'median us':>10s} {'p99 us':>8s} {'x floor':>8s}")
    for name, values in times.items():
        micro = 1e6 * np.asarray(values)
        print(f"{name:28s} {np.median(micro):10.2f} {np.percentile(micro, 99):8.2f} {np.median(values) / floor:8.1f}")


if __name__ == "__main__":
    main()
