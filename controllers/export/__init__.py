"""The linear controllers as C for a microcontroller, in three steps: generate, build, load.

:func:`export_c` (:mod:`.generate`) writes a controller as data beside the C
templates that run it; :func:`compile_controller` (:mod:`.build`) compiles a
folder with the system's compiler; :class:`CPolicy` (:mod:`.load`) calls the
library through ``ctypes`` behind SB3's ``predict``. The entry point::

    int pam_step(pam_state *s, const pam_real obs[PAM_N_OBS], pam_real action[PAM_N_U]);

returns which answer it gave (``PAM_SOLVED``, ``PAM_SOFT``, ``PAM_SHIFTED``,
``PAM_LQR``, or ``PAM_INVALID_OBSERVATION``). The action is always finite and
in ``[-1, 1]``: an observation with NaN or inf (a broken sensor), or outside
the range the env produces (``pam_trusted``), or one whose arithmetic
overflows, never reaches the estimator or the QP; the step answers with the
last plan's next move, else the last action held, else the operating point's
action (a safety filter's ``pam_filter`` replaces a non-finite proposal with
that stand-in, made safe: ``PAM_INVALID_PROPOSAL``). Nothing in the step
allocates, opens a file or prints; DAQP's workspace is allocated once by
``pam_init``, from a static arena in the embedded build (``-DPAM_STATIC_ARENA``).

Why DAQP and not OSQP's code generation: at these sizes (a few to a few
dozen variables, dense condensed QPs) DAQP's dual active set solves exactly
in a few iterations, and its C answers MPCPolicy's DAQP path to rounding;
OSQP's ADMM would need its iterations and tolerances reproduced to answer
the same, and is the slower method here (``bench/mpc_solve.py``).
"""

from controllers.export.build import ARENA_FLAGS, compile_controller, daqp_objects
from controllers.export.generate import EXPORTABLE, FLOAT_FILTER_SETTINGS, TEMPLATES, export_c
from controllers.export.load import STATUS, CPolicy, compiled_policy

__all__ = [
    "ARENA_FLAGS",
    "EXPORTABLE",
    "FLOAT_FILTER_SETTINGS",
    "STATUS",
    "TEMPLATES",
    "CPolicy",
    "compile_controller",
    "compiled_policy",
    "daqp_objects",
    "export_c",
]
