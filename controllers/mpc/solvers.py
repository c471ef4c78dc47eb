"""QP solver adapters with one interface: ``load(qp)``, ``solve(parameters) -> (solution or None, status, iterations)``.

:class:`OSQPSolver` (ADMM, sparse) and :class:`DAQPSolver` (dual active set,
dense; the default, fastest at these sizes). The OSQP extension fast path is
isolated here: it is the only place that reaches past a library's public API.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any, cast

import numpy as np
import osqp
from numpy.typing import NDArray
from scipy import sparse

from controllers._finite import all_finite
from controllers.mpc.qp import QP

__all__ = [
    "OSQP_ACCURACY",
    "OSQP_CONDENSED_SETTINGS",
    "OSQP_REFINE_ACCURACY",
    "OSQP_RESCUE_SETTINGS",
    "OSQP_SETTINGS",
    "DAQPSolver",
    "OSQPSolver",
    "make_solver",
]

OSQP_ACCURACY = 1e-6
"""The residual every OSQP answer here meets: one above it goes on towards :data:`OSQP_REFINE_ACCURACY`, or fails."""

OSQP_REFINE_ACCURACY = 1e-8
"""Where ADMM goes on to (and polishes again from) when an answer at a looser tolerance misses :data:`OSQP_ACCURACY`.

Two orders below it, so that such an answer matches an exact solver's to
the digits the metrics show: ``bench/solver_rows.py`` finds every metric
of the main job's MPC episodes within 3.9e-5 relative of DAQP's, where
going on only to 1e-6 left the muscle's mean input rate on one stress
episode 1.2e-4 apart (first moves 2.4e-7 off a bound they sit on).
"""

OSQP_SETTINGS: dict[str, Any] = {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": False, "max_iter": 10000}
"""OSQP settings of every MPC QP here (a policy's ``solver_settings`` override them)."""

OSQP_CONDENSED_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-3,
    "eps_rel": 1e-3,
    "check_termination": 10,
    "rho": 0.3,
    "adaptive_rho": False,
    "polishing": True,
}
"""Over :data:`OSQP_SETTINGS` for QPs with no equality rows (the condensed formulation).

ADMM stops at 1e-3 (checked every 10 iterations) and polishing (one KKT
solve on the active set ADMM found) makes the answer exact; when a residual is still above
:data:`OSQP_ACCURACY`, :class:`OSQPSolver` goes on towards :data:`OSQP_REFINE_ACCURACY` and polishes again. A fixed ``rho`` of
0.3 without adaptation: on the condensed MPC QPs (``bench/osqp_settings.py``)
adaptive ``rho`` took more iterations and hit the iteration limit on some
steps. On the sparse formulation's QPs it is the other way round (fixed
``rho`` needed thousands of iterations), so they keep OSQP's defaults.
A QP these settings fail on (the iteration limit, near infeasibility) is
solved once more by a second workspace with :data:`OSQP_RESCUE_SETTINGS`.
"""


OSQP_RESCUE_SETTINGS: dict[str, Any] = {
    "rho": 0.1,
    "adaptive_rho": True,
    "eps_abs": OSQP_ACCURACY,
    "eps_rel": OSQP_ACCURACY,
    "polishing": False,
}
"""OSQP's own ``rho`` and adaptation, ADMM to :data:`OSQP_ACCURACY`: where a fixed ``rho`` failed.

On near-infeasible QPs (the muscle's stress scenario) fixed-``rho`` ADMM can
run out of iterations where adaptive ``rho`` converges.
"""


class OSQPSolver:
    """One OSQP workspace for a QP; ``solve(w)`` updates the vectors and warm-starts from the last solution.

    Per step it calls the extension object that ``osqp.OSQP`` wraps (its
    ``update_data_vec`` and ``solve``, as ``OSQP.update`` / ``OSQP.solve``
    do): the wrapper re-imports its algebra module and rebuilds a namespace of
    every info field on each call, which costs more than the solve itself on
    QPs this small. Infinite bounds become OSQP_INFTY once, here, as the
    wrapper would do every step (their rows do not depend on the parameter).
    With polishing on, the QP OSQP sees has one decoupled variable more
    (:meth:`_anchored`); answers and ``source`` are the caller's QP's.

    Parameters
    ----------
    qp : QP
        The problem (its matrices are set up once).
    settings : mapping
        OSQP settings (:data:`OSQP_SETTINGS` and the caller's).
    parameters : ndarray, shape (n_theta,)
        A parameter value to set the vectors up at (any would do).

    Attributes
    ----------
    source : QP
        The QP as given (``qp`` holds what OSQP solves: infinite bounds clamped, and anchored when polishing).
    resetups : int
        How often :meth:`load` had to set the workspace up again.
    rescues : int
        How often a failed solve was tried again with :data:`OSQP_RESCUE_SETTINGS` (fixed ``rho`` only).
    """

    def __init__(self, qp: QP, settings: Mapping[str, Any], parameters: NDArray[np.float64]) -> None:
        self._settings, self._parameters = settings, parameters
        self.resetups = self.rescues = 0
        self._setup(qp)

    def _setup(self, qp: QP) -> None:
        self._osqp = osqp.OSQP()
        self._n, source = qp.n_variables, qp
        self._polishing = bool(self._settings.get("polishing", False))
        given_hessian, given_matrix = qp.hessian.tocsc(), qp.constraint_matrix.tocsc()
        # The caller's sparsity: load() updates values in place while it stays the same.
        self._patterns = (given_hessian.indptr, given_hessian.indices, given_matrix.indptr, given_matrix.indices)
        if self._polishing:
            self._anchor = _anchor_structure(given_hessian, given_matrix, self._n)
        qp = self._anchored(qp)
        q, low, high = qp.vectors(self._parameters)
        hessian, matrix = qp.hessian.tocsc(), qp.constraint_matrix.tocsc()
        # Where the upper triangle's entries sit in the full Hessian's data (numbered from 1: triu drops zeros).
        numbered = sparse.csc_matrix(
            (np.arange(1, hessian.nnz + 1, dtype=np.float64), hessian.indices, hessian.indptr), shape=hessian.shape
        )
        self._upper = sparse.triu(numbered, format="csc").data.astype(np.int64) - 1
        self._osqp.setup(sparse.triu(hessian, format="csc"), q, matrix, low, high, **self._settings)
        self._clamp(qp, source)
        self._loose = {key: self._settings[key] for key in ("eps_abs", "eps_rel", "polishing") if key in self._settings}
        # Answers at eps <= OSQP_ACCURACY already meet OSQP's own test at it: only looser ones are checked.
        self._check = max(self._settings.get("eps_abs", 1e-3), self._settings.get("eps_rel", 1e-3)) > OSQP_ACCURACY
        self._rescuable = self._check and not self._settings.get("adaptive_rho", True)
        self._rescue: OSQPSolver | None = None  # made at the first failed solve that may be rescued
        self._ext = getattr(self._osqp, "_solver", None)
        if not (hasattr(self._ext, "update_data_vec") and hasattr(self._ext, "solution")):
            self._ext = None  # another osqp release: use the public API

    def _anchored(self, qp: QP) -> QP:
        """What OSQP solves: ``qp``, or when polishing ``qp`` with one more variable ``s``, cost ``s**2 / 2 + s``, held at 0.

        ``s``'s equality row is active at every solution (multiplier -1), so
        polishing always has an active set: with none, osqp 1.x prints
        "Polishing not needed" to stdout on every such solve whatever
        ``verbose`` says. ``s`` is decoupled from the other variables and
        dropped from the answer. ``qp`` must have the set-up QP's sparsity:
        its matrices are placed by the index maps of :func:`_anchor_structure`
        (no sparse algebra per call; the adaptive MPC loads a QP every step).
        """
        if not self._polishing:
            return qp
        n, zero = qp.n_variables, np.zeros((1, qp.n_parameters))
        (h_from, h_indices, h_indptr, h_shape), (a_from, a_indices, a_indptr, a_shape) = self._anchor
        hessian = sparse.csc_matrix((np.append(qp.hessian.tocsc().data, 1.0)[h_from], h_indices, h_indptr), shape=h_shape)
        matrix = sparse.csc_matrix(
            (np.append(qp.constraint_matrix.tocsc().data, 1.0)[a_from], a_indices, a_indptr), shape=a_shape
        )

        def row_n(rows: NDArray[Any], value: Any) -> NDArray[Any]:  # the anchor's row inserted at n (np.insert costs 5x)
            return np.concatenate([rows[:n], value, rows[n:]])

        return QP(
            hessian=hessian,
            constraint_matrix=matrix,
            linear0=np.append(qp.linear0, 1.0),
            linear_map=np.vstack([qp.linear_map, zero]),
            lower0=row_n(qp.lower0, [0.0]),
            lower_map=row_n(qp.lower_map, zero),
            upper0=row_n(qp.upper0, [0.0]),
            upper_map=row_n(qp.upper_map, zero),
            equality=row_n(qp.equality, [True]),
            input_index=qp.input_index,
            n_moves=qp.n_moves,
        )

    def _clamp(self, qp: QP, source: QP) -> None:
        """Hold ``qp`` (what OSQP solves) with infinite bounds clamped, and ``source`` (the caller's QP)."""
        self.source = source
        infinity = float(self._osqp.constant("OSQP_INFTY"))
        self.qp = replace(qp, lower0=np.maximum(qp.lower0, -infinity), upper0=np.minimum(qp.upper0, infinity))

    def load(self, qp: QP) -> None:
        """Switch to another QP of the same size.

        Its matrix values are updated in place (warm start kept) when the
        sparsity is the same, else the workspace is set up again (counted in ``resetups``).

        Parameters
        ----------
        qp : QP
        """
        source, hessian, matrix = qp, qp.hessian, qp.constraint_matrix
        same = all(
            new is old or np.array_equal(new, old)
            for new, old in zip((hessian.indptr, hessian.indices, matrix.indptr, matrix.indices), self._patterns)
        )
        if same:
            qp = self._anchored(source)
            self._osqp.update(Px=qp.hessian.data[self._upper], Ax=qp.constraint_matrix.data)
            self._clamp(qp, source)
            if self._rescue is not None:
                self._rescue.load(source)
        else:
            self.resetups += 1
            self._setup(source)

    def solve(self, parameters: NDArray[np.float64]) -> tuple[NDArray[np.float64] | None, str, int]:
        """Solve at a parameter value, warm-started from the last solution.

        When ADMM runs at a tolerance looser than :data:`OSQP_ACCURACY` and the
        answer's primal or dual residual is above it (polishing failed or is
        off), ADMM goes on from it towards :data:`OSQP_REFINE_ACCURACY` and
        polishes again; the answer then counts when its residuals are at most
        :data:`OSQP_ACCURACY`. At a tolerance of :data:`OSQP_ACCURACY` or
        tighter, an answer counts when OSQP solved it (not "solved
        inaccurate"). With a fixed ``rho``, a solve that fails that is tried
        again with :data:`OSQP_RESCUE_SETTINGS`.

        Parameters
        ----------
        parameters : ndarray, shape (n_theta,)

        Returns
        -------
        solution : ndarray or None
            The minimizer, or None when OSQP did not solve (infeasible, iteration limit, ...).
        status : str
            OSQP's status text.
        iterations : int
            ADMM iterations, of every solve it took.

        Raises
        ------
        KeyboardInterrupt
            When Ctrl-C arrived during the solve (OSQP's own handler caught it).
        """
        q, low, high = self.qp.vectors(parameters)
        status, text, iterations, residual, x = self._run(q, low, high)
        if self._check and status in _OSQP_ANSWERED and residual > OSQP_ACCURACY:
            # Polishing failed (or is off) and ADMM stopped above the accuracy the counting assumes: go on from
            # here, and polish again (from closer, polishing finds the active set more often).
            self._osqp.update_settings(eps_abs=OSQP_REFINE_ACCURACY, eps_rel=OSQP_REFINE_ACCURACY)
            try:
                status, text, more, residual, x = self._run(None, None, None)
            finally:
                self._osqp.update_settings(**self._loose)
            iterations += more
        # An answer counts only at the accuracy asked for: "solved inaccurate", or a residual still above
        # OSQP_ACCURACY, can sit 1e-5 outside a bound the QP can barely meet, with a first move far from the
        # minimizer's (the muscle's stress scenario); it goes to the rescue, then to the policy's fallbacks.
        # After going on towards OSQP_REFINE_ACCURACY, the residual decides, whether or not ADMM got there.
        if (status == osqp.SolverStatus.OSQP_SOLVED and not self._check) or (
            self._check and status in _OSQP_ITERATES and residual <= OSQP_ACCURACY
        ):
            if not all_finite(x[: self._n]):
                return None, "non-finite solution", iterations
            return x[: self._n], text, iterations
        if not self._rescuable:
            return None, text, iterations
        if self._rescue is None:
            self._rescue = OSQPSolver(self.source, {**self._settings, **OSQP_RESCUE_SETTINGS}, self._parameters)
        self.rescues += 1
        solution, text, more = self._rescue.solve(parameters)
        return solution, text, iterations + more

    def _run(
        self, q: NDArray | None, low: NDArray | None, high: NDArray | None
    ) -> tuple[int, str, int, float, NDArray[np.float64]]:
        """One OSQP solve (after updating the vectors, unless None): status value and text, iterations, largest residual, x."""
        if self._ext is None:
            if q is not None:
                self._osqp.update(q=q, l=low, u=high)
            result = self._osqp.solve(raise_error=False)
            info, x = result.info, result.x
        else:
            if q is not None:
                self._ext.update_data_vec(q=q, l=low, u=high)
            self._ext.solve()
            info, x = self._ext.info, np.array(self._ext.solution.x)
        if info.status_val == osqp.SolverStatus.OSQP_SIGINT or (_OSQP_INTERRUPTED is not None and _OSQP_INTERRUPTED()):
            # OSQP catches Ctrl-C during a solve with its own handler: it returns "interrupted" when it
            # notices in time, and otherwise (the signal came during its last iteration) finishes and
            # forgets it. Its flag says either way; without this the interrupt would be swallowed (the
            # episode going on, an interrupted solve counted as a failure and a fallback).
            raise KeyboardInterrupt("OSQP's solve was interrupted (Ctrl-C)")
        return info.status_val, info.status, info.iter, max(info.prim_res, info.dual_res), x


_AnchorMap = tuple[NDArray[np.int64], NDArray[np.int32], NDArray[np.int32], tuple[int, int]]


def _anchor_structure(hessian: sparse.csc_matrix, matrix: sparse.csc_matrix, n: int) -> tuple[_AnchorMap, _AnchorMap]:
    """Where each entry of the anchored Hessian and constraint matrix comes from, once per sparsity.

    The anchored matrices (:meth:`OSQPSolver._anchored`) are built here with
    sparse algebra from copies numbered 1..nnz, the anchor's entry numbered
    nnz + 1; their data, minus 1, index ``[data, 1.0]`` of any QP with this sparsity.

    Returns
    -------
    (hessian map, constraint map)
        Each ``(source index per entry, indices, indptr, shape)`` of the anchored CSC matrix.
    """

    def numbered(matrix: sparse.csc_matrix) -> sparse.csc_matrix:
        return sparse.csc_matrix(
            (np.arange(1, matrix.nnz + 1, dtype=np.float64), matrix.indices, matrix.indptr), shape=matrix.shape
        )

    h, a = numbered(hessian), numbered(matrix)
    anchored_h = sparse.block_diag([h, sparse.csc_matrix([[hessian.nnz + 1.0]])], format="csc")
    anchored_a = sparse.bmat([[a[:n], None], [None, sparse.csc_matrix([[matrix.nnz + 1.0]])], [a[n:], None]], format="csc")

    def entry(anchored: sparse.csc_matrix) -> _AnchorMap:
        return anchored.data.astype(np.int64) - 1, anchored.indices, anchored.indptr, anchored.shape

    return entry(anchored_h), entry(anchored_a)


_OSQP_ANSWERED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
"""OSQP statuses that come with an answer (which :meth:`OSQPSolver.solve` accepts only at :data:`OSQP_ACCURACY`)."""
_OSQP_ITERATES = (*_OSQP_ANSWERED, osqp.SolverStatus.OSQP_MAX_ITER_REACHED)
"""And those whose last iterate may still meet :data:`OSQP_ACCURACY` (going on towards :data:`OSQP_REFINE_ACCURACY`)."""


def _interrupt_flag() -> Callable[[], int] | None:
    """OSQP's C ``osqp_is_interrupted()``: whether a SIGINT reached its handler during the last solve (None if not exported)."""
    try:
        from osqp import ext_builtin

        function = ctypes.CDLL(ext_builtin.__file__).osqp_is_interrupted
    except (ImportError, OSError, AttributeError):
        return None
    function.restype, function.argtypes = ctypes.c_int, []
    return cast(Callable[[], int], function)


_OSQP_INTERRUPTED = _interrupt_flag()


class DAQPSolver:
    """One DAQP workspace (dual active set, warm-started from the last active set).

    Parameters
    ----------
    qp : QP
        The problem.
    settings : mapping
        DAQP settings.
    parameters : ndarray, shape (n_theta,)
        A parameter value to set the vectors up at.

    Attributes
    ----------
    source : QP
        The QP it was set up for.
    """

    def __init__(self, qp: QP, settings: Mapping[str, Any], parameters: NDArray[np.float64]) -> None:
        self._settings, self._parameters = settings, parameters
        self.load(qp)

    def load(self, qp: QP) -> None:
        """Set up for a QP (DAQP works on dense matrices: switching QPs is a new setup, cheap at these sizes).

        Parameters
        ----------
        qp : QP

        Raises
        ------
        ValueError
            If DAQP refuses the QP (a Hessian that is not positive definite).
        """
        import daqp  # optional dependency, imported only when asked for

        self.qp = self.source = qp
        n = qp.n_variables
        sense = np.where(qp.equality, 5, 0).astype(np.int32)
        self._model = daqp.Model()
        q, low, high = qp.vectors(self._parameters)
        exitflag, _ = self._model.setup(qp.hessian.toarray(), q, qp.constraint_matrix[n:].toarray(), high, low, sense)
        if exitflag < 0:
            raise ValueError(f"DAQP could not set up this QP (exit flag {exitflag}); its Hessian must be positive definite")
        unknown = sorted(set(self._settings) - set(self._model.settings))
        if unknown:
            raise ValueError(
                f"unknown DAQP setting(s) {unknown} in `solver_settings`; DAQP's settings are {sorted(self._model.settings)}"
            )
        # The setter applies the given keys (item assignment would change a copy: DAQP's getter builds a new dict).
        self._model.settings = dict(self._settings)

    @property
    def settings(self) -> dict[str, float]:
        """Every DAQP setting this workspace runs with (DAQP's defaults with the overrides), by name."""
        return {key: float(value) for key, value in self._model.settings.items()}

    def solve(self, parameters: NDArray[np.float64]) -> tuple[NDArray[np.float64] | None, str, int]:
        """Solve at a parameter value, warm-started from the last active set.

        Parameters
        ----------
        parameters : ndarray, shape (n_theta,)

        Returns
        -------
        solution : ndarray or None
            The minimizer, or None when DAQP did not solve.
        status : str
        iterations : int
        """
        q, low, high = self.qp.vectors(parameters)
        self._model.update(f=q, bupper=high, blower=low)
        x, _, exitflag, info = self._model.solve()
        if exitflag > 0 and not all_finite(x):
            # Finite data so large that DAQP's arithmetic overflowed: no answer.
            return None, "non-finite solution", info["iterations"]
        return (x if exitflag > 0 else None), _DAQP_STATUS.get(exitflag, f"daqp exit {exitflag}"), info["iterations"]


# DAQP's exit flags (https://darnstrom.github.io/daqp/parameters).
_DAQP_STATUS = {
    1: "solved",
    2: "solved (soft constraints violated)",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "non-convex",
    -6: "initial point infeasible",
}


def make_solver(name: str, qp: QP, settings: Mapping[str, Any], parameters: NDArray[np.float64]) -> OSQPSolver | DAQPSolver:
    """A solver workspace by name.

    Parameters
    ----------
    name : {"osqp", "daqp"}
    qp : QP
    settings : mapping
        The solver's settings, over its defaults (for OSQP :data:`OSQP_SETTINGS`, and
        :data:`OSQP_CONDENSED_SETTINGS` over them for a QP with no equality rows).
    parameters : ndarray, shape (n_theta,)
        A parameter value to set the vectors up at.

    Returns
    -------
    OSQPSolver or DAQPSolver

    Raises
    ------
    ValueError
        For an unknown name.
    """
    if name == "osqp":
        condensed = {} if qp.equality.any() else OSQP_CONDENSED_SETTINGS
        return OSQPSolver(qp, {**OSQP_SETTINGS, **condensed, **settings}, parameters)
    if name == "daqp":
        return DAQPSolver(qp, dict(settings), parameters)
    raise ValueError(f"`solver` must be one of ['osqp', 'daqp'], got {name!r}")
