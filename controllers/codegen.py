"""The linear controllers as generated C for a microcontroller: :func:`export_c` writes a library, :class:`CPolicy` runs it.

:func:`export_c` writes a self-contained C folder for an :class:`~controllers.lqr.LQRPolicy`
or an :class:`~controllers.mpc.MPCPolicy` (hard or soft constraints, any
horizons, reference preview): the controller's data as ``static const``
arrays, the observation-to-QP maps, DAQP 0.11.0's own C sources (the solver
``MPCPolicy`` runs by default, so the compiled MPC solves the same QP with
the same code), the fallbacks (soft retry, shifted plan, saturated LQR) and
one entry point::

    int pam_step(pam_state *s, const pam_real obs[PAM_N_OBS], pam_real action[PAM_N_U]);

It returns which answer it gave (``PAM_SOLVED``, ``PAM_SOFT``, ``PAM_SHIFTED``,
``PAM_LQR``). Nothing in the step allocates, opens a file or prints; DAQP's
workspace is allocated once by ``pam_init``, from a static arena in the
embedded build (``-DPAM_STATIC_ARENA``). :class:`CPolicy` compiles the folder
with the system C compiler into a shared library and calls it through
``ctypes`` behind SB3's ``predict``, so the evaluator can score the compiled
controller beside the Python one on the same episodes.

Why DAQP and not OSQP's code generation: at these sizes (a few to a few
dozen variables, dense condensed QPs) DAQP's dual active set solves exactly
in a few iterations, and its C answers MPCPolicy's DAQP path to rounding;
OSQP's ADMM would need its iterations and tolerances reproduced to answer
the same, and is the slower method here (``bench/mpc_solve.py``).
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers.lqr import LQRPolicy
from controllers.mpc.linear import MPCPolicy
from controllers.mpc.safety import SafetyFilter
from controllers.mpc.solvers import DAQPSolver

__all__ = ["ARENA_FLAGS", "EXPORTABLE", "STATUS", "CPolicy", "compile_controller", "compiled_policy", "export_c"]

EXPORTABLE = (
    "LQRPolicy, MPCPolicy (linear MPC: hard or soft constraints, control horizon, preview) and SafetyFilter "
    "(the linear predictive safety filter; its wrapped policy stays in Python)"
)
"""What :func:`export_c` exports."""
STATUS = {0: "solved", 1: "soft", 2: "shifted", 3: "lqr", 4: "policy"}
"""``pam_step``'s and ``pam_filter``'s return values: which answer they gave (the Python policies' ``fallback``)."""
DAQP_SOURCES = Path(__file__).resolve().parent / "csrc" / "daqp"
Precision = Literal["double", "single"]


def _array(name: str, values: ArrayLike, kind: str = "pam_real") -> str:
    """A ``static const`` C array of the values (row-major), exact in double precision (17 significant digits)."""
    flat = np.asarray(values, dtype=np.float64 if kind == "pam_real" else np.int64).reshape(-1)
    if flat.size == 0:
        return f"static const {kind} {name}[1] = {{0}};\n"
    if kind == "pam_real":
        items = ["PAM_INF" if v == np.inf else "-PAM_INF" if v == -np.inf else f"(pam_real){v!r}" for v in flat.tolist()]
    else:
        items = [str(int(v)) for v in flat.tolist()]
    lines = [", ".join(items[i : i + 6]) for i in range(0, len(items), 6)]
    return f"static const {kind} {name}[{flat.size}] = {{\n    " + ",\n    ".join(lines) + "\n};\n"


def _daqp_settings(qp: Any, settings: Mapping[str, Any], setup: NDArray[np.float64]) -> dict[str, float]:
    """DAQP's settings as MPCPolicy's solver holds them (its defaults and the policy's overrides), read from a solver."""
    return DAQPSolver(qp, settings, setup).settings


def export_c(
    policy: LQRPolicy | MPCPolicy | SafetyFilter,
    folder: str | Path,
    *,
    precision: Precision = "double",
    overwrite: bool = False,
) -> Path:
    """Write a controller as a self-contained C library (see the module docstring).

    Parameters
    ----------
    policy : LQRPolicy or MPCPolicy
        The designed controller (its current settings and model).
    folder : str or Path
        Where to write ``pam_controller.h``, ``pam_controller.c``, ``daqp/`` (for MPC),
        ``Makefile`` and ``CMakeLists.txt``.
    precision : {"double", "single"}
        ``pam_real`` (and DAQP's ``c_float``) as double or float.
    overwrite : bool
        Write into a folder that exists and is not empty.

    Returns
    -------
    Path
        The folder.

    Raises
    ------
    TypeError
        For a policy that cannot be exported (the message names what can).
    ValueError
        For an unknown precision.
    FileExistsError
        For a folder that exists and is not empty, without ``overwrite``.
    """
    if type(policy) not in (LQRPolicy, MPCPolicy, SafetyFilter):
        raise TypeError(f"export_c exports {EXPORTABLE}; got {type(policy).__name__}")
    if precision not in ("double", "single"):
        raise ValueError(f"`precision` must be 'double' or 'single', got {precision!r}")
    folder = Path(folder)
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())) and not overwrite:
        raise FileExistsError(f"{folder} exists and is not empty; pass overwrite=True to write into it, or another folder")
    folder.mkdir(parents=True, exist_ok=True)
    uses_daqp = isinstance(policy, (MPCPolicy, SafetyFilter))
    single = precision == "single"
    if isinstance(policy, SafetyFilter):
        header, source = _filter_code(policy, single)
    elif isinstance(policy, MPCPolicy):
        header, source = _mpc_code(policy)
    else:
        header, source = _lqr_code(policy)
    config = (
        "#ifndef PAM_CONFIG_H\n#define PAM_CONFIG_H\n"
        + ("#ifndef DAQP_SINGLE_PRECISION\n#define DAQP_SINGLE_PRECISION\n#endif\n" if single else "")
        + f"typedef {'float' if single else 'double'} pam_real;\n#endif\n"
    )
    (folder / "pam_config.h").write_text(config)
    (folder / "pam_controller.h").write_text(header)
    (folder / "pam_controller.c").write_text(source)
    sources = ["pam_controller.c"]
    if uses_daqp:
        target = folder / "daqp"
        if target.exists():
            shutil.rmtree(target)
        shutil.copytree(DAQP_SOURCES, target)
        sources += [f"daqp/src/{p.name}" for p in sorted((DAQP_SOURCES / "src").glob("*.c"))]
    flags = "-DDAQP_SINGLE_PRECISION" if single else ""
    (folder / "Makefile").write_text(
        '# The controller as a static library: make (CC, CFLAGS as usual). No heap: make CFLAGS="-Os $(ARENA)".\n'
        f"ARENA = {' '.join(ARENA_FLAGS)}\n"
        f"CFLAGS ?= -O2\nSOURCES = {' '.join(sources)}\n"
        "libpam_controller.a: $(SOURCES:.c=.o)\n\t$(AR) rcs $@ $^\n"
        f"%.o: %.c\n\t$(CC) $(CFLAGS) {flags} -I. -Idaqp/include -c $< -o $@\n"
    )
    (folder / "CMakeLists.txt").write_text(
        "cmake_minimum_required(VERSION 3.13)\nproject(pam_controller C)\n"
        f"add_library(pam_controller STATIC {' '.join(sources)})\n"
        "target_include_directories(pam_controller PUBLIC . daqp/include)\n"
        + (f"target_compile_definitions(pam_controller PUBLIC {flags.removeprefix('-D')})\n" if single else "")
        + "target_link_libraries(pam_controller PUBLIC m)\n"
    )
    return folder


def _common_header(policy: LQRPolicy | MPCPolicy | SafetyFilter, extra_state: str, *, daqp: bool = False) -> str:
    """``pam_controller.h``: sizes, answers, ``pam_state`` (its QP members, with DAQP's headers when ``daqp``) and the API."""
    nu, n_obs = policy.plant.n_inputs, policy.observation_size
    includes = '#include "pam_config.h"\n' + ('#include "api.h"\n#include "utils.h"\n' if daqp else "")
    inner = _inner_size(policy)
    if policy.observer is not None:
        estimator = policy.observer.estimator
        extra_state += f"    pam_real estimate[{estimator.n_states + estimator.n_disturbances}];\n    int has_estimate;\n"
    return f"""/* Generated by controllers.codegen.export_c from {type(policy).__name__}: do not edit. */
#ifndef PAM_CONTROLLER_H
#define PAM_CONTROLLER_H
{includes}
#define PAM_N_OBS {n_obs}
#define PAM_N_U {nu}
/* The observation the controller acts on: the env's, or the estimator's [x_hat, u_prev, r, d_hat]. */
#define PAM_N_INNER {inner}
/* What pam_step answered with. */
#define PAM_SOLVED 0
#define PAM_SOFT 1
#define PAM_SHIFTED 2
#define PAM_LQR 3

typedef struct {{
{extra_state}    int initialized;
}} pam_state;

/* Set a state up (once, before the first step): DAQP's workspaces. Returns 0, or < 0 if DAQP refused the QP. */
int pam_init(pam_state *s);
/* A new episode: forget the last plan (the solver's warm start stays, as in Python). */
void pam_reset(pam_state *s);
/* One step: the normalized action in [-1, 1] for an observation; returns PAM_SOLVED, PAM_SOFT, PAM_SHIFTED or PAM_LQR. */
int pam_step(pam_state *s, const pam_real obs[PAM_N_OBS], pam_real action[PAM_N_U]);
/* Release what pam_init allocated (a no-op with PAM_STATIC_ARENA). */
void pam_free(pam_state *s);
/* The iterations of the last step's QP solves. */
int pam_iterations(const pam_state *s);
/* sizeof(pam_state), for hosts that allocate the state themselves. */
unsigned long pam_state_size(void);
#endif
"""


def _inner_size(policy: LQRPolicy | MPCPolicy | SafetyFilter) -> int:
    """The size of the observation the controller's law acts on (the estimator's layout with one)."""
    if policy.observer is None:
        return policy.observation_size
    return max(part.stop for part in policy.observer.layout.values())


def _observer_code(policy: LQRPolicy | MPCPolicy | SafetyFilter) -> str:
    """``observe``: the env's observation -> what the law acts on; with an offset-free estimator, its Kalman step.

    As :class:`~controllers.estimation.StateObserver`: an episode's first estimate is the measured
    state with no disturbance (on an outputs-only observation, the equilibrium that shows the measured
    outputs, ``x = x_op + Nx (y - y_op)``); each later one predicts with the nominal model and the
    applied input, ``x+ = x_op + Ad (x - x_op) + Bd (u - u_op) + G d``, ``d+ = d``, and corrects with
    the steady-state gain, ``[x; d] += L (y - C [x; d])``, where ``y = C_m x_measured`` on a state
    observation and the observed outputs themselves on an outputs-only one.
    """
    if policy.observer is None:
        return (
            "static void observe(pam_state *s, const pam_real *obs, pam_real *inner) {\n"
            "    (void)s;\n    for (int j = 0; j < PAM_N_INNER; j++) inner[j] = obs[j];\n}\n"
        )
    observer, plant = policy.observer, policy.plant
    estimator = observer.estimator
    nx, nd, nm = estimator.n_states, estimator.n_disturbances, estimator.c.shape[0]
    layout, inner = policy.observation_layout, observer.layout
    u_prev, reference = layout["u_prev"], layout["reference"]
    width = reference.stop - reference.start
    if observer.outputs_only:
        # The observed outputs are the measurement; the first estimate is the equilibrium that shows them.
        measured = layout["output"]
        ny = measured.stop - measured.start
        start_gain = plant.steady_state_gains()[0]
        data = _array("EST_Y_OP", plant.y_op) + _array("EST_NX", start_gain)
        first = (
            f"        for (int i = 0; i < {nx}; i++) {{\n            pam_real v = EST_X_OP[i];\n"
            f"            for (int j = 0; j < {ny}; j++) v += EST_NX[i * {ny} + j] * (meas[j] - EST_Y_OP[j]);\n"
            "            e[i] = v;\n        }\n"
        )
        measurement = "pam_real v = meas[i];"
    else:
        measured = layout["state"]
        data = _array("EST_CM", estimator.c[:, :nx])
        first = f"        for (int i = 0; i < {nx}; i++) e[i] = meas[i];\n"
        measurement = f"pam_real v = 0;\n            for (int j = 0; j < {nx}; j++) v += EST_CM[i * {nx} + j] * meas[j];"
    return (
        _array("EST_X_OP", plant.x_op) + _array("EST_U_OP", plant.u_op) + _array("EST_AD", plant.ad)
        + _array("EST_BD", plant.bd) + _array("EST_G", estimator.g) + _array("EST_C", estimator.c)
        + _array("EST_L", estimator.gain) + data
        + f"""static void observe(pam_state *s, const pam_real *obs, pam_real *inner) {{
    const pam_real *meas = obs + {measured.start}, *u = obs + {u_prev.start};
    pam_real *e = s->estimate;
    if (!s->has_estimate) {{
{first}        for (int i = 0; i < {nd}; i++) e[{nx} + i] = 0;
        s->has_estimate = 1;
    }} else {{
        pam_real prior[{nx + nd}], y[{nm}];
        for (int i = 0; i < {nx}; i++) {{
            pam_real v = EST_X_OP[i];
            for (int j = 0; j < {nx}; j++) v += EST_AD[i * {nx} + j] * (e[j] - EST_X_OP[j]);
            for (int j = 0; j < {plant.n_inputs}; j++) v += EST_BD[i * {plant.n_inputs} + j] * (u[j] - EST_U_OP[j]);
            for (int j = 0; j < {nd}; j++) v += EST_G[i * {nd} + j] * e[{nx} + j];
            prior[i] = v;
        }}
        for (int i = 0; i < {nd}; i++) prior[{nx} + i] = e[{nx} + i];
        for (int i = 0; i < {nm}; i++) {{
            {measurement}
            for (int j = 0; j < {nx + nd}; j++) v -= EST_C[i * {nx + nd} + j] * prior[j];
            y[i] = v;  /* the innovation */
        }}
        for (int i = 0; i < {nx + nd}; i++) {{
            pam_real v = prior[i];
            for (int j = 0; j < {nm}; j++) v += EST_L[i * {nm} + j] * y[j];
            e[i] = v;
        }}
    }}
    for (int i = 0; i < {nx}; i++) inner[{inner["state"].start} + i] = e[i];
    for (int i = 0; i < {plant.n_inputs}; i++) inner[{inner["u_prev"].start} + i] = u[i];
    for (int i = 0; i < {width}; i++) inner[{inner["reference"].start} + i] = obs[{reference.start} + i];
    for (int i = 0; i < {nd}; i++) inner[{inner["disturbance"].start} + i] = e[{nx} + i];
}}
"""
    )  # fmt: skip


def _lqr_code(policy: LQRPolicy) -> tuple[str, str]:
    nu = policy.plant.n_inputs
    header = _common_header(policy, "    int unused;\n")
    source = f"""/* Generated by controllers.codegen.export_c from LQRPolicy: do not edit. */
#include <math.h>
#include <string.h>
#include "pam_controller.h"
#define PAM_INF ((pam_real)INFINITY)

{_observer_code(policy)}{_array("LQR_OFFSET", policy.affine_law[0])}{_array("LQR_GAIN", policy.affine_law[1])}
int pam_init(pam_state *s) {{ memset(s, 0, sizeof(*s)); s->initialized = 1; return 0; }}
void pam_reset(pam_state *s) {{ {"s->has_estimate = 0;" if policy.observer is not None else "(void)s;"} }}
void pam_free(pam_state *s) {{ s->initialized = 0; }}
int pam_iterations(const pam_state *s) {{ (void)s; return 0; }}
unsigned long pam_state_size(void) {{ return sizeof(pam_state); }}

int pam_step(pam_state *s, const pam_real obs[PAM_N_OBS], pam_real action[PAM_N_U]) {{
    pam_real inner[PAM_N_INNER];
    observe(s, obs, inner);
    for (int i = 0; i < {nu}; i++) {{
        pam_real a = LQR_OFFSET[i];
        for (int j = 0; j < PAM_N_INNER; j++) a += LQR_GAIN[i * PAM_N_INNER + j] * inner[j];
        action[i] = a < -1 ? -1 : a > 1 ? 1 : a;
    }}
    return PAM_SOLVED;
}}
"""
    return header, source


def _qp_data(prefix: str, qp: Any, settings: Mapping[str, Any], setup: NDArray[np.float64]) -> tuple[str, dict[str, int]]:
    """The C arrays of one observation QP (DAQP's dense form) and its sizes."""
    n = qp.n_variables
    matrix = qp.constraint_matrix.toarray()
    m = matrix.shape[0]
    if not np.array_equal(matrix[:n], np.eye(n)):
        raise TypeError("export_c expects the QP's first rows to be the variables' own bounds (as build_qp writes them)")
    sense = np.where(qp.equality, 5, 0)
    daqp = _daqp_settings(qp, settings, setup)
    text = (
        _array(f"{prefix}_H", qp.hessian.toarray())
        + _array(f"{prefix}_A", matrix[n:])
        + _array(f"{prefix}_F0", qp.linear0)
        + _array(f"{prefix}_FMAP", qp.linear_map)
        + _array(f"{prefix}_L0", qp.lower0)
        + _array(f"{prefix}_LMAP", qp.lower_map)
        + _array(f"{prefix}_U0", qp.upper0)
        + _array(f"{prefix}_UMAP", qp.upper_map)
        + _array(f"{prefix}_SENSE", sense, "int")
        + _array(f"{prefix}_SETUP", setup)
    )
    assignments = "".join(
        f"    settings->{key} = ({'int' if key in _INT_SETTINGS else 'c_float'}){value!r};\n" for key, value in daqp.items()
    )
    text += f"static void {prefix.lower()}_settings(DAQPSettings *settings) {{\n    daqp_default_settings(settings);\n{assignments}}}\n"
    return text, {"n": n, "m": m, "input_index": qp.input_index}


_INT_SETTINGS = {"cycle_tol", "iter_limit", "eq_reduction", "presolve"}


def _qp_member(name: str, n: int, m: int) -> str:
    """A QP's part of ``pam_state``: DAQP's workspace, settings and problem, and the vectors a step writes."""
    return (
        f"    struct {{\n    DAQPWorkspace work;\n    DAQPSettings settings;\n    DAQPProblem qp;\n"
        f"    c_float f[{n}], bupper[{m}], blower[{m}], x[{n}], lam[{m}];\n    int sense[{m}];\n    }} {name};\n"
    )


def _qp_lifecycle(members: Sequence[str], observer: bool) -> str:
    """``pam_init`` (each member's DAQP set-up), ``pam_reset``, ``pam_iterations``, ``pam_state_size`` and ``pam_free``."""
    setups = "".join(f"    if (flag >= 0) flag = setup_{name}(s);\n" for name in members)
    frees = "".join(
        # The settings live in the state, not on the heap: DAQP must not free them.
        f"    s->{name}.work.settings = NULL;\n    free_daqp_workspace(&s->{name}.work);\n    free_daqp_ldp(&s->{name}.work);\n"
        for name in members
    )
    return f"""int pam_init(pam_state *s) {{
    memset(s, 0, sizeof(*s));
    int flag = 0;
{setups}    s->initialized = flag >= 0;
    return flag < 0 ? flag : 0;
}}

void pam_reset(pam_state *s) {{ s->has_plan = 0;{" s->has_estimate = 0;" if observer else ""} }}
int pam_iterations(const pam_state *s) {{ return s->iterations; }}
unsigned long pam_state_size(void) {{ return sizeof(pam_state); }}

void pam_free(pam_state *s) {{
#ifndef PAM_STATIC_ARENA
{frees}#endif
    s->initialized = 0;
}}
"""


def _mpc_code(policy: MPCPolicy) -> tuple[str, str]:
    design = policy.nominal
    nu, horizon = policy.plant.n_inputs, policy.settings.control_horizon
    settings = policy.settings.solver_settings
    if policy.settings.solver != "daqp":
        raise TypeError(
            f"export_c compiles MPC on DAQP (its C sources ship with it); this MPCPolicy solves with {policy.settings.solver!r}: "
            "build it with solver='daqp' (the default)"
        )
    setup = policy.setup_observation
    hard, sizes = _qp_data("HARD", design.observation_qp, settings, setup)
    soft_qp = design.observation_soft_qp if policy.soft(design) is not None else None
    # The soft retry runs on DAQP with the policy's settings (as MPCPolicy does when its solver is DAQP, as here).
    soft, soft_sizes = (
        _qp_data("SOFT", soft_qp, settings, setup) if soft_qp is not None else ("", {"n": 1, "m": 1, "input_index": 0})
    )
    n, m = sizes["n"], sizes["m"]
    sn, sm = soft_sizes["n"], soft_sizes["m"]
    plan = horizon * nu
    members = ["hard", "soft"] if soft_qp is not None else ["hard"]
    state = (
        _qp_member("hard", n, m)
        + (_qp_member("soft", sn, sm) if soft_qp is not None else "")
        + f"    pam_real plan[{plan}];\n    int has_plan, plan_age, iterations;\n"
    )
    header = _common_header(policy, state, daqp=True)
    lqr = policy.lqr
    setups = _qp_setup_code("hard", "HARD", n, m) + (_qp_setup_code("soft", "SOFT", sn, sm) if soft_qp is not None else "")
    soft_call = (
        f"""    status = solve_qp(&s->soft.work, &s->soft.qp, s->soft.f, s->soft.bupper, s->soft.blower, s->soft.x, s->soft.lam,
                      SOFT_F0, SOFT_FMAP, SOFT_L0, SOFT_LMAP, SOFT_U0, SOFT_UMAP, {sn}, {sm}, inner, &its);
    s->iterations += its;
    if (status > 0) {{
        for (int k = 0; k < {plan}; k++) s->plan[k] = (pam_real)s->soft.x[{soft_sizes["input_index"]} + k];
        s->has_plan = 1; s->plan_age = 0;
        answer = PAM_SOFT;
    }}
"""
        if soft_qp is not None
        else ""
    )
    source = f"""/* Generated by controllers.codegen.export_c from MPCPolicy: do not edit.
 * The QP min 0.5 z'Hz + f'z s.t. lower <= [z; A z] <= upper, with f, lower and upper affine in the
 * observation (MPCPolicy's observation QP), solved by DAQP with the Python policy's settings. */
#include <math.h>
#include <string.h>
#include "pam_controller.h"
#define PAM_INF ((pam_real)INFINITY)
#define PAM_N_PARAM PAM_N_INNER  /* the QP's vectors are affine in the law's observation */

{_observer_code(policy)}{hard}{soft}{_array("ACTION_OP", design.action_op)}{_array("LQR_OFFSET", lqr.affine_law[0])}{_array("LQR_GAIN", lqr.affine_law[1])}
{_qp_prelude()}{setups}
{_qp_lifecycle(members, policy.observer is not None)}

int pam_step(pam_state *s, const pam_real obs[PAM_N_OBS], pam_real action[PAM_N_U]) {{
    int its = 0, answer = -1;
    pam_real inner[PAM_N_INNER];
    observe(s, obs, inner);
    int status = solve_qp(&s->hard.work, &s->hard.qp, s->hard.f, s->hard.bupper, s->hard.blower, s->hard.x, s->hard.lam,
                          HARD_F0, HARD_FMAP, HARD_L0, HARD_LMAP, HARD_U0, HARD_UMAP, {n}, {m}, inner, &its);
    s->iterations = its;
    if (status > 0) {{
        for (int k = 0; k < {plan}; k++) s->plan[k] = (pam_real)s->hard.x[{sizes["input_index"]} + k];
        s->has_plan = 1; s->plan_age = 0;
        answer = PAM_SOLVED;
    }} else {{
{soft_call}        if (answer < 0 && s->has_plan && s->plan_age + 1 < {horizon}) {{
            /* The last plan's next move: shift it by one move, its last move held. */
            for (int k = 0; k < {plan - nu}; k++) s->plan[k] = s->plan[k + {nu}];
            s->plan_age += 1;
            answer = PAM_SHIFTED;
        }}
        if (answer < 0) {{
            s->has_plan = 0;
            for (int i = 0; i < PAM_N_U; i++) {{
                pam_real a = LQR_OFFSET[i];
                for (int j = 0; j < PAM_N_INNER; j++) a += LQR_GAIN[i * PAM_N_INNER + j] * inner[j];
                action[i] = a < -1 ? -1 : a > 1 ? 1 : a;
            }}
            return PAM_LQR;
        }}
    }}
    for (int i = 0; i < PAM_N_U; i++) {{
        pam_real a = ACTION_OP[i] + s->plan[i];
        action[i] = a < -1 ? -1 : a > 1 ? 1 : a;
    }}
    return answer;
}}
"""
    return header, source


FLOAT_FILTER_SETTINGS: dict[str, float] = {
    "primal_tol": 1e-5,
    "dual_tol": 1e-6,
    "zero_tol": 1e-6,
    "progress_tol": 1e-7,
    "pivot_tol": 1e-4,
}
"""DAQP's tolerances for the safety filter in single precision, under the filter's own ``solver_settings``.

DAQP's defaults (``dual_tol`` 1e-12, ``zero_tol`` 1e-11, ``pivot_tol`` 1e-8, ...)
are below float's resolution (1.2e-7). MPC's QPs solve in float with them;
the filter's, whose held-input terminal set adds hundreds of rows that the
shifted plan touches, did not (DCMotor-v0's stress scenario: 12 steps where
the hard QP was declared infeasible, actions 0.12 of the range from Python's).
With these, none."""


def _filter_code(policy: SafetyFilter, single: bool) -> tuple[str, str]:
    """The safety filter's C: its QP in ``theta = [x - x_op, u_prev - u_op, v_policy, d]``, the fallbacks, the pass-through rule."""
    if type(policy) is not SafetyFilter or policy.settings.solver != "daqp":
        raise TypeError(f"export_c exports {EXPORTABLE}, on DAQP; got a {type(policy).__name__} on {policy.settings.solver!r}")
    plant, layout = policy.plant, policy.inner_layout
    nx, nu = plant.n_states, plant.n_inputs
    nd = 0 if policy.observer is None else policy.observer.estimator.n_disturbances
    qp, soft_qp = policy.qp, policy.soft_qp
    n_theta = qp.linear_map.shape[1]
    setup = np.zeros(n_theta)  # the nominal operating point with the policy's action at it
    floats = FLOAT_FILTER_SETTINGS if single else {}
    hard, sizes = _qp_data("HARD", qp, {**floats, **policy.settings.solver_settings}, setup)
    soft, soft_sizes = _qp_data("SOFT", soft_qp, floats, setup)
    n, m, sn, sm = sizes["n"], sizes["m"], soft_sizes["n"], soft_sizes["m"]
    moves = qp.n_moves
    plan = moves * nu
    state = (
        _qp_member("hard", n, m)
        + _qp_member("soft", sn, sm)
        + f"    pam_real plan[{plan}];\n    int has_plan, plan_age, iterations, intervened;\n"
    )
    header = _common_header(policy, state, daqp=True)
    header = header.replace(
        "/* One step: the normalized action in [-1, 1] for an observation; returns PAM_SOLVED, PAM_SOFT, PAM_SHIFTED or PAM_LQR. */\n"
        "int pam_step(pam_state *s, const pam_real obs[PAM_N_OBS], pam_real action[PAM_N_U]);\n",
        "#define PAM_FILTER 1\n#define PAM_POLICY 4\n"
        "/* One step of the filter: the policy's proposed action (normalized) made safe; returns PAM_SOLVED (passed or\n"
        "   changed: see pam_intervened), PAM_SOFT, PAM_SHIFTED or PAM_POLICY (no plan: the proposal itself). */\n"
        "int pam_filter(pam_state *s, const pam_real obs[PAM_N_OBS], const pam_real proposal[PAM_N_U], pam_real action[PAM_N_U]);\n"
        "/* Whether the last pam_filter changed the proposal (by more than the tolerance). */\n"
        "int pam_intervened(const pam_state *s);\n",
    )
    action_op = policy.to_action(plant.u_op)
    state_at, u_at = layout["state"].start, layout["u_prev"].start
    d_at = layout["disturbance"].start if nd else 0
    source = f"""/* Generated by controllers.codegen.export_c from SafetyFilter: do not edit.
 * min |v_0 - v_policy|^2 + ... over the moves, under the model, the bounds and the held-input terminal set
 * (build_filter_qp), solved by DAQP; vectors affine in theta = [x - x_op, u_prev - u_op, v_policy, d]. */
#include <math.h>
#include <string.h>
#include "pam_controller.h"
#define PAM_INF ((pam_real)INFINITY)
#define PAM_N_PARAM {n_theta}

{_observer_code(policy)}{hard}{soft}{_array("X_OP", plant.x_op)}{_array("U_OP", plant.u_op)}{_array("ACTION_OP", action_op)}
{_qp_prelude()}
{_qp_setup_code("hard", "HARD", n, m)}{_qp_setup_code("soft", "SOFT", sn, sm)}
{_qp_lifecycle(["hard", "soft"], policy.observer is not None)}int pam_intervened(const pam_state *s) {{ return s->intervened; }}

int pam_filter(pam_state *s, const pam_real obs[PAM_N_OBS], const pam_real proposal[PAM_N_U], pam_real action[PAM_N_U]) {{
    pam_real inner[PAM_N_INNER], theta[PAM_N_PARAM], proposed[PAM_N_U], chosen[PAM_N_U];
    int its = 0, answer = PAM_SOLVED;
    observe(s, obs, inner);
    for (int i = 0; i < PAM_N_U; i++) proposed[i] = proposal[i] < -1 ? -1 : proposal[i] > 1 ? 1 : proposal[i];
    for (int i = 0; i < {nx}; i++) theta[i] = inner[{state_at} + i] - X_OP[i];
    for (int i = 0; i < PAM_N_U; i++) {{
        theta[{nx} + i] = inner[{u_at} + i] - U_OP[i];
        theta[{nx + nu} + i] = proposed[i] - ACTION_OP[i];
    }}
    for (int i = 0; i < {nd}; i++) theta[{nx + 2 * nu} + i] = inner[{d_at} + i];
    int status = solve_qp(&s->hard.work, &s->hard.qp, s->hard.f, s->hard.bupper, s->hard.blower, s->hard.x, s->hard.lam,
                          HARD_F0, HARD_FMAP, HARD_L0, HARD_LMAP, HARD_U0, HARD_UMAP, {n}, {m}, theta, &its);
    s->iterations = its;
    const c_float *solution = s->hard.x;
    if (status <= 0) {{
        status = solve_qp(&s->soft.work, &s->soft.qp, s->soft.f, s->soft.bupper, s->soft.blower, s->soft.x, s->soft.lam,
                          SOFT_F0, SOFT_FMAP, SOFT_L0, SOFT_LMAP, SOFT_U0, SOFT_UMAP, {sn}, {sm}, theta, &its);
        s->iterations += its;
        solution = s->soft.x;
        answer = PAM_SOFT;
    }}
    if (status > 0) {{
        for (int k = 0; k < {plan}; k++) s->plan[k] = (pam_real)solution[k] + ACTION_OP[k % PAM_N_U];
        s->has_plan = 1; s->plan_age = 0;
        for (int i = 0; i < PAM_N_U; i++) chosen[i] = s->plan[i];
    }} else if (s->has_plan && s->plan_age + 1 < {moves}) {{
        s->plan_age += 1;
        for (int i = 0; i < PAM_N_U; i++) chosen[i] = s->plan[s->plan_age * PAM_N_U + i];
        answer = PAM_SHIFTED;
    }} else {{
        for (int i = 0; i < PAM_N_U; i++) chosen[i] = proposed[i];
        answer = PAM_POLICY;
    }}
    pam_real change = 0;
    for (int i = 0; i < PAM_N_U; i++) {{
        pam_real d = chosen[i] > proposed[i] ? chosen[i] - proposed[i] : proposed[i] - chosen[i];
        if (d > change) change = d;
    }}
    s->intervened = change > (pam_real){policy.settings.tolerance!r};
    for (int i = 0; i < PAM_N_U; i++) {{
        pam_real a = s->intervened ? chosen[i] : proposed[i];
        action[i] = a < -1 ? -1 : a > 1 ? 1 : a;
    }}
    return answer;
}}
"""
    return header, source


def _qp_prelude() -> str:
    """The C every QP controller shares: the static arena of the embedded build and ``solve_qp`` (vectors, DAQP update, solve)."""
    return r"""#ifdef PAM_STATIC_ARENA
/* No heap: DAQP's set-up allocates from this arena once (pam_init), and frees nothing. */
#ifndef PAM_ARENA_BYTES
#define PAM_ARENA_BYTES 8192
#endif
static unsigned char pam_arena[PAM_ARENA_BYTES];
static size_t pam_arena_used;
void *pam_arena_malloc(size_t bytes) {
    size_t start = (pam_arena_used + 7u) & ~(size_t)7u;
    if (start + bytes > PAM_ARENA_BYTES) return NULL;
    pam_arena_used = start + bytes;
    return pam_arena + start;
}
void *pam_arena_calloc(size_t count, size_t size) {
    void *p = pam_arena_malloc(count * size);
    if (p != NULL) memset(p, 0, count * size);
    return p;
}
void pam_arena_free(void *p) { (void)p; }
unsigned long pam_arena_bytes_used(void) { return (unsigned long)pam_arena_used; }
#endif

/* f, bounds = offset + map obs; then DAQP's update of its LDP and a warm-started solve. Returns DAQP's exit flag. */
static int solve_qp(DAQPWorkspace *work, DAQPProblem *qp, c_float *f, c_float *bupper, c_float *blower, c_float *x,
                    c_float *lam, const pam_real *f0, const pam_real *fmap, const pam_real *l0, const pam_real *lmap,
                    const pam_real *u0, const pam_real *umap, int n, int m, const pam_real *obs, int *iterations) {
    for (int i = 0; i < n; i++) {
        pam_real v = f0[i];
        for (int j = 0; j < PAM_N_PARAM; j++) v += fmap[i * PAM_N_PARAM + j] * obs[j];
        f[i] = (c_float)v;
    }
    for (int i = 0; i < m; i++) {
        pam_real lo = l0[i], hi = u0[i];
        for (int j = 0; j < PAM_N_PARAM; j++) {
            lo += lmap[i * PAM_N_PARAM + j] * obs[j];
            hi += umap[i * PAM_N_PARAM + j] * obs[j];
        }
        blower[i] = (c_float)lo;
        bupper[i] = (c_float)hi;
    }
    qp->f = f; qp->bupper = bupper; qp->blower = blower;
    int flag = daqp_update_ldp(DAQP_UPDATE_v | DAQP_UPDATE_d, work, qp);
    if (flag < 0) { *iterations = 0; return flag; }
    DAQPResult res;
    memset(&res, 0, sizeof(res));
    res.x = x; res.lam = lam;
    daqp_solve(&res, work);
    *iterations = res.iter;
    return res.exitflag;
}

"""


def _qp_setup_code(member: str, prefix: str, n: int, m: int) -> str:
    """``setup_<member>``: DAQP set up on the QP at the setup observation, as the Python solver is."""
    return f"""static int setup_{member}(pam_state *s) {{
    int its;
    (void)its;
    {prefix.lower()}_settings(&s->{member}.settings);
    s->{member}.work.settings = &s->{member}.settings;
    for (int i = 0; i < {m}; i++) s->{member}.sense[i] = {prefix}_SENSE[i];
    /* Vectors at the setup observation, then DAQP's set-up of the dense QP (first {n} rows: the variables' bounds). */
    static c_float h[{n * n}], a[{max((m - n) * n, 1)}];
    for (int i = 0; i < {n * n}; i++) h[i] = (c_float){prefix}_H[i];
    for (int i = 0; i < {(m - n) * n}; i++) a[i] = (c_float){prefix}_A[i];
    for (int i = 0; i < {n}; i++) {{
        pam_real v = {prefix}_F0[i];
        for (int j = 0; j < PAM_N_PARAM; j++) v += {prefix}_FMAP[i * PAM_N_PARAM + j] * {prefix}_SETUP[j];
        s->{member}.f[i] = (c_float)v;
    }}
    for (int i = 0; i < {m}; i++) {{
        pam_real lo = {prefix}_L0[i], hi = {prefix}_U0[i];
        for (int j = 0; j < PAM_N_PARAM; j++) {{
            lo += {prefix}_LMAP[i * PAM_N_PARAM + j] * {prefix}_SETUP[j];
            hi += {prefix}_UMAP[i * PAM_N_PARAM + j] * {prefix}_SETUP[j];
        }}
        s->{member}.blower[i] = (c_float)lo;
        s->{member}.bupper[i] = (c_float)hi;
    }}
    DAQPProblem qp = {{{n}, {m}, {n}, h, s->{member}.f, a, s->{member}.bupper, s->{member}.blower, s->{member}.sense, NULL, 0, 0}};
    s->{member}.qp = qp;
    return setup_daqp_main(&s->{member}.qp, &s->{member}.work, NULL, 0);
}}
"""


ARENA_FLAGS = ("-DPAM_STATIC_ARENA", "-Dmalloc=pam_arena_malloc", "-Dcalloc=pam_arena_calloc", "-Dfree=pam_arena_free")
"""The embedded build's flags: DAQP's allocations (all in ``pam_init``) come from a static arena, and nothing links the heap."""


def _is_single(folder: Path) -> bool:
    """Whether an exported folder is single precision (its ``pam_config.h`` says so)."""
    return "DAQP_SINGLE_PRECISION" in (folder / "pam_config.h").read_text()


def compile_controller(
    folder: str | Path,
    output: str | Path | None = None,
    *,
    compiler: str = "cc",
    static_arena: bool = False,
    arena_bytes: int | None = None,
) -> Path:
    """Compile an exported folder into a shared library (for :class:`CPolicy` and the tests).

    Parameters
    ----------
    folder : str or Path
        An :func:`export_c` folder.
    output : str or Path, optional
        The library's path (default: ``folder/libpam_controller.so``).
    compiler : str
        The C compiler.
    static_arena : bool
        The embedded build (:data:`ARENA_FLAGS`): one state, no heap.
    arena_bytes : int, optional
        The arena's size (``PAM_ARENA_BYTES``, default 8192).

    Returns
    -------
    Path

    Raises
    ------
    RuntimeError
        If the compiler fails: the message holds its output.
    """
    folder = Path(folder)
    output = Path(output) if output is not None else folder / "libpam_controller.so"
    single = _is_single(folder)
    sources = [folder / "pam_controller.c", *sorted((folder / "daqp" / "src").glob("*.c"))]
    command = [
        compiler, "-O2", "-shared", "-fPIC", "-std=c99", "-Wall", "-Werror=implicit-function-declaration",
        *(["-DDAQP_SINGLE_PRECISION"] if single else []), *(ARENA_FLAGS if static_arena else ()),
        *([f"-DPAM_ARENA_BYTES={int(arena_bytes)}"] if arena_bytes is not None else []),
        f"-I{folder}", f"-I{folder / 'daqp' / 'include'}",
        *map(str, sources), "-o", str(output), "-lm",
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"compiling {folder} failed ({' '.join(command[:3])} ...):\n{done.stderr.strip()}")
    return output


class CPolicy:
    """An exported controller, compiled and called through ``ctypes``, behind SB3's ``predict``.

    Parameters
    ----------
    folder : str or Path
        An :func:`export_c` folder (compiled here into a temporary library unless ``library`` is given).
    library : str or Path, optional
        A library :func:`compile_controller` already built from it.
    proposer : PolicyPredictor, optional
        For an exported safety filter: the policy whose actions it filters (it runs in Python).

    Raises
    ------
    TypeError
        For an exported safety filter without a ``proposer``.
    RuntimeError
        If the folder does not compile (the compiler's message).

    Attributes
    ----------
    diagnostics : list of dict
        Per env of the last call: ``status`` (``solved``, ``soft``, ``shifted``, ``lqr``), ``fallback``
        (None when solved) and ``iterations``, as the Python policies report them.
    """

    def __init__(self, folder: str | Path, library: str | Path | None = None, *, proposer: Any = None) -> None:
        self.folder = Path(folder)
        header = (self.folder / "pam_controller.h").read_text()
        self.is_filter = "#define PAM_FILTER 1" in header
        if self.is_filter and proposer is None:
            raise TypeError("an exported safety filter needs the policy it filters: CPolicy(folder, proposer=policy)")
        self.proposer = proposer
        self.n_obs = int(header.split("#define PAM_N_OBS ")[1].split()[0])
        self.n_u = int(header.split("#define PAM_N_U ")[1].split()[0])
        self.single = _is_single(self.folder)
        if library is None:
            self._build = Path(tempfile.mkdtemp(prefix="pam-cpolicy-"))
            library = compile_controller(self.folder, self._build / "libpam_controller.so")
        self._lib = ctypes.CDLL(str(library))
        real = ctypes.c_float if self.single else ctypes.c_double
        self._real = np.float32 if self.single else np.float64
        self._lib.pam_state_size.restype = ctypes.c_ulong
        self._state_size = int(self._lib.pam_state_size())
        pointer = ctypes.c_void_p
        for name, args, result in (
            ("pam_init", [pointer], ctypes.c_int),
            ("pam_reset", [pointer], None),
            ("pam_free", [pointer], None),
            ("pam_iterations", [pointer], ctypes.c_int),
            *(
                (
                    ("pam_filter", [pointer, ctypes.POINTER(real), ctypes.POINTER(real), ctypes.POINTER(real)], ctypes.c_int),
                    ("pam_intervened", [pointer], ctypes.c_int),
                )
                if self.is_filter
                else (("pam_step", [pointer, ctypes.POINTER(real), ctypes.POINTER(real)], ctypes.c_int),)
            ),
        ):
            function = getattr(self._lib, name)
            function.argtypes, function.restype = args, result
        self._states: list[Any] = []
        # One observation and one action buffer, and their pointers, made once: a call copies into them.
        pointer_type = ctypes.POINTER(real)
        self._obs = np.zeros(self.n_obs, dtype=self._real)
        self._action = np.zeros(self.n_u, dtype=self._real)
        self._proposal = np.zeros(self.n_u, dtype=self._real)
        self._obs_pointer = self._obs.ctypes.data_as(pointer_type)
        self._action_pointer = self._action.ctypes.data_as(pointer_type)
        self._proposal_pointer = self._proposal.ctypes.data_as(pointer_type)
        self.diagnostics: list[dict[str, Any]] = []

    def _state(self, index: int) -> Any:
        while len(self._states) <= index:
            state = ctypes.create_string_buffer(self._state_size)
            flag = self._lib.pam_init(state)
            if flag < 0:
                raise RuntimeError(f"pam_init refused the controller's QP (DAQP exit flag {flag})")
            self._states.append(state)
        return self._states[index]

    def predict(
        self,
        observation: ArrayLike,
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict``: the compiled controller's actions for one observation or a batch.

        Parameters
        ----------
        observation : array_like, shape (n_obs,) or (n_envs, n_obs)
            The env's raw observation(s).
        state : object, optional
            Passed through.
        episode_start : array_like of bool, optional
            Resets those envs' plans (``pam_reset``).
        deterministic : bool
            Accepted for SB3 compatibility.

        Returns
        -------
        action : ndarray of float32
        state : object

        Raises
        ------
        ValueError
            For an observation of the wrong size or with NaN or inf.
        """
        proposals = None
        if self.is_filter:
            proposed, state = self.proposer.predict(
                observation, state=state, episode_start=episode_start, deterministic=deterministic
            )
            proposals = np.asarray(proposed, dtype=np.float64).reshape(-1, self.n_u)
        obs = np.asarray(observation, dtype=np.float64)
        single_flag = episode_start is None or np.size(np.asarray(episode_start)) == 1
        if obs.ndim == 1 and obs.shape[0] == self.n_obs and single_flag:
            # One env, the evaluator's case: preallocated buffers and pointers, one C call.
            if not math.isfinite(obs.dot(obs)) and not np.isfinite(obs).all():
                raise ValueError(f"observation must be finite, got {obs.tolist()}")
            handle = self._states[0] if self._states else self._state(0)
            if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
                self._lib.pam_reset(handle)
            self._obs[:] = obs
            answer = self._call(handle, None if proposals is None else proposals[0])
            self.diagnostics = [self._diagnostic(handle, answer)]
            return self._action.astype(np.float32), state
        batch = obs.reshape(1, -1) if obs.ndim == 1 else obs
        if obs.ndim not in (1, 2) or batch.shape[1] != self.n_obs:
            raise ValueError(f"observation must have shape ({self.n_obs},) or (n_envs, {self.n_obs}), got {obs.shape}")
        if not np.isfinite(batch).all():
            raise ValueError(f"observation must be finite, got {obs.tolist()}")
        starts = (
            np.zeros(batch.shape[0], dtype=bool)
            if episode_start is None
            else np.broadcast_to(np.asarray(episode_start, dtype=bool).reshape(-1), (batch.shape[0],))
        )
        actions = np.empty((batch.shape[0], self.n_u), dtype=np.float32)
        diagnostics = []
        for index, row in enumerate(batch):
            handle = self._state(index)
            if starts[index]:
                self._lib.pam_reset(handle)
            self._obs[:] = row
            answer = self._call(handle, None if proposals is None else proposals[index if proposals.shape[0] > 1 else 0])
            actions[index] = self._action
            diagnostics.append(self._diagnostic(handle, answer))
        self.diagnostics = diagnostics
        return (actions[0] if obs.ndim == 1 else actions), state

    def _call(self, handle: Any, proposal: NDArray[np.float64] | None) -> int:
        """One C step on the observation buffer: ``pam_step``, or ``pam_filter`` of a proposal."""
        if proposal is None:
            return int(self._lib.pam_step(handle, self._obs_pointer, self._action_pointer))
        self._proposal[:] = proposal
        return int(self._lib.pam_filter(handle, self._obs_pointer, self._proposal_pointer, self._action_pointer))

    def _diagnostic(self, handle: Any, answer: int) -> dict[str, Any]:
        name = STATUS.get(answer, f"unknown {answer}")
        info: dict[str, Any] = {
            "status": name,
            "fallback": None if answer == 0 else name,
            "iterations": self._lib.pam_iterations(handle),
        }
        if self.is_filter:
            info["intervened"] = bool(self._lib.pam_intervened(handle))
            change = float(np.abs(self._action - np.clip(self._proposal, -1.0, 1.0)).max())
            info["change"] = change if info["intervened"] else 0.0
        return info

    def close(self) -> None:
        """Free the C states' workspaces."""
        for state in self._states:
            self._lib.pam_free(state)
        self._states = []

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass


_LIBRARIES: dict[str, Path] = {}
"""Compiled libraries of this process by their source's digest: an episode's controller is compiled once per design."""


def compiled_policy(policy: LQRPolicy | MPCPolicy | SafetyFilter, precision: Precision = "double") -> CPolicy:
    """A Python controller exported, compiled (once per distinct design in this process) and loaded as a :class:`CPolicy`.

    Parameters
    ----------
    policy : LQRPolicy or MPCPolicy
    precision : {"double", "single"}

    Returns
    -------
    CPolicy
        Fresh states (a new episode's), on the shared library of this design.

    Raises
    ------
    TypeError, RuntimeError
        As :func:`export_c` and :func:`compile_controller`.
    """
    with tempfile.TemporaryDirectory(prefix="pam-export-") as directory:
        folder = export_c(policy, Path(directory) / "export", precision=precision)
        digest = hashlib.sha256(
            b"".join((folder / name).read_bytes() for name in ("pam_config.h", "pam_controller.c"))
        ).hexdigest()
        library = _LIBRARIES.get(digest)
        if library is None or not library.is_file():
            build = Path(tempfile.gettempdir()) / f"pam-controllers-{os.getpid()}"
            build.mkdir(exist_ok=True)
            library = _LIBRARIES[digest] = compile_controller(folder, build / f"{digest[:16]}.so")
        return CPolicy(folder, library=library, proposer=policy.policy if isinstance(policy, SafetyFilter) else None)


def _main(argv: Sequence[str] | None = None) -> int:  # pragma: no cover - a convenience, not an API
    del argv
    print(__doc__)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_main())
