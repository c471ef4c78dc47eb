"""The third step of the export: a compiled controller loaded through ``ctypes``, behind SB3's ``predict``.

:class:`CPolicy` calls an exported folder's library (``pam_step``, or a
filter's ``pam_filter``), so the evaluator can score the compiled controller
beside the Python one on the same episodes; :func:`compiled_policy` exports,
compiles (once per design in a process) and loads a Python controller.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controllers.export.build import compile_controller, is_single
from controllers.export.generate import Precision, export_c
from controllers.lqr import LQRPolicy
from controllers.mpc.linear import MPCPolicy
from controllers.safety import SafetyFilter

__all__ = ["STATUS", "CPolicy", "compiled_policy"]

STATUS = {0: "solved", 1: "soft", 2: "shifted", 3: "lqr", 4: "policy", 5: "invalid observation", 6: "invalid proposal"}
"""``pam_step``'s and ``pam_filter``'s return values: which answer they gave (the Python policies' ``fallback``)."""


def _define(config: str, name: str) -> int:
    """An integer ``#define`` of ``pam_config.h``."""
    return int(config.split(f"#define {name} ")[1].split()[0])


class CPolicy:
    """An exported controller, compiled and called through ``ctypes``, behind SB3's ``predict``.

    Parameters
    ----------
    folder : str or Path
        An :func:`~controllers.export.export_c` folder (compiled here into a temporary library unless ``library`` is given).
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
        config = (self.folder / "pam_config.h").read_text()
        self.is_filter = _define(config, "PAM_IS_FILTER") == 1
        if self.is_filter and proposer is None:
            raise TypeError("an exported safety filter needs the policy it filters: CPolicy(folder, proposer=policy)")
        self.proposer = proposer
        self.n_obs, self.n_u = _define(config, "PAM_N_OBS"), _define(config, "PAM_N_U")
        self.single = is_single(self.folder)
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
            ("pam_trusted", [ctypes.POINTER(real)], ctypes.c_int),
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
        self._missed_starts: NDArray[np.bool_] | None = None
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
            Always finite: an observation with NaN or inf goes to the C step, which answers it
            (``status`` ``"invalid observation"``), as firmware calling ``pam_step`` would see.
        state : object

        Raises
        ------
        ValueError
            For an observation of the wrong size.
        """
        obs = np.asarray(observation, dtype=np.float64)
        proposals = None
        if self.is_filter:
            proposals, state = self._proposals(obs, state, episode_start, deterministic)
        single_flag = episode_start is None or np.size(np.asarray(episode_start)) == 1
        if obs.ndim == 1 and obs.shape[0] == self.n_obs and single_flag:
            # One env, the evaluator's case: preallocated buffers and pointers, one C call.
            handle = self._states[0] if self._states else self._state(0)
            if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
                self._lib.pam_reset(handle)
            self._load(self._obs, obs)
            answer = self._call(handle, None if proposals is None else proposals[0])
            self.diagnostics = [self._diagnostic(handle, answer)]
            return self._action.astype(np.float32), state
        batch = obs.reshape(1, -1) if obs.ndim == 1 else obs
        if obs.ndim not in (1, 2) or batch.shape[1] != self.n_obs:
            raise ValueError(f"observation must have shape ({self.n_obs},) or (n_envs, {self.n_obs}), got {obs.shape}")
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
            self._load(self._obs, row)
            answer = self._call(handle, None if proposals is None else proposals[index if proposals.shape[0] > 1 else 0])
            actions[index] = self._action
            diagnostics.append(self._diagnostic(handle, answer))
        self.diagnostics = diagnostics
        return (actions[0] if obs.ndim == 1 else actions), state

    def _proposals(
        self, obs: NDArray[np.float64], state: Any, episode_start: ArrayLike | None, deterministic: bool
    ) -> tuple[NDArray[np.float64], Any]:
        """The proposer's actions, as :class:`~controllers.mpc.SafetyFilter` asks for them: not on an observation it cannot trust.

        The C filter then answers every row itself; an episode start the proposer missed is passed at its next call.
        """
        n = obs.shape[0] if obs.ndim == 2 else 1
        if not all(self._trusted(row) for row in obs.reshape(n, -1)):
            if episode_start is not None:
                flags = np.broadcast_to(np.asarray(episode_start, dtype=bool).reshape(-1), (n,))
                self._missed_starts = flags | (self._missed_starts if self._missed_starts is not None else False)
            return np.full((n, self.n_u), np.nan), state
        starts: Any = episode_start
        if self._missed_starts is not None and self._missed_starts.size == n:
            given = np.zeros(n, dtype=bool) if episode_start is None else np.asarray(episode_start, dtype=bool).reshape(-1)
            starts = given | self._missed_starts
        self._missed_starts = None
        proposed, state = self.proposer.predict(obs, state=state, episode_start=starts, deterministic=deterministic)
        try:
            values = np.full(self.n_u, np.nan) if proposed is None else np.asarray(proposed, dtype=np.float64)
        except (TypeError, ValueError):
            values = np.full(self.n_u, np.nan)  # not numbers: the C filter's stand-in answers
        return values.reshape(-1, self.n_u), state

    def _load(self, buffer: NDArray[Any], values: NDArray[np.float64]) -> None:
        """Copy into a C buffer; in single precision a value past float's range becomes inf (for the C step to refuse), silently."""
        if self.single:
            with np.errstate(over="ignore"):
                buffer[:] = values
        else:
            buffer[:] = values

    def _trusted(self, row: NDArray[np.float64]) -> bool:
        """Whether the C step acts on this observation (``pam_trusted``, in the library's precision)."""
        if row.shape[0] != self.n_obs:
            return True  # the wrong size: predict refuses it, naming the shape
        self._load(self._obs, row)
        return bool(self._lib.pam_trusted(self._obs_pointer))

    def _call(self, handle: Any, proposal: NDArray[np.float64] | None) -> int:
        """One C step on the observation buffer: ``pam_step``, or ``pam_filter`` of a proposal."""
        if proposal is None:
            return int(self._lib.pam_step(handle, self._obs_pointer, self._action_pointer))
        self._load(self._proposal, proposal)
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
            # Against a proposal that was not finite there is no change to measure (the C step's stand-in stays in C).
            info["change"] = change if info["intervened"] and np.isfinite(change) else 0.0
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
    policy : LQRPolicy, MPCPolicy or SafetyFilter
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
            b"".join((folder / name).read_bytes() for name in ("pam_config.h", "pam_data.h", "pam_controller.c"))
        ).hexdigest()
        library = _LIBRARIES.get(digest)
        if library is None or not library.is_file():
            build = Path(tempfile.gettempdir()) / f"pam-controllers-{os.getpid()}"
            build.mkdir(exist_ok=True)
            library = _LIBRARIES[digest] = compile_controller(folder, build / f"{digest[:16]}.so")
        return CPolicy(folder, library=library, proposer=policy.policy if isinstance(policy, SafetyFilter) else None)
