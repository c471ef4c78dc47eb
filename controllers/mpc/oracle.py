"""The full-information optimum of an episode: the bound every controller's episode cost is measured against.

The oracle knows the true plant, the whole reference and the episode's disturbances (an episode is a function of
its seed) and minimizes the episode cost ``J = -sum(reward)`` of the env's own reward over all steps at once:

    J = sum_k  sum_i ((y_{k+1,i} - r_{k+1,i}) / s_i)^2                    tracking, on the reward's normalization
             + rate_weight * sum_j ((u_{k,j} - u_{k-1,j}) / span_j)^2     input moves
             + violation_weight * (sum_c v_{k+1,c} / scale_c + sum_j t_{k,j} / bound_j)

with ``v`` each bounded state's excess over its bounds and ``t`` each rate bound's excess, both written as the
exact L1 penalties they are (slack variables above the excess and above zero), and the inputs inside the action
space's range, as the env clips them. On a linear env (``LinearSimulator``) this is one convex QP over the episode,
solved by Clarabel on its sparse form (:func:`solve_qp`); its inputs replayed through a fresh env of the same seed give the reported J
(:func:`episode_optimum`). Being a global optimum, no controller's J on that episode can be below it.
"""

from __future__ import annotations

import copy as copy_module
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from controllers._base import has_muscle_model
from controllers.mpc.adaptive import AdaptiveMPCPolicy
from controllers.mpc.linear import MPCPolicy
from controllers.mpc.scheduled import ScheduledMPCPolicy
from controllers.mpc.settings import reward_matched
from pam_envs.simulation import LinearSimulator
from pam_envs.tracking import TrackingEnv

__all__ = [
    "WARM_STARTS",
    "EpisodeQP",
    "OraclePolicy",
    "OracleResult",
    "episode_nlp",
    "episode_optimum",
    "episode_qp",
    "normalized_actions",
    "replay",
    "solve_qp",
    "warm_start",
]


@dataclass(frozen=True)
class EpisodeQP:
    """The episode's cost as a QP ``min 1/2 z'Pz + q'z + constant  s.t.  l <= Az <= u`` over ``z = [u, x, v, t]``.

    Attributes
    ----------
    p, a : scipy.sparse.csc_matrix
    q, lower, upper : ndarray
    constant : float
        The cost's part that no variable moves (the references' squares, the first move's fixed part).
    steps, nu, nx : int
        The episode's steps, inputs and states; the inputs ``u`` are ``z[: steps * nu]`` (step-major).
    """

    p: sp.csc_matrix
    q: NDArray[np.float64]
    a: sp.csc_matrix
    lower: NDArray[np.float64]
    upper: NDArray[np.float64]
    constant: float
    steps: int
    nu: int
    nx: int

    def cost(self, z: NDArray[np.float64]) -> float:
        """The episode cost J of a point ``z`` (at a feasible one, with its slacks at their smallest).

        Parameters
        ----------
        z : ndarray

        Returns
        -------
        float
        """
        return float(0.5 * z @ (self.p @ z) + self.q @ z + self.constant)

    def inputs(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        """The absolute inputs of ``z``.

        Parameters
        ----------
        z : ndarray

        Returns
        -------
        ndarray, shape (steps, nu)
        """
        return z[: self.steps * self.nu].reshape(self.steps, self.nu)


@dataclass(frozen=True)
class OracleResult:
    """An episode's optimum.

    Attributes
    ----------
    inputs : ndarray, shape (steps, nu)
        The optimal absolute inputs.
    cost : float
        J of those inputs replayed through the env (``-sum(reward)``).
    qp_cost : float
        The QP's own optimal value (equal to ``cost`` up to the solver's accuracy).
    status : str
        The solver's status.
    """

    inputs: NDArray[np.float64]
    cost: float
    qp_cost: float
    status: str


def _sparse(entries: list[tuple[int, int, float]], shape: tuple[int, int]) -> sp.csc_matrix:
    rows, cols, vals = zip(*entries) if entries else ((), (), ())
    return sp.csc_matrix((vals, (rows, cols)), shape=shape)


def episode_qp(env: gym.Env[Any, Any], seed: int | None = None) -> EpisodeQP:
    """The QP of an episode of a linear env: the one ``seed`` resets, or the one just reset (``seed=None``).

    Parameters
    ----------
    env : gymnasium.Env
        A pam_envs env with a linear plant (``DCMotor-v0``, ``PAM-v0``), at the start of an episode.
    seed : int, optional
        Reset ``env`` with it first.

    Returns
    -------
    EpisodeQP

    Raises
    ------
    TypeError
        For an env whose simulator is not linear (the nonlinear muscle needs a nonlinear program).
    """
    base = cast(TrackingEnv, env.unwrapped)
    if seed is not None:
        env.reset(seed=seed)
    data = base.episode_data()
    simulator = data.simulator
    if not isinstance(simulator, LinearSimulator):
        raise TypeError(
            f"the episode QP needs a linear plant; {base.spec.id if base.spec else base} simulates {type(simulator).__name__}"
        )
    cost = base.step_cost
    plant = simulator.plant
    nx, nu, ny, nw = plant.n_states, plant.n_inputs, plant.n_outputs, plant.n_disturbances
    steps = base.episode_steps
    transition = simulator.transition  # [x+; y+] = T [x, u, w, 1]
    ad, bd, ed, x_off = (
        transition[:nx, :nx],
        transition[:nx, nx : nx + nu],
        transition[:nx, nx + nu : nx + nu + nw],
        transition[:nx, -1],
    )
    c = plant.c
    d = plant.d
    y_off = plant.y_op - c @ plant.x_op - d @ plant.u_op
    states = [(i, low, high, scale) for _, i, low, high, scale in cost.state_checks]
    rates = [(j, bound) for _, j, bound in cost.rate_checks]
    nv, nt = len(states), len(rates)
    n_u, n_x, n_v, n_t = steps * nu, steps * nx, steps * nv, steps * nt
    n = n_u + n_x + n_v + n_t
    iu = lambda k, j: k * nu + j  # noqa: E731
    ix = lambda k, i: n_u + k * nx + i  # noqa: E731  (x_{k+1})
    iv = lambda k, c_: n_u + n_x + k * nv + c_  # noqa: E731
    it = lambda k, j: n_u + n_x + n_v + k * nt + j  # noqa: E731
    reference = data.reference[1 : steps + 1]  # r_{k+1}
    disturbance = data.disturbance[:steps]
    scale_y = np.asarray(cost.reference_scale, dtype=np.float64)
    span = np.asarray(cost.input_span, dtype=np.float64)
    u_prev = np.asarray(data.u_prev, dtype=np.float64)

    # Tracking: sum_i ((C x_{k+1} + D u_k + y_off - r_{k+1}) / s_i)^2 = ||G z_k - h_k||^2 with a row per output.
    g_entries: list[tuple[int, int, float]] = []
    h = []
    for k in range(steps):
        for i in range(ny):
            row = k * ny + i
            g_entries += [(row, ix(k, m), c[i, m] / scale_y[i]) for m in range(nx) if c[i, m] != 0.0]
            g_entries += [(row, iu(k, j), d[i, j] / scale_y[i]) for j in range(nu) if d[i, j] != 0.0]
            h.append((reference[k, i] - y_off[i]) / scale_y[i])
    g = _sparse(g_entries, (steps * ny, n))
    h_vec = np.asarray(h)
    # Moves: rate_weight * sum ((u_k - u_{k-1}) / span)^2 = rate_weight * ||M z - m||^2.
    m_entries: list[tuple[int, int, float]] = []
    m_off = []
    for k in range(steps):
        for j in range(nu):
            row = k * nu + j
            m_entries.append((row, iu(k, j), 1.0 / span[j]))
            if k > 0:
                m_entries.append((row, iu(k - 1, j), -1.0 / span[j]))
            m_off.append(0.0 if k > 0 else u_prev[j] / span[j])
    moves = _sparse(m_entries, (steps * nu, n))
    m_vec = np.asarray(m_off)
    rho, lam = float(cost.rate_weight), float(cost.violation_weight)
    p = 2.0 * (g.T @ g + rho * (moves.T @ moves))
    q = -2.0 * (g.T @ h_vec + rho * (moves.T @ m_vec))
    for k in range(steps):
        for c_, (_, _, _, scale) in enumerate(states):
            q[iv(k, c_)] += lam / scale
        for j_, (_, bound) in enumerate(rates):
            q[it(k, j_)] += lam / bound
    constant = float(h_vec @ h_vec + rho * (m_vec @ m_vec))

    # Constraints: the dynamics, the input box, the slacks above the excesses and above zero.
    a_entries: list[tuple[int, int, float]] = []
    lower: list[float] = []
    upper: list[float] = []

    def add(entries: list[tuple[int, float]], low: float, high: float) -> None:
        a_entries.extend((len(lower), col, val) for col, val in entries)
        lower.append(low)
        upper.append(high)

    x0 = np.asarray(data.state, dtype=np.float64)
    for k in range(steps):
        w = disturbance[k]
        for i in range(nx):  # x_{k+1} - Ad x_k - Bd u_k = Ed w_k + x_off
            entries = [(ix(k, i), 1.0)] + [(iu(k, j), -bd[i, j]) for j in range(nu) if bd[i, j] != 0.0]
            rhs = float(ed[i] @ w + x_off[i]) if nw else float(x_off[i])
            if k == 0:
                rhs += float(ad[i] @ x0)
            else:
                entries += [(ix(k - 1, m), -ad[i, m]) for m in range(nx) if ad[i, m] != 0.0]
            add(entries, rhs, rhs)
    u_low = np.asarray(base.limits.input_lower, dtype=np.float64)
    u_high = np.asarray(base.limits.input_upper, dtype=np.float64)
    for k in range(steps):
        for j in range(nu):
            add([(iu(k, j), 1.0)], u_low[j], u_high[j])
    for k in range(steps):
        for c_, (i, low, high, _) in enumerate(states):
            add([(iv(k, c_), 1.0)], 0.0, np.inf)
            if np.isfinite(high):
                add([(iv(k, c_), 1.0), (ix(k, i), -1.0)], -high, np.inf)  # v >= x - high
            if np.isfinite(low):
                add([(iv(k, c_), 1.0), (ix(k, i), 1.0)], low, np.inf)  # v >= low - x
        for j_, (j, bound) in enumerate(rates):
            add([(it(k, j_), 1.0)], 0.0, np.inf)
            dt = base.dt
            for sign in (1.0, -1.0):  # t >= +-(u_k - u_{k-1}) / dt - bound
                entries = [(it(k, j_), 1.0), (iu(k, j), -sign / dt)]
                offset = bound
                if k > 0:
                    entries.append((iu(k - 1, j), sign / dt))
                else:
                    offset -= sign * u_prev[j] / dt
                add(entries, -offset, np.inf)
    a = _sparse(a_entries, (len(lower), n))
    return EpisodeQP(sp.csc_matrix(p), np.asarray(q).ravel(), a, np.asarray(lower), np.asarray(upper), constant, steps, nu, nx)


def normalized_actions(env: gym.Env[Any, Any], inputs: NDArray[np.float64]) -> NDArray[np.float64]:
    """Absolute inputs as the env's actions in [-1, 1] (clipped: a solver's last digits may sit just outside).

    Parameters
    ----------
    env : gymnasium.Env
    inputs : ndarray, shape (steps, nu)

    Returns
    -------
    ndarray, shape (steps, nu)
    """
    limits = cast(TrackingEnv, env.unwrapped).limits
    low = np.asarray(limits.input_lower, dtype=np.float64)
    half = 0.5 * (np.asarray(limits.input_upper, dtype=np.float64) - low)
    return np.clip((inputs - low) / half - 1.0, -1.0, 1.0)


def replay(make_env: Callable[[], gym.Env[Any, Any]], seed: int, inputs: NDArray[np.float64]) -> float:
    """J = -sum(reward) of absolute ``inputs`` played open loop through a fresh env of the same seed.

    Parameters
    ----------
    make_env : callable
        Makes the env (the same each call).
    seed : int
    inputs : ndarray, shape (steps, nu)

    Returns
    -------
    float
    """
    env = make_env()
    env.reset(seed=seed)
    total = _played(env, inputs)
    env.close()
    return total


def _played(env: gym.Env[Any, Any], inputs: NDArray[np.float64]) -> float:
    """J = -sum(reward) of absolute ``inputs`` played open loop through ``env`` from where its episode stands."""
    total = 0.0
    for action in normalized_actions(env, inputs):
        _, reward, terminated, truncated, _ = env.step(action)
        total -= float(reward)
        if terminated or truncated:
            break
    return total


def solve_qp(qp: EpisodeQP) -> tuple[NDArray[np.float64], str]:
    """Solve an episode QP with Clarabel (an interior-point solver, the ``oracle`` extra).

    OSQP's ADMM, which the MPC uses, reaches these whole-episode QPs only to about 1e-5 relative in the cost and
    needs minutes on a motor episode; Clarabel solves one in a fraction of a second to the solver's accuracy
    (``tests/test_oracle.py`` checks it against OSQP on a rescaled problem and against cvxpy's own formulation).

    Parameters
    ----------
    qp : EpisodeQP

    Returns
    -------
    z : ndarray
    status : str

    Raises
    ------
    ModuleNotFoundError
        Without Clarabel, naming the extra.
    RuntimeError
        If Clarabel does not solve the QP.
    """
    try:
        import clarabel  # type: ignore[import-untyped]
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError('the oracle solves with Clarabel: pip install "pam-envs[oracle]"', name=err.name) from err
    equal = qp.lower == qp.upper
    below = np.isfinite(qp.lower) & ~equal
    above = np.isfinite(qp.upper) & ~equal
    # Clarabel's form A z + s = b, s in cones: the equalities (s = 0), then -A z <= -l and A z <= u (s >= 0).
    a = sp.vstack([qp.a[equal], -qp.a[below], qp.a[above]]).tocsc()
    b = np.concatenate([qp.lower[equal], -qp.lower[below], qp.upper[above]])
    cones = [clarabel.ZeroConeT(int(equal.sum())), clarabel.NonnegativeConeT(int(below.sum() + above.sum()))]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    # An episode's J can be 1e-4 (a motor tracking EMG): the gap's absolute tolerance must sit far below it.
    settings.tol_gap_abs, settings.tol_gap_rel, settings.tol_feas = 1e-13, 1e-10, 1e-10
    solution = clarabel.DefaultSolver(sp.triu(qp.p).tocsc(), qp.q, a, b, cones, settings).solve()
    status = str(solution.status)
    z = np.asarray(solution.x, dtype=np.float64)
    if status != "Solved" or not np.all(np.isfinite(z)):
        raise RuntimeError(f"the episode QP was not solved: Clarabel's status {status}")
    return z, status


def episode_optimum(make_env: Callable[[], gym.Env[Any, Any]], seed: int) -> OracleResult:
    """The full-information optimum of one episode of a linear env, its inputs replayed to the env's own J.

    Parameters
    ----------
    make_env : callable
        Makes the env (``lambda: gym.make("PAM-v0", reference="emg")``); called twice.
    seed : int
        The episode's seed.

    Returns
    -------
    OracleResult

    Raises
    ------
    RuntimeError
        If the QP is not solved.
    """
    qp = episode_qp(make_env(), seed)
    z, status = solve_qp(qp)
    inputs = qp.inputs(z)
    return OracleResult(inputs, replay(make_env, seed, inputs), qp.cost(z), status)


def episode_nlp(
    env: gym.Env[Any, Any], warm: NDArray[np.float64], *, max_iter: int = 60
) -> tuple[NDArray[np.float64], float, str]:
    """The episode's cost on a nonlinear plant as a nonlinear program, solved by IPOPT from a warm start.

    The same terms as :func:`episode_qp` writes (tracking, moves, the violations as exact L1 penalties through
    slacks, the inputs in the valves' range), over multiple shooting on the env's own RK4 step (the simulator's
    ``symbolic_step``: the nonlinear muscle's, :func:`pam_envs.muscle.symbolic_step`, or the elbow's,
    :meth:`pam_envs.exo.ExoSimulator.symbolic_step`), with the simulator's further checks
    (``symbolic_checks``: the elbow's interaction torque). The program is not convex and the end stops and the slack
    muscle make it non-smooth: IPOPT finds a local optimum at best. ``max_iter`` caps its iterations (on EMG
    episodes the cost stops falling after about 60); the best of its last iterate and the warm start is returned.

    Parameters
    ----------
    env : gymnasium.Env
        ``PAMNonlinear-v0`` or ``PAMExo-v0`` at the start of an episode (just reset).
    warm : ndarray, shape (steps,) or (steps, nu)
        Absolute inputs [V] to start from (a controller's episode).
    max_iter : int
        IPOPT's iteration cap.

    Returns
    -------
    inputs : ndarray, shape (steps, nu)
    cost : float
        Their J: played on a copy of ``env`` (the model is the env's own step, so it is also the program's cost).
    status : str
        IPOPT's return status, or ``"warm start"`` when the warm start was the better.

    Raises
    ------
    ModuleNotFoundError
        Without CasADi, naming the extra.
    TypeError
        For an env whose simulator has no symbolic step.
    ValueError
        For an env that bounds its input rates (the program does not model them).
    """
    try:
        import casadi as ca
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            'the nonlinear oracle solves with CasADi + IPOPT: pip install "pam-envs[oracle]"', name=err.name
        ) from err

    base = cast(TrackingEnv, env.unwrapped)
    data = base.episode_data()
    if not hasattr(data.simulator, "symbolic_step"):
        raise TypeError(f"the episode NLP needs a symbolic step of the plant; {type(data.simulator).__name__} has none")
    cost = base.step_cost
    if cost.rate_checks:
        raise ValueError(f"the episode NLP does not model input rate bounds ({[c[0] for c in cost.rate_checks]})")
    steps = base.episode_steps
    step = data.simulator.symbolic_step()
    checks = data.simulator.symbolic_checks() if hasattr(data.simulator, "symbolic_checks") else []
    nx, nu = step.size1_in(0), step.size1_in(1)
    reference = np.asarray(data.reference[1 : steps + 1, 0], dtype=np.float64)
    force = np.asarray(data.disturbance[:steps, 0] if data.disturbance.shape[1] else np.zeros(steps), dtype=np.float64)
    x0 = np.asarray(data.state, dtype=np.float64)
    low = np.asarray(base.limits.input_lower, dtype=np.float64)
    high = np.asarray(base.limits.input_upper, dtype=np.float64)

    opti = ca.Opti()
    u = opti.variable(nu, steps)
    x = opti.variable(nx, steps + 1)
    slack = opti.variable(len(cost.state_checks) + len(checks), steps)
    opti.subject_to(x[:, 0] == x0)
    opti.subject_to(x[:, 1:] == step.map(steps)(x[:, :steps], u, force.reshape(1, -1)))
    for j in range(nu):
        opti.subject_to(opti.bounded(float(low[j]), u[j, :], float(high[j])))
    opti.subject_to(ca.vec(slack) >= 0)
    penalty: Any = 0
    for c, (_, i, lo, hi, scale) in enumerate(cost.state_checks):
        opti.subject_to((slack[c, :] - x[i, 1:] + hi).T >= 0)
        opti.subject_to((slack[c, :] + x[i, 1:] - lo).T >= 0)
        penalty = penalty + ca.sum2(slack[c, :]) / scale
    for c, (value, bound) in enumerate(checks, start=len(cost.state_checks)):
        measured = value.map(steps)(x[:, 1:])
        opti.subject_to((slack[c, :] - measured + bound).T >= 0)
        opti.subject_to((slack[c, :] + measured + bound).T >= 0)
        penalty = penalty + ca.sum2(slack[c, :]) / bound
    error = (x[0, 1:] - reference.reshape(1, -1)) / cost.reference_scale[0]
    previous = ca.horzcat(np.asarray(data.u_prev, dtype=np.float64).reshape(nu, 1), u[:, :-1])
    moves = (u - previous) / np.asarray(cost.input_span, dtype=np.float64).reshape(nu, 1)
    opti.minimize(ca.sumsqr(error) + cost.rate_weight * ca.sumsqr(moves) + cost.violation_weight * penalty)
    warm = np.clip(np.asarray(warm, dtype=np.float64).reshape(steps, nu), low, high)
    opti.set_initial(u, warm.T)
    opti.set_initial(x, np.column_stack([x0, np.asarray(step.mapaccum(steps)(x0, warm.T, force.reshape(1, -1)))]))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": max_iter, "tol": 1e-8, "sb": "yes"})
    try:
        solution = opti.solve()
        found = np.asarray(solution.value(u), dtype=np.float64).reshape(nu, steps).T
    except RuntimeError:  # the iteration cap, or a failed restoration: its last iterate
        found = np.asarray(opti.debug.value(u), dtype=np.float64).reshape(nu, steps).T
    status = str(opti.stats()["return_status"])
    found = np.clip(found, low, high)
    mine, theirs = (_played(copy_module.deepcopy(env), inputs) for inputs in (found, warm))
    if not np.isfinite(mine) or theirs <= mine:
        return warm, theirs, "warm start"
    return found, mine, status


def _koopman(env: gym.Env[Any, Any]) -> Any:
    """Koopman MPC with the env's shipped model (None without one: :func:`warm_start` skips it)."""
    from controllers.agents import koopman_model_path
    from controllers.mpc.koopman import KoopmanMPCPolicy
    from pam_envs.shipped import shipped_root

    path = koopman_model_path(env.spec.id if env.spec else "", shipped_root())
    return KoopmanMPCPolicy.from_env(env, path) if path.is_file() else None


def _scheduled(env: gym.Env[Any, Any], offset_free: bool) -> Any:
    """Gain-scheduled MPC where it models the plant, one muscle (None on the elbow: :func:`warm_start` skips it)."""
    return ScheduledMPCPolicy.from_env(env, offset_free=offset_free) if has_muscle_model(env) else None


WARM_STARTS: dict[str, Callable[[gym.Env[Any, Any]], Any]] = {
    "mpc-matched-of": lambda env: MPCPolicy.from_env(env, reward_matched(env), offset_free=True),
    "mpc-of": lambda env: MPCPolicy.from_env(env, offset_free=True),
    "adaptive-mpc-of": lambda env: AdaptiveMPCPolicy.from_env(env, offset_free=True),
    "scheduled-mpc-of": lambda env: _scheduled(env, offset_free=True),
    # The plain forms too: on the stress task they beat the offset-free ones' J on some episodes, and then the
    # oracle started from those was beaten by them (pam-bench-v1's first committed run).
    "adaptive-mpc": lambda env: AdaptiveMPCPolicy.from_env(env),
    "scheduled-mpc": lambda env: _scheduled(env, offset_free=False),
    "koopman-mpc": _koopman,
}
"""The controllers whose episodes may start the nonlinear oracle's NLP: the one of lowest J does (:func:`warm_start`)."""


def warm_start(env: gym.Env[Any, Any], observation: Any) -> tuple[NDArray[np.float64], str]:
    """The absolute inputs of the best of :data:`WARM_STARTS` over the episode ``env`` has just begun, played on copies.

    Parameters
    ----------
    env : gymnasium.Env
        At its episode's first step (left untouched).
    observation : array_like
        The episode's first observation.

    Returns
    -------
    inputs : ndarray, shape (steps, nu)
    name : str
        Whose they are.
    """
    best: tuple[float, NDArray[np.float64], str] | None = None
    for name, build in WARM_STARTS.items():
        copy = copy_module.deepcopy(env)
        policy = build(copy)
        if policy is None:
            continue
        inputs, cost = [], 0.0
        obs, start = observation, True
        while True:
            action, _ = policy.predict(obs, episode_start=np.array([start]), deterministic=True)
            obs, reward, terminated, truncated, info = copy.step(action)
            inputs.append(np.asarray(info["input"], dtype=np.float64).ravel())
            cost -= float(reward)
            start = False
            if terminated or truncated:
                break
        if best is None or cost < best[0]:
            best = (cost, np.asarray(inputs), name)
    assert best is not None
    return best[1], best[2]


class OraclePolicy:
    """The oracle as a controller: at each episode's start it solves that episode's QP and then plays its inputs.

    It reads the episode from the env it was built on (:meth:`~pam_envs.tracking.TrackingEnv.episode_data`:
    the true plant, the whole reference, the disturbances), so it acts only on that env, one episode at a time,
    and is a bound, not a controller anyone could run: the evaluator's ``oracle`` row.

    Parameters
    ----------
    env : gymnasium.Env
        The env it will act on: a linear one (a QP), or the nonlinear muscle or the elbow (an NLP).
    """

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        self.env = env
        self.status = ""
        """The last episode's solver status (the NLP's on a nonlinear plant; empty on a linear env)."""
        self.warm_start = ""
        """The controller whose episode started the last NLP (:data:`WARM_STARTS`)."""
        self._actions: NDArray[np.float32] | None = None
        self._k = 0

    @classmethod
    def from_env(cls, env: gym.Env[Any, Any]) -> OraclePolicy:
        """The oracle of ``env``'s episodes.

        Parameters
        ----------
        env : gymnasium.Env

        Returns
        -------
        OraclePolicy
        """
        return cls(env)

    def predict(
        self,
        observation: ArrayLike | dict[str, NDArray[Any]],
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """The optimal action of this step (SB3's signature; the observation is not needed).

        Parameters
        ----------
        observation : array_like
        state : object, optional
        episode_start : bool or array_like, optional
            True at an episode's first step: the episode is solved then.
        deterministic : bool

        Returns
        -------
        action : ndarray of float32
        state : object
            ``state``, unchanged.

        Raises
        ------
        RuntimeError
            If the first call of an episode comes after its first step, or the QP is not solved.
        """
        if (episode_start is not None and bool(np.any(episode_start))) or self._actions is None:
            if isinstance(cast(TrackingEnv, self.env.unwrapped).episode_data().simulator, LinearSimulator):
                z, _ = solve_qp(qp := episode_qp(self.env))
                inputs = qp.inputs(z)
            else:
                warm, self.warm_start = warm_start(self.env, observation)
                inputs, _, self.status = episode_nlp(self.env, warm)
            self._actions = normalized_actions(self.env, inputs).astype(np.float32)
            self._k = 0
        action = self._actions[min(self._k, len(self._actions) - 1)]
        self._k += 1
        return action, state
