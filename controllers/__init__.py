"""Controllers with Stable-Baselines3's ``predict()``: LQR, MPC (OSQP or DAQP), PID, and trained SB3 agents."""

from controllers.lqr import LQRPolicy, dlqr
from controllers.mpc import MPCPolicy, MPCSolveError
from controllers.pid import PIDPolicy, simc_gains
from controllers.sb3 import SB3Policy

__all__ = ["LQRPolicy", "MPCPolicy", "MPCSolveError", "PIDPolicy", "SB3Policy", "dlqr", "simc_gains"]
