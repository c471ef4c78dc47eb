"""The report's experiments S1-S6 (docs/design.md): run them, check its claims against the measurements, draw its figures.

Every experiment runs on the ``"report"`` presets with the policy factory the
caller passes (``make_policy("lqr", env)``, ``make_policy("mpc", env)``), so
this module needs no controller code.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from pam_envs.emg import EMGReference
from pam_envs.evaluation.episode import Episode, rollout
from pam_envs.evaluation.plots import plot_pair, save_figure
from pam_envs.evaluation.sweep import PolicyFactory
from pam_envs.pam import PAMParams
from pam_envs.plant import Weights
from pam_envs.references import ReferenceGenerator, Step, Steps

__all__ = ["S5_LEVELS", "reproduce"]

S5_LEVELS = (1.0, 0.25, 0.7, 0.0, -0.5, -1.0, -0.25, -0.75, 0.5, 0.0)
"""S5's step levels, one every 0.14 s from 1 s."""


def _pair(
    make_policy: PolicyFactory, env_id: str, reference: ReferenceGenerator | Sequence[float], params: Any = "report",
    limits: Mapping[str, float] | None = None, options: Mapping[str, Any] | None = None,
) -> dict[str, Episode]:  # fmt: skip
    """LQR and MPC on one episode of a report preset (seed 0)."""
    episodes = {}
    for name, spec in (("LQR", "lqr"), ("MPC", "mpc")):
        env = gym.make(env_id, params=params, reference=reference, limits=limits)
        episodes[name] = rollout(env, make_policy(spec, env), seed=0, options=options, metadata={"controller": name})
    return episodes


def _claim(rows: list[dict[str, Any]], experiment: str, text: str, measured: str, holds: bool) -> None:
    rows.append({"experiment": experiment, "claim": text, "measured": measured, "holds": "holds" if holds else "does not hold"})


def _tracking_claim(rows: list[dict[str, Any]], experiment: str, text: str, episodes: Mapping[str, Episode]) -> None:
    """Holds when MPC's RMSE is at most 10 % of the reference's span."""
    span = float(np.ptp(episodes["MPC"].reference[:, 0]))
    rmse = {name: float(np.sqrt(np.mean((e.output[:, 0] - e.reference[:, 0]) ** 2))) for name, e in episodes.items()}
    measured = (
        f"RMSE {rmse['MPC']:.4f} = {100 * rmse['MPC'] / span:.1f} % of the reference's span (10 % allowed); LQR {rmse['LQR']:.4f}"
    )
    _claim(rows, experiment, text, measured, rmse["MPC"] <= 0.1 * span)


def reproduce(make_policy: PolicyFactory, folder: Path | None = None) -> list[dict[str, Any]]:
    """Run S1-S6 and check the report's claims; draw one figure per report figure into ``folder``.

    S5 and S6 are run twice: with the report's MPC weights, and (S5*, S6*)
    with its Q less the weights on x2 and x3. The report put the raw
    reference on every state; with docs/design.md's steady-state targets those two
    weights hold velocity and airflow near equilibrium and slow the response.

    Parameters
    ----------
    make_policy : PolicyFactory
        Builds ``"lqr"`` and ``"mpc"`` from an env (their weights and horizons from the preset's tuning).
    folder : Path, optional
        Where the figures go; none are drawn if None.

    Returns
    -------
    list of dict
        One claim per row: ``experiment``, ``claim``, ``measured``, ``holds`` ("holds" or "does not hold").
    """
    rows: list[dict[str, Any]] = []

    # S1: regulation from 50 rad/s to rest with the limits at 1e4 (off); MPC's horizon is short, so close, not equal.
    s1 = _pair(make_policy, "DCMotor-v0", [0.0], options={"x0": [0.0, 50.0]})
    speed_gap = float(np.abs(s1["LQR"].state[:, 1] - s1["MPC"].state[:, 1]).max())
    current_gap = float(np.abs(s1["LQR"].state[:, 0] - s1["MPC"].state[:, 0]).max())
    peak = float(np.abs(s1["LQR"].state[:, 0]).max())
    _claim(rows, "S1", "MPC (p 10, m 3) matches LQR from (0 A, 50 rad/s), constraints off",
           f"max |speed difference| {speed_gap:.3f} rad/s (1 % of 50 allowed), max |current difference| {current_gap:.2f} A of a {peak:.0f} A peak",
           speed_gap <= 0.5 and current_gap <= 0.02 * peak)  # fmt: skip

    # S2: the rated-speed step; LQR ignores the bound, MPC must hold it.
    s2 = _pair(make_policy, "DCMotor-v0", Step(level=91.0, time=0.02), limits={"current": 1000.0})
    lqr_peak, mpc_peak = float(s2["LQR"].state[:, 0].max()), float(s2["MPC"].state[:, 0].max())
    _claim(
        rows,
        "S2",
        "LQR's current peaks near 1960 A on the 0 -> 91 rad/s step",
        f"{lqr_peak:.1f} A",
        abs(lqr_peak - 1960.0) <= 0.01 * 1960.0,
    )
    _claim(
        rows, "S2", "MPC keeps |i| <= 1000 A", f"peak {mpc_peak:.5f} A (solver tolerance 1 mA allowed)", mpc_peak <= 1000.0 + 1e-3
    )
    final = float(s2["MPC"].state[-1, 1])
    _claim(rows, "S2", "MPC still reaches 91 rad/s", f"{final:.3f} rad/s at 0.2 s", abs(final - 91.0) <= 0.1)

    s3 = _pair(make_policy, "DCMotor-v0", Step(level=91.0, time=0.02), limits={"current": 1000.0, "speed": 50.0})
    peak_i, peak_w = float(s3["MPC"].state[:, 0].max()), float(s3["MPC"].state[:, 1].max())
    _claim(
        rows,
        "S3",
        "MPC holds |i| <= 1000 A and |omega| <= 50 rad/s",
        f"peaks {peak_i:.4f} A and {peak_w:.5f} rad/s",
        peak_i <= 1000.0 + 1e-3 and peak_w <= 50.0 + 1e-4,
    )

    # S4-S6: the report's arbitrary PAM; its reference is in the model's own units.
    s4 = _pair(make_policy, "PAM-v0", Step(level=1.0, time=1.0))
    errors = {name: e.output[:, 0] - e.reference[:, 0] for name, e in s4.items()}
    rmse = {name: float(np.sqrt(np.mean(e**2))) for name, e in errors.items()}
    settled = {name: float(np.abs(e[s4[name].time > 2.0]).max()) for name, e in errors.items()}
    _claim(rows, "S4", "MPC (p 35, m 6) tracks the step to 1 at 1 s like LQR",
           f"max |x1 - r| after 2 s: MPC {settled['MPC']:.2e}, LQR {settled['LQR']:.2e}; RMSE MPC {rmse['MPC']:.4f} vs LQR {rmse['LQR']:.4f}",
           settled["MPC"] <= 0.01 and abs(rmse["MPC"] - rmse["LQR"]) <= 0.05 * rmse["LQR"])  # fmt: skip

    s5_reference = Steps(levels=S5_LEVELS, interval=0.14, start_time=1.0)
    s5 = _pair(make_policy, "PAM-v0", s5_reference)
    _tracking_claim(rows, "S5", "MPC tracks steps every 0.14 s (ten levels from 1 s)", s5)
    s6 = _pair(make_policy, "PAM-v0", EMGReference(source="report"))
    _tracking_claim(rows, "S6", "MPC tracks the report-style EMG reference (three sinc bursts + noise, filtered, smoothed)", s6)
    report = PAMParams.report()
    mpc = report.tuning.mpc
    assert mpc is not None  # the report preset states its MPC weights
    without = replace(report, tuning=replace(report.tuning, mpc=Weights(state=(8000.0, 0.0, 0.0), input=mpc.input)))
    _tracking_claim(
        rows,
        "S5*",
        "as S5, MPC with the report's Q less its x2 and x3 weights: diag(8000, 0, 0)",
        _pair(make_policy, "PAM-v0", s5_reference, params=without),
    )
    _tracking_claim(
        rows,
        "S6*",
        "as S6, MPC with Q = diag(8000, 0, 0)",
        _pair(make_policy, "PAM-v0", EMGReference(source="report"), params=without),
    )

    if folder is not None:
        dc_states = [(0, "current [A]"), (1, "speed [rad/s]")]
        # The report's own values (a step to 1 m of a muscle that is not a physical one): drawn in its units, not in mm.
        pam_states = [(0, "x1 contraction [m]"), (1, "x2 velocity [m/s]"), (2, "x3 pressure [bar]")]
        figures = [
            (s1, dc_states, "fig3_1_3_2_S1_lqr_vs_mpc.png", "S1 (figures 3.1/3.2): from 50 rad/s to rest, constraints off", None),
            (
                s2,
                dc_states,
                "fig3_3_3_4_S2_current_limit.png",
                "S2 (figures 3.3/3.4): step to 91 rad/s, |i| <= 1000 A for MPC",
                {0: 1000.0},
            ),
            (
                s3,
                dc_states,
                "fig3_5_S3_current_and_speed_limits.png",
                "S3 (figure 3.5): |i| <= 1000 A and |omega| <= 50 rad/s for MPC",
                {0: 1000.0, 1: 50.0},
            ),
            (s4, pam_states, "fig4_2_S4_pam_step.png", "S4 (figure 4.2): PAM, step to 1 at 1 s", None),
            (s5, pam_states, "fig4_3_S5_pam_steps.png", "S5 (figure 4.3): PAM, steps every 0.14 s", None),
            (s6, pam_states, "fig4_5_S6_pam_emg.png", "S6 (figure 4.5): PAM, report-style EMG reference", None),
        ]
        for episodes, states, name, title, bounds in figures:
            save_figure(plot_pair(episodes, states, title, bounds=bounds), folder / name)
    return rows
