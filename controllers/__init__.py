"""Controllers with Stable-Baselines3's ``predict()``: LQR, MPC (OSQP or DAQP), PID."""

from controllers.lqr import LQRPolicy, dlqr
from controllers.mpc import MPCPolicy, MPCSolveError

__all__ = ["LQRPolicy", "MPCPolicy", "MPCSolveError", "dlqr"]
