"""The MPC family: linear MPC and its variants on one QP machinery.

``qp`` (the parametric QP, :func:`~controllers.mpc.qp.build_qp`), ``solvers``
(OSQP and DAQP adapters), ``settings`` (:class:`MPCSettings`), ``linear``
(:class:`MPCPolicy`), ``adaptive``, ``scheduled`` and ``koopman``. The
predictive safety filter, on the same QP machinery, is :mod:`controllers.safety`.
"""

from controllers.mpc.adaptive import AdaptiveMPCPolicy
from controllers.mpc.koopman import KoopmanMPCPolicy
from controllers.mpc.linear import MPCDesign, MPCPolicy, MPCSolveError
from controllers.mpc.scheduled import ScheduledMPCPolicy
from controllers.mpc.settings import MPCSettings

__all__ = [
    "AdaptiveMPCPolicy",
    "KoopmanMPCPolicy",
    "MPCDesign",
    "MPCPolicy",
    "MPCSettings",
    "MPCSolveError",
    "ScheduledMPCPolicy",
]
