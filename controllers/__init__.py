"""Controllers with Stable-Baselines3's ``predict()``: LQR, the MPC family (OSQP or DAQP), PID, and trained SB3 agents.

:func:`make_policy` (``controllers.registry``) builds any of them from a
spec string (``"mpc"``, ``"lqr-of"``, ``"sb3:PATH"``, ``"filtered:pid"``, ...): the policy
factory the evaluator takes.
"""

from controllers._base import LinearPolicy, SolveInfo
from controllers.estimation import DisturbanceEstimator
from controllers.identification import KoopmanModel
from controllers.lqr import LQRPolicy, dlqr
from controllers.mpc import AdaptiveMPCPolicy, KoopmanMPCPolicy, MPCPolicy, MPCSettings, MPCSolveError, ScheduledMPCPolicy
from controllers.pid import PIDPolicy, simc_gains
from controllers.registry import CONTROLLERS, display_name, make_policy
from controllers.safety import AdaptiveSafetyFilter, FilterSettings, NonlinearSafetyFilter, SafetyFilter
from controllers.sb3 import SB3Policy

__all__ = [
    "CONTROLLERS",
    "AdaptiveMPCPolicy",
    "AdaptiveSafetyFilter",
    "DisturbanceEstimator",
    "FilterSettings",
    "KoopmanMPCPolicy",
    "KoopmanModel",
    "LQRPolicy",
    "LinearPolicy",
    "MPCPolicy",
    "MPCSettings",
    "MPCSolveError",
    "NonlinearSafetyFilter",
    "PIDPolicy",
    "SB3Policy",
    "SafetyFilter",
    "ScheduledMPCPolicy",
    "SolveInfo",
    "display_name",
    "dlqr",
    "make_policy",
    "simc_gains",
]
