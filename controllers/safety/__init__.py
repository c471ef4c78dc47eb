"""The predictive safety filter for any policy (model predictive safety certification, Wabersich and Zeilinger).

``settings`` (:class:`FilterSettings`), ``terminal`` (the held-input terminal
set), ``qp`` (the filter's QP, :func:`build_filter_qp`), ``filter``
(:class:`SafetyFilter`), ``adaptive`` (:class:`AdaptiveSafetyFilter`, on the
local linearization) and ``nonlinear`` (:class:`NonlinearSafetyFilter`, on a
nonlinear model). Training an agent with the filter in the loop is
:class:`training.wrappers.FilteredActions`.
"""

from controllers.safety.adaptive import AdaptiveSafetyFilter
from controllers.safety.filter import SafetyFilter
from controllers.safety.nonlinear import NonlinearSafetyFilter, simulator_step
from controllers.safety.qp import build_filter_qp, env_disturbance_step, tightened
from controllers.safety.settings import FilterSettings
from controllers.safety.terminal import held_input_rows, held_input_set

__all__ = [
    "AdaptiveSafetyFilter",
    "FilterSettings",
    "NonlinearSafetyFilter",
    "SafetyFilter",
    "build_filter_qp",
    "env_disturbance_step",
    "held_input_rows",
    "held_input_set",
    "simulator_step",
    "tightened",
]
