"""MPC predict time: our OSQP and DAQP paths beside cvxpy (DPP) + OSQP, a naive rebuilt OSQP, and the closed-form floor.

    python -m bench.mpc_solve [--episodes 3] [--rounds 3] [--horizons 10,20,50,100,200,500]

Part 1 runs closed-loop episodes per variant on DCMotor-v0 (steps
reference: the 96 A current bound binds at each step) and PAM-v0 (a 20 V/s
input-rate bound binds at each step), p = 10, m = 3, seeds 0 .. episodes - 1
for all, in ``rounds`` interleaved rounds (every variant once per round, the
order rotated, so all see the same machine load), and prints the median and
p99 of ``predict`` wall time over all their steps. Part 2 times OSQP with
p = m over the horizons for the condensed and sparse formulations, and DAQP
(condensed) beside them, with the largest first-move difference between the solvers.
Needs the dev extras (cvxpy). Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import osqp
from scipy import sparse

import pam_envs  # noqa: F401  (registers the ids)
from controllers import LinearPolicy, MPCPolicy, SolveInfo
from controllers.mpc.solvers import OSQP_SETTINGS

# The condensed QPs' OSQP settings before polishing: ADMM to 1e-6 with OSQP's own rho (adaptive).
ADMM_AT_1E6 = {"eps_abs": 1e-6, "eps_rel": 1e-6, "rho": 0.1, "adaptive_rho": True, "polishing": False, "check_termination": 25}
NO_INFO: SolveInfo = {"solve_time": 0.0, "status": "", "iterations": 0, "fallback": None}
SCENARIOS = {
    "DCMotor-v0": dict(reference="steps", duration=1.0),
    "PAM-v0": dict(reference="steps", limits={"voltage_rate": 20.0}, duration=5.0),
}


class NaiveOSQP(LinearPolicy):
    """The same QP, but a fresh OSQP set up (and factorized) at every step."""

    def __init__(self, mpc: MPCPolicy) -> None:
        super().__init__(mpc.plant, mpc.limits, mpc.observation_layout)
        self.qp, self.settings = mpc.nominal.observation_qp, {**OSQP_SETTINGS, **mpc.settings.solver_settings}

    def act(self, index: int, observation: np.ndarray) -> tuple[np.ndarray, SolveInfo]:
        q, low, high = self.qp.vectors(observation)
        solver = osqp.OSQP()
        solver.setup(sparse.triu(self.qp.hessian, format="csc"), q, self.qp.constraint_matrix, low, high, **self.settings)
        result = solver.solve(raise_error=False)
        return self.to_action(self.plant.u_op + result.x[: self.plant.n_inputs] * self.u_half), NO_INFO


class ClosedForm(LinearPolicy):
    """The floor: the unconstrained minimizer ``-H^{-1} q``, one matrix-vector product."""

    def __init__(self, mpc: MPCPolicy) -> None:
        super().__init__(mpc.plant, mpc.limits, mpc.observation_layout)
        qp = mpc.nominal.observation_qp
        n = self.plant.n_inputs
        solve = -np.linalg.solve(qp.hessian.toarray(), np.hstack([qp.linear_map, qp.linear0[:, None]]))[:n]
        self._gain, self._offset = solve[:, :-1], solve[:, -1] + mpc.nominal.action_op

    def act(self, index: int, observation: np.ndarray) -> tuple[np.ndarray, SolveInfo]:
        return self._offset + self._gain @ observation, NO_INFO


def psd_root(matrix: np.ndarray) -> np.ndarray:
    """Symmetric square root of a positive semidefinite matrix."""
    values, vectors = np.linalg.eigh(matrix)
    return vectors @ np.diag(np.sqrt(np.clip(values, 0.0, None))) @ vectors.T


class CvxpyDPP(LinearPolicy):
    """docs/design.md's MPC written in cvxpy with parameters (compiled once, DPP), solved by OSQP with warm start."""

    def __init__(self, mpc: MPCPolicy) -> None:
        import cvxpy as cp

        super().__init__(mpc.plant, mpc.limits, mpc.observation_layout)
        plant, limits = self.plant, self.limits
        nx, nu, p, m = plant.n_states, plant.n_inputs, mpc.horizon, mpc.control_horizon
        state_gain, input_gain = plant.steady_state_gains()
        self.x0, self.u_prev, self.r = cp.Parameter(nx), cp.Parameter(nu), cp.Parameter(plant.n_outputs)
        # Inputs normalized by half their range, as MPCPolicy does: OSQP needs that scaling to converge.
        self.u_normalized = cp.Variable((p, nu))
        self.u = self.u_normalized @ np.diag(self.u_half)
        x = cp.Variable((p + 1, nx))
        xs, us = state_gain @ self.r, input_gain @ self.r
        # sum_squares of a square root keeps the problem DPP (quad_form of a parametric argument is not).
        root_q, root_r = (psd_root(w) for w in (mpc.q, mpc.r))
        constraints = [x[0] == self.x0]
        cost = 0
        for i in range(p):
            constraints.append(x[i + 1] == plant.ad @ x[i] + plant.bd @ self.u[i])
            if i >= m:
                constraints.append(self.u[i] == self.u[m - 1])
            cost += cp.sum_squares(root_q @ (x[i + 1] - xs))
        bounded = np.flatnonzero(np.isfinite(limits.state_lower) | np.isfinite(limits.state_upper))
        step = limits.input_rate * plant.dt
        for j in range(m):
            previous = self.u_prev if j == 0 else self.u[j - 1]
            cost += cp.sum_squares(root_r @ (self.u[j] - us))
            constraints += [self.u[j] >= limits.input_lower - plant.u_op, self.u[j] <= limits.input_upper - plant.u_op]
            if np.isfinite(step).all():
                constraints.append(cp.abs(self.u[j] - previous) <= step)
        for i in range(1, p + 1):
            constraints += [
                x[i][bounded] <= (limits.state_upper - plant.x_op)[bounded],
                x[i][bounded] >= (limits.state_lower - plant.x_op)[bounded],
            ]
        self.problem = cp.Problem(cp.Minimize(cost), constraints)
        if not self.problem.is_dpp():
            raise RuntimeError("the cvxpy peer must be DPP, or it recompiles at every solve")

    def act(self, index: int, observation: np.ndarray) -> tuple[np.ndarray, SolveInfo]:
        x, u_prev, reference = self.split(observation)
        self.x0.value = x - self.plant.x_op
        self.u_prev.value = u_prev - self.plant.u_op
        self.r.value = reference[0] - self.plant.y_op
        self.problem.solve(solver="OSQP", warm_start=True, eps_abs=1e-6, eps_rel=1e-6, polishing=False, max_iter=10000)
        return self.to_action(self.plant.u_op + self.u_normalized.value[0] * self.u_half), NO_INFO


def episode_times(env_id: str, policy: LinearPolicy, seed: int = 0) -> tuple[np.ndarray, float]:
    """Predict wall times [s] over one closed-loop episode, and the fraction of steps with a bound active."""
    env = gym.make(env_id, **SCENARIOS[env_id])
    limits = env.unwrapped.limits
    u_span = limits.input_upper - limits.input_lower
    x_span = np.where(np.isfinite(limits.state_upper - limits.state_lower), limits.state_upper - limits.state_lower, 1.0)
    obs, _ = env.reset(seed=seed)
    policy.reset()
    u_prev = obs[env.unwrapped.observation_layout["u_prev"]].astype(float)
    times, active, done = [], 0, False
    while not done:
        start = time.perf_counter()
        action, _ = policy.predict(obs)
        times.append(time.perf_counter() - start)
        obs, _, terminated, truncated, info = env.step(action)
        u, x = info["input"], info["state"]
        at_input = np.any(np.minimum(u - limits.input_lower, limits.input_upper - u) <= 1e-4 * u_span)
        at_state = np.any(np.minimum(x - limits.state_lower, limits.state_upper - x) <= 1e-4 * x_span)
        at_rate = np.any(np.abs(u - u_prev) >= (1 - 1e-4) * limits.input_rate * env.unwrapped.dt)
        active += bool(at_input or at_state or at_rate)
        u_prev = u
        done = terminated or truncated
    return np.array(times), active / len(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--horizons", default="10,20,50,100,200,500", help="p = m values for part 2 ('' skips it)")
    parser.add_argument("--episodes", type=int, default=3, help="closed-loop episodes (seeds) per variant and round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of part 1")
    args = parser.parse_args()
    if args.episodes < 1 or args.rounds < 1:
        parser.error(f"--episodes and --rounds must be at least 1, got {args.episodes} and {args.rounds}")

    print("Part 1: predict time, p = 10, m = 3, constraints active (median and p99 over one episode, us)")
    for env_id in SCENARIOS:
        env = gym.make(env_id, **SCENARIOS[env_id])
        osqp_mpc = MPCPolicy.from_env(env, horizon=10, control_horizon=3, solver="osqp")
        variants: list[tuple[str, Callable[[], LinearPolicy]]] = [
            ("MPCPolicy osqp (condensed)", lambda e=env: MPCPolicy.from_env(e, horizon=10, control_horizon=3, solver="osqp")),
            (
                "MPCPolicy osqp, ADMM at 1e-6",
                lambda e=env: MPCPolicy.from_env(e, horizon=10, control_horizon=3, solver="osqp", solver_settings=ADMM_AT_1E6),
            ),
            ("MPCPolicy daqp (condensed)", lambda e=env: MPCPolicy.from_env(e, horizon=10, control_horizon=3, solver="daqp")),
            ("cvxpy DPP + OSQP, warm start", lambda m=osqp_mpc: CvxpyDPP(m)),
            ("naive OSQP rebuilt every step", lambda m=osqp_mpc: NaiveOSQP(m)),
            ("unconstrained closed form (floor)", lambda m=osqp_mpc: ClosedForm(m)),
        ]
        print(f"{env_id}: {SCENARIOS[env_id]}")
        print(f"  {'variant':34s} {'median':>10s} {'p99':>10s} {'vs cvxpy':>9s}")
        samples: dict[str, list[np.ndarray]] = {name: [] for name, _ in variants}
        active: dict[str, list[float]] = {name: [] for name, _ in variants}
        for round_ in range(args.rounds):
            for name, build in variants[round_ % len(variants) :] + variants[: round_ % len(variants)]:
                policy = build()
                for seed in range(args.episodes):
                    times, fraction = episode_times(env_id, policy, seed)
                    samples[name].append(times)
                    active[name].append(fraction)
        results = {name: (np.concatenate(samples[name]), float(np.mean(active[name]))) for name, _ in variants}
        cvxpy_median = float(np.median(results["cvxpy DPP + OSQP, warm start"][0]))
        for name, (times, _) in results.items():
            median = float(np.median(times))
            print(f"  {name:34s} {median * 1e6:10.1f} {np.percentile(times, 99) * 1e6:10.1f} {cvxpy_median / median:8.1f}x")
        print(f"  a bound was active on {results['MPCPolicy osqp (condensed)'][1]:.0%} of the MPC's steps")

    print("\nPart 2: predict time with p = m, DCMotor-v0 (median over one episode, us)")
    print(f"  {'p = m':>6s} {'OSQP condensed':>15s} {'OSQP sparse':>12s} {'DAQP condensed':>15s} {'max |du| DAQP-OSQP':>19s}")
    for horizon in (int(h) for h in args.horizons.split(",") if h):
        env = gym.make("DCMotor-v0", **SCENARIOS["DCMotor-v0"])
        row = []
        for formulation, solver in (("condensed", "osqp"), ("sparse", "osqp"), ("condensed", "daqp")):
            mpc = MPCPolicy.from_env(env, horizon=horizon, control_horizon=horizon, formulation=formulation, solver=solver)
            row.append(float(np.median(episode_times("DCMotor-v0", mpc)[0])))
        gap = first_move_gap(env, horizon)
        print(f"  {horizon:6d} {row[0] * 1e6:15.1f} {row[1] * 1e6:12.1f} {row[2] * 1e6:15.1f} {gap:17.2e} V")


def first_move_gap(env: gym.Env, horizon: int) -> float:
    """Largest first-move difference [V] between DAQP and OSQP (condensed) on one closed loop driven by DAQP."""
    daqp = MPCPolicy.from_env(env, horizon=horizon, control_horizon=horizon, solver="daqp")
    osqp_mpc = MPCPolicy.from_env(env, horizon=horizon, control_horizon=horizon, solver="osqp")
    half = float(daqp.u_half[0])
    obs, _ = env.reset(seed=0)
    gap, done = 0.0, False
    while not done:
        a, _ = daqp.predict(obs)
        b, _ = osqp_mpc.predict(obs)
        if osqp_mpc.diagnostics[0]["fallback"] is None:
            gap = max(gap, float(abs(a[0] - b[0])) * half)
        obs, _, terminated, truncated, _ = env.step(a)
        done = terminated or truncated
    return gap


if __name__ == "__main__":
    main()
