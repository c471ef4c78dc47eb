"""Flash and static RAM of the exported controllers on a Cortex-M4F, single precision, no heap.

    python -m bench.c_sizes

Each controller is exported (``export_c(precision="single")``), linked into a
minimal firmware (``pam_init`` once, ``pam_step``, or the filter's ``pam_filter``, in a loop) with Debian's
``arm-none-eabi-gcc -mcpu=cortex-m4 -mfpu=fpv4-sp-d16 -mfloat-abi=hard -mthumb -Os``,
``-ffunction-sections -fdata-sections -Wl,--gc-sections``, newlib-nano, and
the static-arena build (DAQP's set-up allocates from a static array sized to
what a host build of the same controller used, rounded up to 64 bytes).
``arm-none-eabi-size`` then gives flash (text + data) and static RAM (data +
bss: the state, the arena, newlib's own); the stack is not counted. Without the
cross compiler (``apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi``) it says so.
"""

from __future__ import annotations

import argparse
import ctypes
import shutil
import subprocess
import tempfile
from pathlib import Path

import gymnasium as gym

import pam_envs  # noqa: F401  (registers the ids)
from controllers import LQRPolicy, MPCPolicy, SafetyFilter
from controllers.export import ARENA_FLAGS, compile_controller, export_c

CASES = {
    "DCMotor-v0 mpc (p 10, m 3)": ("DCMotor-v0", lambda env: MPCPolicy.from_env(env)),
    "DCMotor-v0 mpc-of (p 10, m 3)": ("DCMotor-v0", lambda env: MPCPolicy.from_env(env, offset_free=True)),
    "DCMotor-v0 mpc (p 35, m 6)": ("DCMotor-v0", lambda env: MPCPolicy.from_env(env, horizon=35, control_horizon=6)),
    "PAM-v0 mpc (p 10, m 3)": ("PAM-v0", lambda env: MPCPolicy.from_env(env)),
    "PAM-v0 mpc-of (p 10, m 3)": ("PAM-v0", lambda env: MPCPolicy.from_env(env, offset_free=True)),
    "PAM-v0 lqr": ("PAM-v0", lambda env: LQRPolicy.from_env(env)),
    # The filter alone (pam_filter): the policy it filters runs elsewhere and hands in its proposal.
    "DCMotor-v0 safety filter (N 10)": (
        "DCMotor-v0",
        lambda env: SafetyFilter.from_env(env, LQRPolicy.from_env(env), offset_free=True),
    ),
    "PAM-v0 safety filter (N 10)": ("PAM-v0", lambda env: SafetyFilter.from_env(env, LQRPolicy.from_env(env), offset_free=True)),
}
FIRMWARE = """#include "pam_controller.h"
static pam_state state;
volatile pam_real sink;
int main(void) {
    static pam_real obs[PAM_N_OBS];
    pam_real action[PAM_N_U];
    if (pam_init(&state) < 0) return 1;
    for (;;) {
        obs[0] = sink;
        pam_step(&state, obs, action);
        sink = action[0];
    }
}
"""
FILTER_FIRMWARE = FIRMWARE.replace("pam_real action[PAM_N_U];", "pam_real action[PAM_N_U], proposal[PAM_N_U] = {0};").replace(
    "pam_step(&state, obs, action);", "proposal[0] = sink;\n        pam_filter(&state, obs, proposal, action);"
)
CROSS = ["-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-mthumb", "-Os", "-ffunction-sections", "-fdata-sections"]


def arena_needed(folder: Path, work: Path) -> int:
    """What pam_init took from the arena in a host build of the same controller (0 without DAQP)."""
    if not (folder / "daqp").is_dir():
        return 0
    library = compile_controller(folder, work / "libhost.so", static_arena=True, arena_bytes=1 << 20)
    lib = ctypes.CDLL(str(library))
    lib.pam_state_size.restype = lib.pam_arena_bytes_used.restype = ctypes.c_ulong
    state = ctypes.create_string_buffer(int(lib.pam_state_size()))
    if lib.pam_init(state) < 0:
        raise RuntimeError(f"pam_init failed for {folder}")
    return int(lib.pam_arena_bytes_used())


def main() -> None:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    compiler = shutil.which("arm-none-eabi-gcc")
    if compiler is None:
        print("arm-none-eabi-gcc is not installed: no Cortex-M sizes (apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi)")
        return
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, check=True).stdout.splitlines()[0]
    print(f"{version}; {' '.join(CROSS)}, newlib-nano, static arena")
    print(f"{'controller':32s} {'flash B':>8s} {'RAM B':>7s} {'of which arena B':>17s} {'state B':>8s}")
    for name, (env_id, build) in CASES.items():
        with tempfile.TemporaryDirectory() as directory:
            work = Path(directory)
            policy = build(gym.make(env_id))
            folder = export_c(policy, work / "export", precision="single")
            arena = -(-arena_needed(folder, work) // 64) * 64
            (work / "main.c").write_text(FILTER_FIRMWARE if isinstance(policy, SafetyFilter) else FIRMWARE)
            sources = [work / "main.c", folder / "pam_controller.c", *sorted((folder / "daqp" / "src").glob("*.c"))]
            elf = work / "firmware.elf"
            command = [
                compiler, *CROSS, "-DDAQP_SINGLE_PRECISION", *ARENA_FLAGS, f"-DPAM_ARENA_BYTES={max(arena, 64)}",
                f"-I{folder}", f"-I{folder / 'daqp' / 'include'}", *map(str, sources),
                "-Wl,--gc-sections", "--specs=nano.specs", "--specs=nosys.specs", "-lm", "-o", str(elf),
            ]  # fmt: skip
            built = subprocess.run(command, capture_output=True, text=True, check=False)
            if built.returncode != 0:
                print(f"{name:32s} build failed: {built.stderr.strip()[-500:]}")
                continue
            sizes = subprocess.run(["arm-none-eabi-size", str(elf)], capture_output=True, text=True, check=True).stdout
            text, data, bss = (int(v) for v in sizes.splitlines()[1].split()[:3])
            state = subprocess.run(["arm-none-eabi-nm", "-S", str(elf)], capture_output=True, text=True, check=True).stdout
            state_bytes = next((int(line.split()[1], 16) for line in state.splitlines() if line.endswith(" state")), 0)
            print(f"{name:32s} {text + data:8d} {data + bss:7d} {arena:17d} {state_bytes:8d}")


if __name__ == "__main__":
    main()
