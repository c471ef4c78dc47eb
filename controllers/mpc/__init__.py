"""The MPC family: linear MPC and its variants on one QP machinery.

``qp`` (the parametric QP, :func:`~controllers.mpc.qp.build_qp`), ``solvers``
(OSQP and DAQP adapters), ``settings`` (:class:`MPCSettings`), ``linear``
(:class:`MPCPolicy`), ``adaptive``, ``scheduled``, ``koopman`` and ``safety``
(:class:`SafetyFilter`, the predictive safety filter for any policy, and
:class:`NonlinearSafetyFilter` for a nonlinear model).
"""

from controllers.mpc.adaptive import AdaptiveMPCPolicy
from controllers.mpc.koopman import KoopmanMPCPolicy
from controllers.mpc.linear import MPCDesign, MPCPolicy, MPCSolveError
from controllers.mpc.safety import FilterSettings, NonlinearSafetyFilter, SafetyFilter
from controllers.mpc.scheduled import ScheduledMPCPolicy
from controllers.mpc.settings import MPCSettings

__all__ = [
    "AdaptiveMPCPolicy",
    "FilterSettings",
    "KoopmanMPCPolicy",
    "MPCDesign",
    "MPCPolicy",
    "MPCSettings",
    "MPCSolveError",
    "NonlinearSafetyFilter",
    "SafetyFilter",
    "ScheduledMPCPolicy",
]
