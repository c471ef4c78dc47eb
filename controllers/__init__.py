"""Controllers with Stable-Baselines3's ``predict()``: LQR, MPC (OSQP or DAQP), PID."""

from controllers.lqr import LQRPolicy, dlqr
from controllers.mpc import MPCPolicy, MPCSolveError
from controllers.pid import PIDPolicy, simc_gains

__all__ = ["LQRPolicy", "MPCPolicy", "MPCSolveError", "PIDPolicy", "dlqr", "simc_gains"]
