import kernels  # noqa: F401, I001  (first: pins the BLAS kernels before numpy and torch load)
import signal
import subprocess

import gymnasium as gym
import pytest

import pam_envs  # noqa: F401  (registers the ids)

ENV_IDS = ["DCMotor-v0", "PAM-v0"]
ALL_ENV_IDS = [*ENV_IDS, "PAMNonlinear-v0"]
"""Every registered id; the generic env-contract tests run on each (ENV_IDS: the linear ones, which have presets)."""
PRESETS = ["default", "report"]


@pytest.fixture(params=[(i, p) for i in ENV_IDS for p in PRESETS], ids=lambda v: f"{v[0]}-{v[1]}")
def env_id_preset(request):
    return request.param


def make(env_id, **kwargs):
    return gym.make(env_id, **kwargs)


def interruptible(script):
    """``script`` started in its own process group, SIGINT at its default, output captured (for Ctrl-C tests).

    A terminal's Ctrl-C signals its whole foreground group; a shell's background job (a CI runner's)
    starts with SIGINT ignored, as nohup does, so the default is restored in the child.
    """
    return subprocess.Popen(
        script,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
