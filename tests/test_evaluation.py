import os
import signal
import subprocess
import sys
import textwrap
import time

import gymnasium as gym
import numpy as np
import pytest

from controllers import LQRPolicy, MPCPolicy
from pam_envs import Step
from pam_envs.evaluation import Episode, rollout, score, step_response, summarize


def handmade(errors, violations=(), predict=(), dt=0.1, reference=1.0):
    n = len(errors)
    t = dt * np.arange(1, n + 1)
    output = reference + np.asarray(errors, dtype=float)
    return Episode(
        dt=dt,
        time=t,
        state=output[:, None],
        output=output[:, None],
        reference=np.full((n, 1), reference),
        input=np.zeros((n, 1)),
        input_requested=np.zeros((n, 1)),
        violations={"x": np.asarray(violations if len(violations) else np.zeros(n), dtype=float)},
        reward=np.zeros(n),
        predict_time=np.asarray(predict if len(predict) else np.zeros(n), dtype=float),
        initial_output=np.zeros(1),
        initial_reference=np.zeros(1),
        reference_range=(np.array([0.0]), np.array([2.0])),
        output_names=("x",),
        input_operating_point=np.zeros(1),
        violation_scale={"x": 1.0},
    )


def test_score_tracking_metrics_by_hand():
    metrics = score(handmade([3.0, -4.0, 0.0, 0.0]))
    assert metrics["rmse"] == pytest.approx(np.sqrt(25 / 4))
    assert metrics["nrmse_pct"] == pytest.approx(100 * 2.5 / 2.0)
    assert metrics["iae"] == pytest.approx(7 * 0.1)
    assert metrics["max_abs_error"] == 4.0


def test_score_violation_integral_and_counts_by_hand():
    metrics = score(handmade([0.0] * 5, violations=[0.0, 0.5, 2.0, 0.0, 1e-9]))
    assert metrics["x.violating_steps"] == 2, "1e-9 is below the counting tolerance"
    assert metrics["x.violation_fraction"] == pytest.approx(0.4)
    assert metrics["x.peak"] == 2.0
    assert metrics["x.integral"] == pytest.approx(2.5 * 0.1)
    assert metrics["x.first_violation_time"] == pytest.approx(0.2)


def test_score_predict_time_fraction_over_dt():
    metrics = score(handmade([0.0] * 4, predict=[0.01, 0.2, 0.05, 0.3], dt=0.1))
    assert metrics["predict_over_dt_fraction"] == 0.5
    assert metrics["predict_max"] == 0.3 and metrics["predict_mean"] == pytest.approx(0.14)


def test_step_response_of_a_first_order_lag_by_hand():
    tau, dt = 0.5, 1e-3
    t = dt * np.arange(1, 5001)
    y = 2.0 * (1 - np.exp(-np.maximum(t - 1.0, 0) / tau))
    metrics = step_response(t, y, 0.0, 2.0, 1.0)
    assert metrics["rise_time"] == pytest.approx(tau * np.log(9), abs=2 * dt)
    assert metrics["settling_time"] == pytest.approx(tau * np.log(50), abs=2 * dt)
    assert metrics["overshoot_pct"] == 0.0
    after = t[t >= 1.0]
    tail = after[-(after.size // 10) :]  # the last 10 % of the time after the step
    assert metrics["steady_state_error"] == pytest.approx(np.mean(2.0 * np.exp(-(tail - 1.0) / tau)), rel=1e-9)


def test_summarize_gives_the_mean_inside_its_bootstrap_interval():
    mean, low, high = summarize([1.0, 2.0, 3.0, 4.0, 5.0])
    assert mean == 3.0 and low < mean < high and 1.0 <= low and high <= 5.0
    assert summarize([7.0]) == (7.0, 7.0, 7.0)
    assert summarize([np.nan, 2.0, 2.0]) == (2.0, 2.0, 2.0)


def test_mpc_holds_an_active_current_limit_where_lqr_violates_it():
    counts = {}
    for name, cls in (("lqr", LQRPolicy), ("mpc", MPCPolicy)):
        env = gym.make("DCMotor-v0", params="report", reference=Step(level=91.0, time=0.02), limits={"current": 1000})
        counts[name] = score(rollout(env, cls.from_env(env), seed=0))["current.violating_steps"]
    assert counts["mpc"] == 0 and counts["lqr"] > 0, counts


def test_same_seed_same_rows():
    from controllers import make_policy
    from pam_envs.evaluation.sweep import Job, run_episode

    job = Job("PAM-v0", "emg", "mpc", 3)
    first, _ = run_episode(job, make_policy)
    second, _ = run_episode(job, make_policy)
    timing = [k for k in first if k.startswith("predict")]
    assert {k: v for k, v in first.items() if k not in timing} == {k: v for k, v in second.items() if k not in timing}


def test_hold_errors_by_hand():
    from pam_envs.evaluation import hold_errors

    episode = handmade([0.0] * 6)
    episode.reference[:, 0] = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5]  # a step of 1 from the initial 0, then one of -0.5
    episode.output[:, 0] = [0.3, 0.9, 0.98, 0.9, 0.6, 0.51]
    holds = hold_errors(episode)
    assert holds["holds"] == 2
    assert holds["hold_error"] == pytest.approx(0.02)  # 0.02 after the first step, 0.01 after the second
    assert holds["hold_error_pct"] == pytest.approx(2.0)  # 0.02 of 1 against 0.01 of 0.5: both 2 %


def test_the_constraint_table_gives_each_constraint_its_interval_and_peak():
    from pam_envs.evaluation.results import format_constraint_table, summary_rows

    rows = [
        {
            "env": "E",
            "scenario": "stress",
            "controller": c,
            "seed": s,
            "nrmse_pct": 1.0 + s,
            "x.violation_fraction": f,
            "x.peak": p,
        }
        for c, f, p in [("a", 0.1, 2.0), ("b", 0.0, 0.0)]
        for s in range(3)
    ]
    table = format_constraint_table(summary_rows(rows)).splitlines()
    assert (
        table[0]
        == "| env | scenario | controller | n | NRMSE % [95 % CI] | x: violating steps % [95 % CI] | x: mean peak excess |"
    )
    assert table[2] == "| E | stress | a | 3 | 2.00 [1.00, 3.00] | 10.00 [10.00, 10.00] | 2 |"
    assert table[3] == "| E | stress | b | 3 | 2.00 [1.00, 3.00] | 0.00 [0.00, 0.00] | 0 |"
    # Each peak column names its unit, in the figures' unit (a contraction in m is shown in mm).
    table = format_constraint_table(summary_rows(rows), units={"x": "m"}).splitlines()
    assert table[0].endswith("| x: mean peak excess [mm] |") and table[2].endswith("| 2e+03 |")
    # One episode has no interval: the table says so instead of printing [x, x].
    single = format_constraint_table(summary_rows([r for r in rows if r["seed"] == 0]), units={"x": "A"}).splitlines()
    assert single[0].endswith("| x: mean peak excess [A] |")
    assert single[2] == "| E | stress | a | 1 | 1.00 (n=1, no CI) | 10.00 (n=1, no CI) | 2 |"


def test_the_constraint_units_are_the_plants():
    from pam_envs.evaluation.results import constraint_units

    units = constraint_units(["DCMotor-v0", "PAM-v0"])
    assert (units["current"], units["speed"], units["contraction"], units["pressure"]) == ("A", "rad/s", "m", "bar")


def test_the_tracking_figure_draws_the_scenario_bounds():
    from pam_envs.evaluation import SCENARIOS
    from pam_envs.evaluation.plots import plot_traces

    stress = SCENARIOS["stress"]
    env = gym.make("PAM-v0", reference=stress.reference("PAM-v0"), limits=stress.limits("PAM-v0"), duration=1.0)
    episode = rollout(env, LQRPolicy.from_env(env), seed=0, metadata={"controller": "lqr"})
    figure = plot_traces([episode], "stress")
    lines = {
        ax.get_ylabel(): sorted({round(float(line.get_ydata()[0]), 6) for line in ax.get_lines() if line.get_linestyle() == ":"})
        for ax in figure.axes
    }
    assert lines == {"contraction [mm]": [3.0, 57.0], "voltage [V]": [0.0, 10.0], "pressure [bar]": [0.0, 5.0]}
    # The muscle in millimetres: the drawn contraction is 1000 times the recorded one.
    top = figure.axes[0]
    drawn = next(line for line in top.get_lines() if line.get_label() == "lqr").get_ydata()
    np.testing.assert_allclose(drawn, 1000 * episode.output[:, 0])


def inside(inner, outer):
    return inner.x0 >= outer.x0 - 1 and inner.x1 <= outer.x1 + 1 and inner.y0 >= outer.y0 - 1 and inner.y1 <= outer.y1 + 1


def overlaps(a, b):
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def test_every_figure_has_units_on_its_axes_and_legends_beside_the_data():
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from pam_envs import EMGReference
    from pam_envs.evaluation import plots, sweep

    episodes = []
    for env_id in ("DCMotor-v0", "PAM-v0"):
        env = gym.make(env_id, reference="steps", duration=1.0)
        for name, policy in (("lqr", LQRPolicy.from_env(env)),):
            episodes.append(rollout(env, policy, seed=0, metadata={"env": env_id, "controller": name, "scenario": "steps"}))
    rows = [{"env": e.metadata["env"], "scenario": "steps", "controller": "lqr", "x.violation_fraction": 0.0} for e in episodes]
    core = gym.make("PAM-v0").unwrapped
    chain = EMGReference().chain(core.reference_spec(), np.random.default_rng(0))
    figures = {
        "traces": plots.plot_traces(episodes[1:], "PAM"),
        "violations": plots.plot_violations(rows),
        "predict": plots.plot_predict_times(episodes),
        "emg": plots.plot_emg_chain(chain, units="m"),
    }
    for name, figure in figures.items():
        canvas = FigureCanvasAgg(figure)
        canvas.draw()
        renderer = canvas.get_renderer()
        for ax in figure.axes:
            if not ax.has_data():
                continue
            assert ax.get_ylabel() and ("[" in ax.get_ylabel()), (name, ax.get_ylabel())
            legend = ax.get_legend()
            if legend is not None:
                assert not overlaps(legend.get_window_extent(renderer), ax.get_window_extent(renderer)), name
                assert inside(legend.get_window_extent(renderer), figure.bbox), f"{name}: the legend is cut off"
        bottom = [ax for ax in figure.axes if ax.has_data()][-1]
        assert "[" in bottom.get_xlabel() or name == "violations" or name == "predict", (name, bottom.get_xlabel())
    assert figures["emg"].axes[-1].get_ylabel() == "reference [mm]"
    # All zero: the violations panel starts at zero instead of -0.04 %.
    assert figures["violations"].axes[0].get_ylim()[0] == 0.0
    # Heat maps: one colour scale per row, shared by the controllers.
    cells = [
        {"controller": c, "axis": a, "level": level, "nrmse_pct": n * (1 + i), "violation_fraction": 0.01 * i}
        for i, c in enumerate(["lqr", "mpc"])
        for a in sweep.MISMATCH_AXES["PAM-v0"]
        for n, level in enumerate(sweep.MISMATCH_LEVELS)
    ]
    maps = plots.plot_heat_maps(cells, ["lqr", "mpc"], sweep.MISMATCH_AXES["PAM-v0"], sweep.MISMATCH_LEVELS, "sweep")
    images = [ax.get_images()[0] for ax in maps.axes if ax.get_images()]
    assert len(images) == 4
    assert images[0].get_clim() == images[1].get_clim() == (0.0, 8.0)
    assert images[2].get_clim() == images[3].get_clim() == (0.0, 1.0)
    assert all("perturbation [%]" == ax.get_xlabel() for ax in maps.axes if ax.get_images())


def alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as stream:
            return stream.read().split(")")[-1].split()[0] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to find the workers")
def test_pool_workers_end_when_their_parent_is_killed():
    script = textwrap.dedent(
        """
        import os, sys, time
        from concurrent.futures import ProcessPoolExecutor
        from pam_envs.evaluation.backends import start_worker

        with ProcessPoolExecutor(2, initializer=start_worker, initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(time.sleep, 60) for _ in range(2)]
            time.sleep(1.0)
            print(" ".join(str(p) for p in pool._processes), flush=True)
            time.sleep(60)
        """
    )
    with subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True) as parent:
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert len(workers) == 2 and all(alive(p) for p in workers)
        os.kill(parent.pid, signal.SIGKILL)  # no chance to shut its pool down
        parent.wait()
    deadline = time.monotonic() + 10
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(p) for p in workers), "the workers outlived their parent"


def test_a_pool_started_once_jax_is_loaded_does_not_fork_its_threads(tmp_path):
    pytest.importorskip("jax")
    # In a fresh interpreter: whether this test process has loaded JAX depends on the tests before it.
    script = textwrap.dedent(
        """
        import sys
        from pam_envs.evaluation.backends import execute

        def jax_loaded(_):
            return "jax" in sys.modules

        if __name__ == "__main__":
            before = sorted(execute([0, 1], jax_loaded, workers=2))
            import jax.numpy as jnp
            jnp.zeros(3).block_until_ready()  # JAX's threads are running
            after = sorted(execute([0, 1], jax_loaded, workers=2))
            print(before, after)
        """
    )
    path = tmp_path / "pool.py"
    path.write_text(script)
    out = subprocess.run([sys.executable, str(path)], capture_output=True, text=True, timeout=120, check=True)
    # Forked before JAX, spawned after it: neither worker holds a copy of JAX's threads and locks.
    assert out.stdout.split() == ["[False,", "False]", "[False,", "False]"], out.stdout + out.stderr
    assert "os.fork() was called" not in out.stderr, out.stderr


def test_the_solvers_run_at_the_accuracy_the_counting_tolerance_assumes():
    import daqp

    from controllers import MPCPolicy
    from controllers.mpc import MPCSettings
    from controllers.mpc.solvers import OSQP_ACCURACY, OSQP_SETTINGS
    from pam_envs.evaluation import SOLVER_ACCURACY

    # Condensed QPs stop ADMM at 1e-3, then polish; an answer whose residual is above OSQP_ACCURACY then goes on to
    # OSQP_REFINE_ACCURACY, and counts only at OSQP_ACCURACY.
    assert OSQP_SETTINGS["eps_abs"] <= SOLVER_ACCURACY and OSQP_SETTINGS["eps_rel"] <= SOLVER_ACCURACY
    assert OSQP_ACCURACY <= SOLVER_ACCURACY
    assert daqp.Model().settings["primal_tol"] <= SOLVER_ACCURACY
    # A policy's own settings go over these; the project's presets add none.
    policy = MPCPolicy.from_env(gym.make("PAM-v0"), settings=MPCSettings(solver="daqp"))
    assert not policy.settings.solver_settings


# OSQP without polishing, ADMM stopped at 1e-6 with OSQP's own rho (the condensed QPs' settings before polishing).
ADMM_AT_ACCURACY = {
    "polishing": False,
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "rho": 0.1,
    "adaptive_rho": True,
    "check_termination": 25,
}


@pytest.mark.parametrize(
    ("solver", "solver_settings"), [("osqp", {}), ("osqp", ADMM_AT_ACCURACY), ("daqp", {})], ids=["osqp", "admm", "daqp"]
)
@pytest.mark.parametrize(
    ("env_id", "limits"),
    [
        ("DCMotor-v0", {"current": (-3.0, 3.0), "voltage_rate": 5e3}),
        ("PAM-v0", {"contraction": (0.0, 0.045), "voltage_rate": 30.0}),
    ],
)
def test_mpc_excesses_lie_within_the_counting_tolerance(env_id, limits, solver, solver_settings):
    """Hard-constrained MPC on the exact model, its bounds binding: what it exceeds is solver accuracy, inside the tolerance."""
    from controllers import MPCPolicy
    from controllers.mpc import MPCSettings
    from pam_envs.evaluation import VIOLATION_TOLERANCE, score
    from pam_envs.evaluation import scenario as lookup

    env = lookup("steps").make_env(env_id, limits=limits)
    policy = MPCPolicy.from_env(env, settings=MPCSettings(solver=solver, solver_settings=solver_settings))
    old_count = 0
    for seed in range(2):
        episode = rollout(env, policy, seed=seed)
        metrics = score(episode)
        assert episode.fallbacks == 0
        for name, excess in episode.violations.items():
            tolerance = episode.violation_tolerance[name]
            assert excess.max() <= tolerance, (name, excess.max(), tolerance)
            assert metrics[f"{name}.violating_steps"] == 0 and metrics[f"{name}.peak"] == excess.max()
            old_count += int(np.count_nonzero(excess > VIOLATION_TOLERANCE * episode.violation_scale[name]))
    if solver_settings.get("polishing") is False:
        assert old_count > 0, "the rate bound binds: ADMM exceeds it by its accuracy, which a 1e-6 tolerance counted"


def test_the_t_interval_is_students():
    from scipy import stats

    from pam_envs.evaluation.metrics import t_interval

    values = np.array([[1.0, 10.0], [2.0, 10.0], [4.0, 10.0]])
    low, high = t_interval(values)
    mean, sem = values[:, 0].mean(), stats.sem(values[:, 0])
    expected = stats.t.interval(0.95, 2, loc=mean, scale=sem)
    np.testing.assert_allclose([low[0], high[0]], expected, rtol=1e-12)
    np.testing.assert_allclose([low[1], high[1]], [10.0, 10.0])
    np.testing.assert_array_equal(t_interval(values[:1])[0], values[0])


def test_the_console_table_gives_one_episode_no_interval():
    from pam_envs.evaluation.results import format_table, summary_rows

    rows = [
        {"env": "E", "scenario": "step", "controller": "a", "seed": s, "nrmse_pct": 1.0 + s, "x.violation_fraction": 0.0,
         "predict_mean": 1e-5, "fallback_fraction": 0.0}
        for s in range(2)
    ]  # fmt: skip
    two, one = (format_table(summary_rows(r)).splitlines() for r in (rows, rows[:1]))
    assert "1.50 [" in two[2] and "n=1" not in two[2]
    assert "1.00 (n=1, no CI)" in one[2] and "[" not in one[2] and len(one[2]) == len(one[0])
