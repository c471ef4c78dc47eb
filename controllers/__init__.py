"""Controllers with Stable-Baselines3's ``predict()``: LQR, MPC, PID (built in later issues)."""

__all__: list[str] = []
