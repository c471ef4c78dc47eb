"""The first step of the export: a controller as data, and the C templates (``templates/``) that run it, written to a folder.

:func:`export_c` writes an :class:`~controllers.lqr.LQRPolicy`, an
:class:`~controllers.mpc.MPCPolicy` or a :class:`~controllers.safety.SafetyFilter`
as a self-contained C library: ``pam_config.h`` (the precision, the
controller's kind and sizes, from ``pam_config.h.in``), ``pam_data.h`` (its
matrices and DAQP settings as ``static const`` data), the templates
``pam_controller.h``, ``pam_common.h`` and the kind's ``pam_controller.c``
copied as they are, DAQP 0.11.0's own C sources (the solver ``MPCPolicy``
runs by default, so the compiled MPC solves the same QP with the same code),
a ``Makefile`` and a ``CMakeLists.txt``. Everything that varies between
controllers is in the two generated headers; the C itself lives in the
templates, which an editor and a C linter read as any C file.
"""

from __future__ import annotations

import shutil
import string
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers.export.build import ARENA_FLAGS
from controllers.lqr import LQRPolicy
from controllers.mpc.linear import MPCPolicy
from controllers.mpc.solvers import DAQPSolver
from controllers.safety import SafetyFilter

__all__ = ["DAQP_SOURCES", "EXPORTABLE", "FLOAT_FILTER_SETTINGS", "TEMPLATES", "Precision", "export_c"]

EXPORTABLE = (
    "LQRPolicy, MPCPolicy (linear MPC: hard or soft constraints, control horizon, preview) and SafetyFilter "
    "(the linear predictive safety filter; its wrapped policy stays in Python)"
)
"""What :func:`export_c` exports."""
TEMPLATES = Path(__file__).resolve().parent / "templates"
"""The C templates: ``pam_config.h.in``, ``pam_controller.h``, ``pam_common.h``, ``lqr.c``, ``mpc.c``, ``filter.c``, build files."""
DAQP_SOURCES = Path(__file__).resolve().parent.parent / "csrc" / "daqp"
"""DAQP 0.11.0's C sources (MIT), vendored."""
Precision = Literal["double", "single"]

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

_INT_SETTINGS = {"cycle_tol", "iter_limit", "eq_reduction", "presolve"}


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
    policy : LQRPolicy, MPCPolicy or SafetyFilter
        The designed controller (its current settings and model).
    folder : str or Path
        Where to write it.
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
    single = precision == "single"
    if isinstance(policy, SafetyFilter):
        kind, config, data = "filter", *_filter(policy, single)
    elif isinstance(policy, MPCPolicy):
        kind, config, data = "mpc", *_mpc(policy)
    else:
        kind, config, data = "lqr", *_lqr(policy)
    folder = Path(folder)
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())) and not overwrite:
        raise FileExistsError(f"{folder} exists and is not empty; pass overwrite=True to write into it, or another folder")
    folder.mkdir(parents=True, exist_ok=True)
    low, high = policy.trusted_range
    data = _array("OBS_LOW", low) + _array("OBS_HIGH", high) + _observer_data(policy) + data
    config = {**_sizes(policy), **config, "source": type(policy).__name__, "single": int(single), **_kinds(kind)}
    (folder / "pam_config.h").write_text(_render("pam_config.h.in", config))
    (folder / "pam_data.h").write_text(
        f"/* Generated by controllers.export from {type(policy).__name__}: the controller's data, do not edit. */\n{data}"
    )
    for name in ("pam_controller.h", "pam_common.h"):
        shutil.copyfile(TEMPLATES / name, folder / name)
    shutil.copyfile(TEMPLATES / f"{kind}.c", folder / "pam_controller.c")
    sources = ["pam_controller.c"]
    if kind != "lqr":
        target = folder / "daqp"
        if target.exists():
            shutil.rmtree(target)
        shutil.copytree(DAQP_SOURCES, target)
        sources += [f"daqp/src/{p.name}" for p in sorted((DAQP_SOURCES / "src").glob("*.c"))]
    build = {"sources": " ".join(sources), "arena": " ".join(ARENA_FLAGS), "single": int(single)}
    (folder / "Makefile").write_text(_render("Makefile.in", {**build, "flags": "-DDAQP_SINGLE_PRECISION" if single else ""}))
    (folder / "CMakeLists.txt").write_text(_render("CMakeLists.txt.in", build))
    return folder


def _render(name: str, values: Mapping[str, Any]) -> str:
    """A ``string.Template`` of :data:`TEMPLATES` with every placeholder filled (a missing one raises ``KeyError``)."""
    return string.Template((TEMPLATES / name).read_text()).substitute(values)


def _kinds(kind: str) -> dict[str, int]:
    return {name: int(name == kind) for name in ("lqr", "mpc", "filter")}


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


def _sizes(policy: LQRPolicy | MPCPolicy | SafetyFilter) -> dict[str, Any]:
    """What every controller's ``pam_config.h`` says of its observation and estimator (zeros where there is none)."""
    layout = policy.observation_layout
    inner_size = policy.observation_size if policy.observer is None else max(p.stop for p in policy.observer.layout.values())
    values: dict[str, Any] = {
        "n_obs": policy.observation_size,
        "n_u": policy.plant.n_inputs,
        "n_inner": inner_size,
        "u_prev_at": layout["u_prev"].start,
        "observer": 0,
        **dict.fromkeys(("nx", "nd", "nm", "ny", "measured_at", "reference_at", "reference_width"), 0),
        **dict.fromkeys(("inner_state_at", "inner_u_at", "inner_reference_at", "inner_d_at"), 0),
        **dict.fromkeys(("n_param", "hard_n", "hard_m", "hard_input_at", "soft", "soft_n", "soft_m", "soft_input_at"), 0),
        "moves": 1,
        "tolerance": "0",
    }
    inner = policy.inner_layout
    values.update(
        nx=policy.plant.n_states,
        inner_state_at=inner.get("state", inner.get("output", slice(0, 0))).start,
        inner_u_at=inner["u_prev"].start,
    )
    observer = policy.observer
    if observer is not None:
        estimator = observer.estimator
        measured = layout["output" if observer.outputs_only else "state"]
        reference = layout["reference"]
        values.update(
            observer=2 if observer.outputs_only else 1,
            nx=estimator.n_states,
            nd=estimator.n_disturbances,
            nm=estimator.c.shape[0],
            ny=measured.stop - measured.start,
            measured_at=measured.start,
            reference_at=reference.start,
            reference_width=reference.stop - reference.start,
            inner_reference_at=observer.layout["reference"].start,
            inner_d_at=observer.layout["disturbance"].start,
        )
    return values


def _observer_data(policy: LQRPolicy | MPCPolicy | SafetyFilter) -> str:
    """The estimator's matrices (:class:`~controllers.estimation.StateObserver`), or nothing without one."""
    observer, plant = policy.observer, policy.plant
    if observer is None:
        return ""
    estimator = observer.estimator
    nx = estimator.n_states
    specific = (
        _array("EST_Y_OP", plant.y_op) + _array("EST_NX", plant.steady_state_gains()[0])
        if observer.outputs_only
        else _array("EST_CM", estimator.c[:, :nx])
    )
    return (
        _array("EST_X_OP", plant.x_op) + _array("EST_U_OP", plant.u_op) + _array("EST_AD", plant.ad)
        + _array("EST_BD", plant.bd) + _array("EST_G", estimator.g) + _array("EST_C", estimator.c)
        + _array("EST_L", estimator.gain) + specific
    )  # fmt: skip


def _lqr(policy: LQRPolicy) -> tuple[dict[str, Any], str]:
    offset, gain = policy.affine_law
    action_op = np.clip(policy.to_action(policy.plant.u_op), -1, 1)
    return {}, _array("LQR_OFFSET", offset) + _array("LQR_GAIN", gain) + _array("ACTION_OP", action_op)


def _qp(prefix: str, qp: Any, settings: Mapping[str, Any], setup: NDArray[np.float64]) -> tuple[dict[str, int], str]:
    """One QP's sizes and data (DAQP's dense form): arrays, DAQP's settings and the ``pam_qp_data`` that names them."""
    n = qp.n_variables
    matrix = qp.constraint_matrix.toarray()
    m = matrix.shape[0]
    if not np.array_equal(matrix[:n], np.eye(n)):
        raise TypeError("export_c expects the QP's first rows to be the variables' own bounds (as build_qp writes them)")
    daqp = DAQPSolver(qp, settings, setup).settings  # DAQP's defaults and the policy's overrides, as Python runs them
    lower = prefix.lower()
    assignments = "".join(
        f"    settings->{key} = ({'int' if key in _INT_SETTINGS else 'c_float'}){value!r};\n" for key, value in daqp.items()
    )
    text = (
        _array(f"{prefix}_H", qp.hessian.toarray()) + _array(f"{prefix}_A", matrix[n:])
        + _array(f"{prefix}_F0", qp.linear0) + _array(f"{prefix}_FMAP", qp.linear_map)
        + _array(f"{prefix}_L0", qp.lower0) + _array(f"{prefix}_LMAP", qp.lower_map)
        + _array(f"{prefix}_U0", qp.upper0) + _array(f"{prefix}_UMAP", qp.upper_map)
        + _array(f"{prefix}_SENSE", np.where(qp.equality, 5, 0), "int") + _array(f"{prefix}_SETUP", setup)
        + f"static c_float {prefix}_H_WORK[{n * n}], {prefix}_A_WORK[{max((m - n) * n, 1)}];\n"
        + f"static void {lower}_settings(DAQPSettings *settings) {{\n    daqp_default_settings(settings);\n{assignments}}}\n"
        + f"static const pam_qp_data {prefix} = {{{prefix}_H, {prefix}_A, {prefix}_F0, {prefix}_FMAP, {prefix}_L0, "
        + f"{prefix}_LMAP, {prefix}_U0, {prefix}_UMAP, {prefix}_SETUP, {prefix}_SENSE, {prefix}_H_WORK, {prefix}_A_WORK, "
        + f"{n}, {m}, {lower}_settings}};\n"
    )  # fmt: skip
    return {f"{lower}_n": n, f"{lower}_m": m, f"{lower}_input_at": qp.input_index}, text


def _mpc(policy: MPCPolicy) -> tuple[dict[str, Any], str]:
    if policy.settings.solver != "daqp":
        raise TypeError(
            f"export_c compiles MPC on DAQP (its C sources ship with it); this MPCPolicy solves with {policy.settings.solver!r}: "
            "build it with solver='daqp' (the default)"
        )
    design, settings, setup = policy.nominal, policy.settings.solver_settings, policy.setup_observation
    sizes, data = _qp("HARD", design.observation_qp, settings, setup)
    if policy.soft(design) is not None:
        # The soft retry runs on DAQP with the policy's settings (as MPCPolicy does when its solver is DAQP, as here).
        soft_sizes, soft_data = _qp("SOFT", design.observation_soft_qp, settings, setup)
        sizes, data = {**sizes, **soft_sizes, "soft": 1}, data + soft_data
    offset, gain = policy.lqr.affine_law
    data += _array("ACTION_OP", design.action_op) + _array("LQR_OFFSET", offset) + _array("LQR_GAIN", gain)
    n_inner = max(p.stop for p in policy.observer.layout.values()) if policy.observer else policy.observation_size
    # The QP's vectors are affine in the observation the law acts on.
    return {**sizes, "n_param": n_inner, "moves": policy.settings.control_horizon}, data


def _filter(policy: SafetyFilter, single: bool) -> tuple[dict[str, Any], str]:
    """The safety filter's QP in ``theta = [x - x_op, u_prev - u_op, v_policy, d]``, its fallbacks and its stand-in."""
    if type(policy) is not SafetyFilter or policy.settings.solver != "daqp":
        raise TypeError(f"export_c exports {EXPORTABLE}, on DAQP; got a {type(policy).__name__} on {policy.settings.solver!r}")
    plant = policy.plant
    n_theta = policy.qp.linear_map.shape[1]
    setup = np.zeros(n_theta)  # the nominal operating point with the policy's action at it
    floats = FLOAT_FILTER_SETTINGS if single else {}
    sizes, data = _qp("HARD", policy.qp, {**floats, **policy.settings.solver_settings}, setup)
    soft_sizes, soft_data = _qp("SOFT", policy.soft_qp, floats, setup)
    data += soft_data + _array("X_OP", plant.x_op) + _array("U_OP", plant.u_op)
    data += _array("ACTION_OP", policy.to_action(plant.u_op)) + _array("U_LOW", policy.limits.input_lower)
    data += _array("U_HALF", policy.u_half)
    config = {**sizes, **soft_sizes, "soft": 1, "n_param": n_theta, "moves": policy.qp.n_moves}
    return {**config, "nd": 0 if policy.observer is None else policy.observer.estimator.n_disturbances,
            "tolerance": repr(policy.settings.tolerance)}, data  # fmt: skip
