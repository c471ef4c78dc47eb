"""The exported C controllers against the Python ones they were generated from, in closed loop, compiled by the system's cc."""

import shutil
import subprocess

import gymnasium as gym
import numpy as np
import pytest

from controllers import LQRPolicy, MPCPolicy, SB3Policy
from controllers.export import ARENA_FLAGS, CPolicy, compile_controller, export_c
from controllers.mpc import AdaptiveMPCPolicy
from pam_envs.evaluation import SCENARIOS, rollout, score

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc) on this machine")

CONTROLLERS = {
    "lqr": lambda env: LQRPolicy.from_env(env),
    "mpc": lambda env: MPCPolicy.from_env(env),
    "lqr-of": lambda env: LQRPolicy.from_env(env, offset_free=True),
    "mpc-of": lambda env: MPCPolicy.from_env(env, offset_free=True),
}
TOLERANCE = {"double": 1e-6, "single": 1e-3}
"""The compiled action's largest difference from Python's, as a fraction of the input range."""


def compiled(policy, folder, precision="double"):
    export_c(policy, folder, precision=precision)
    return CPolicy(folder)


def compare(env, python, c_policy, seed=0):
    """Both policies' episodes from the same seed: the largest action difference over the range, and both scores."""
    first, second = rollout(env, python, seed), rollout(env, c_policy, seed)
    limits = env.unwrapped.limits
    difference = np.abs(first.input - second.input).max() / (limits.input_upper - limits.input_lower).max()
    return difference, score(first), score(second), first, second


def assert_acts_as_python(env, name, precision, folder):
    """The compiled controller ``name``'s episode equals Python's: actions to TOLERANCE, the same fallbacks, the metrics in double."""
    difference, python, c, first, second = compare(
        env, CONTROLLERS[name](env), compiled(CONTROLLERS[name](env), folder, precision)
    )
    assert difference <= TOLERANCE[precision], difference
    assert first.fallbacks == second.fallbacks
    if precision == "double":
        for metric in ("rmse", "nrmse_pct", *(k for k in python if k.endswith(".violating_steps"))):
            assert c[metric] == pytest.approx(python[metric], rel=1e-6, abs=1e-12), metric


@pytest.mark.parametrize("precision", ["double", "single"])
@pytest.mark.parametrize("name", list(CONTROLLERS))
@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_the_compiled_controller_acts_as_the_python_one_with_bounds_active(env_id, name, precision, tmp_path):
    # The stress scenarios: loads push the states onto their bounds, so the QP's constraints are active.
    env = SCENARIOS["stress"].make_env(env_id)
    assert_acts_as_python(env, name, precision, tmp_path)


def test_bounds_are_active_on_these_episodes():
    # What the equivalence above runs on: on both envs MPC holds a state or its input at a bound for part of the episode.
    for env_id in ("DCMotor-v0", "PAM-v0"):
        env = SCENARIOS["stress"].make_env(env_id)
        episode = rollout(env, MPCPolicy.from_env(env, offset_free=True), 0)
        limits = env.unwrapped.limits
        bounded = np.isfinite(limits.state_lower) & np.isfinite(limits.state_upper)
        low, high = limits.state_lower[bounded], limits.state_upper[bounded]
        states = episode.state[:, bounded]
        near = (states >= high - 0.01 * (high - low)) | (states <= low + 0.01 * (high - low))
        saturated = np.isclose(episode.input, limits.input_lower) | np.isclose(episode.input, limits.input_upper)
        active = near.any(axis=1) | saturated.any(axis=1)
        assert active.mean() > 0.05, (env_id, active.mean())


def test_a_start_far_outside_the_bounds_gets_the_soft_answer_in_c_as_in_python(tmp_path):
    env = gym.make("PAM-v0", limits={"contraction": (0.003, 0.057)})
    options = {"x0": [0.09, 0.0, 6.0]}  # 33 mm past the range of motion: the hard QP is infeasible
    python = MPCPolicy.from_env(env)
    c_policy = compiled(MPCPolicy.from_env(env), tmp_path)
    obs, _ = env.reset(seed=0, options=options)
    expected, _ = python.predict(obs, episode_start=np.array([True]))
    got, _ = c_policy.predict(obs, episode_start=np.array([True]))
    assert python.diagnostics[0]["fallback"] == "soft" and c_policy.diagnostics[0]["fallback"] == "soft"
    np.testing.assert_allclose(got, expected, atol=2e-6)  # 1e-6 of the range (2 normalized units)


@pytest.mark.parametrize(("offset_free", "iter_limit"), [(False, 3), (True, 2)])
def test_the_iteration_cap_gives_the_shifted_plan_in_c_as_in_python(offset_free, iter_limit, tmp_path):
    # DAQP capped: the hard and soft QPs fail on busy steps; the last plan's next move, or LQR (offset-free on the
    # estimate with mpc-of), answers.
    env = SCENARIOS["stress"].make_env("DCMotor-v0")
    settings = {"solver_settings": {"iter_limit": iter_limit}, "offset_free": offset_free}
    python = MPCPolicy.from_env(env, **settings)
    c_policy = compiled(MPCPolicy.from_env(env, **settings), tmp_path)
    answers = {"python": [], "c": []}
    for key, policy in (("python", python), ("c", c_policy)):
        obs, _ = env.reset(seed=0)
        start, done, actions = True, False, []
        while not done:
            action, _ = policy.predict(obs, episode_start=np.array([start]))
            start = False
            answers[key].append(policy.diagnostics[0]["fallback"])
            actions.append(action)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        answers[f"{key} actions"] = np.array(actions)
    assert answers["python"] == answers["c"]
    counts = {name: answers["c"].count(name) for name in ("soft", "shifted", "lqr")}
    assert counts["shifted"] > 0 and counts["lqr"] > 0, counts
    np.testing.assert_allclose(answers["c actions"], answers["python actions"], atol=2e-6)


@pytest.mark.parametrize("precision", ["double", "single"])
@pytest.mark.parametrize("name", ["lqr-of", "mpc-of"])
@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_the_outputs_only_estimator_runs_in_c_as_in_python(env_id, name, precision, tmp_path):
    # observe="output": the estimator sees the outputs alone, and its first estimate is the equilibrium that shows them.
    env = SCENARIOS["stress"].make_env(env_id, observe="output")
    assert CONTROLLERS[name](env).observer.outputs_only
    assert_acts_as_python(env, name, precision, tmp_path)


def test_the_embedded_build_links_no_heap_and_acts_the_same(tmp_path):
    env = SCENARIOS["stress"].make_env("PAM-v0")
    folder = export_c(MPCPolicy.from_env(env, offset_free=True), tmp_path / "export", precision="single")
    library = compile_controller(folder, tmp_path / "libarena.so", static_arena=True, arena_bytes=1 << 16)
    undefined = subprocess.run(["nm", "-u", str(library)], capture_output=True, text=True, check=True).stdout.split()
    for symbol in ("malloc", "calloc", "realloc", "free", "printf", "fprintf", "fopen", "puts"):
        assert not any(s.split("@")[0] == symbol for s in undefined), symbol
    difference, *_ = compare(env, MPCPolicy.from_env(env, offset_free=True), CPolicy(folder, library=library))
    assert difference <= TOLERANCE["single"]
    assert all(flag in (folder / "Makefile").read_text() for flag in ARENA_FLAGS)


def test_what_cannot_be_exported_is_refused_with_what_can(tmp_path):
    muscle = gym.make("PAMNonlinear-v0")
    with pytest.raises(TypeError, match=r"exports LQRPolicy, MPCPolicy .* and SafetyFilter .*got AdaptiveMPCPolicy"):
        export_c(AdaptiveMPCPolicy.from_env(muscle), tmp_path / "a")
    with pytest.raises(TypeError, match=r"exports LQRPolicy, MPCPolicy .*got SB3Policy"):
        export_c(SB3Policy.load("agents/PAM-v0/sac"), tmp_path / "b")
    env = gym.make("PAM-v0")
    with pytest.raises(TypeError, match=r"solves with 'osqp': build it with solver='daqp'"):
        export_c(MPCPolicy.from_env(env, solver="osqp"), tmp_path / "c")
    with pytest.raises(ValueError, match=r"`precision` must be 'double' or 'single', got 'half'"):
        export_c(LQRPolicy.from_env(env), tmp_path / "e", precision="half")


def test_a_folder_in_use_is_refused_unless_overwrite_and_compile_errors_show_the_compiler(tmp_path):
    env = gym.make("PAM-v0")
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "notes.txt").write_text("someone's file")
    with pytest.raises(FileExistsError, match=r"exists and is not empty; pass overwrite=True"):
        export_c(LQRPolicy.from_env(env), folder)
    export_c(LQRPolicy.from_env(env), folder, overwrite=True)
    (folder / "pam_controller.c").write_text((folder / "pam_controller.c").read_text() + "\nthis is not C;\n")
    with pytest.raises(RuntimeError, match=r"compiling .* failed[\s\S]*error"):
        compile_controller(folder)


def test_the_evaluator_scores_c_specs_beside_python_ones_with_equal_rows(tmp_path, capsys):
    import csv

    import evaluate

    evaluate.main(["--envs", "PAM-v0", "--scenarios", "stress", "--controllers", "mpc-of", "c:mpc-of", "--seeds", "2",
                   "--no-agents", "--no-plots", "--output", str(tmp_path)])  # fmt: skip
    (path,) = tmp_path.rglob("episodes.csv")
    with open(path, newline="") as stream:
        rows = {(r["controller"], r["seed"]): r for r in csv.DictReader(stream)}
    timing = {k for k in next(iter(rows.values())) if k.startswith(("predict", "solve"))}
    for seed in ("0", "1"):
        python, c = rows[("mpc-of", seed)], rows[("c:mpc-of", seed)]
        for key in python:
            if key in timing or key in ("env", "scenario", "controller", "seed"):
                continue
            if python[key] in ("", "nan"):
                assert c[key] == python[key], key
            else:
                assert float(c[key]) == pytest.approx(float(python[key]), rel=1e-6, abs=1e-12), key
    capsys.readouterr()
    assert evaluate.main(["--envs", "PAM-v0", "--controllers", "c:pid", "--no-agents", "--output", str(tmp_path / "bad")]) == 2
    assert "c: compiles one of ['lqr', 'mpc', 'lqr-of', 'mpc-of'] or filtered:<spec>" in capsys.readouterr().err


@pytest.mark.parametrize(("env_id", "inner"), [("DCMotor-v0", "lqr"), ("PAM-v0", "pid")])
def test_the_compiled_safety_filter_filters_as_the_python_one(env_id, inner, tmp_path):
    from controllers import PIDPolicy, SafetyFilter

    env = SCENARIOS["stress"].make_env(env_id)
    make_inner = LQRPolicy.from_env if inner == "lqr" else PIDPolicy.from_env

    def python():
        return SafetyFilter.from_env(env, make_inner(env), offset_free=True)

    export_c(python(), tmp_path)
    c_filter = CPolicy(tmp_path, proposer=make_inner(env))
    difference, first_score, second_score, first, second = compare(env, python(), c_filter)
    assert difference <= 1e-6, difference
    np.testing.assert_array_equal(first.interventions, second.interventions)
    assert first.interventions.sum() > 100  # the filter had work to do
    for metric in (k for k in first_score if k.endswith(".violating_steps")):
        assert second_score[metric] == first_score[metric] == 0
    # A near-infeasible step may be answered by the soft retry in one and the hard QP in the other, with the same action.
    assert abs(first.fallbacks - second.fallbacks) <= 5
    with pytest.raises(TypeError, match=r"needs the policy it filters"):
        CPolicy(tmp_path)


@pytest.mark.parametrize(("env_id", "inner"), [("DCMotor-v0", "lqr"), ("DCMotor-v0", "pid"), ("PAM-v0", "lqr")])
def test_the_single_precision_filter_filters_as_the_python_one(env_id, inner, tmp_path):
    # Float-sized DAQP tolerances (export.FLOAT_FILTER_SETTINGS): on these episodes (seeds 0 and 1) the double
    # filter never needs its soft retry, and the float one answers every step from the hard QP as Python does.
    # (On seed 2 of PAM-v0 with LQR the double filter takes the soft retry once: the next test's case.)
    from controllers import PIDPolicy, SafetyFilter

    env = SCENARIOS["stress"].make_env(env_id)
    make_inner = LQRPolicy.from_env if inner == "lqr" else PIDPolicy.from_env
    export_c(SafetyFilter.from_env(env, make_inner(env), offset_free=True), tmp_path, precision="single")
    c_filter = CPolicy(tmp_path, proposer=make_inner(env))
    assert c_filter.single
    for seed in (0, 1):
        difference, first_score, second_score, first, second = compare(
            env, SafetyFilter.from_env(env, make_inner(env), offset_free=True), c_filter, seed
        )
        assert difference <= TOLERANCE["single"], (seed, difference)
        assert first.fallbacks == second.fallbacks == 0
        np.testing.assert_array_equal(first.interventions, second.interventions)
        for metric in (k for k in first_score if k.endswith(".violating_steps")):
            assert second_score[metric] == 0, metric


def test_where_the_double_filter_needs_its_soft_retry_the_single_one_still_keeps_the_bounds(tmp_path):
    # PID on the muscle's stress scenario drives the filter's QP to the edge of feasibility: Python answers
    # about 20 steps per episode from the soft retry, and there the float QPs can fail too (the shifted plan
    # answers). The actions then part, but every bound holds and the tracking stays Python's to 0.1 %.
    from controllers import PIDPolicy, SafetyFilter

    env = SCENARIOS["stress"].make_env("PAM-v0")
    export_c(SafetyFilter.from_env(env, PIDPolicy.from_env(env), offset_free=True), tmp_path, precision="single")
    _, first_score, second_score, first, second = compare(
        env,
        SafetyFilter.from_env(env, PIDPolicy.from_env(env), offset_free=True),
        CPolicy(tmp_path, proposer=PIDPolicy.from_env(env)),
    )
    assert first.fallbacks > 10 and second.fallbacks > 10
    for metric in (k for k in first_score if k.endswith(".violating_steps")):
        assert first_score[metric] == second_score[metric] == 0, metric
    assert second_score["nrmse_pct"] == pytest.approx(first_score["nrmse_pct"], rel=1e-3)


@pytest.mark.parametrize(
    "options", [{"state_constraints": "soft"}, {"horizon": 20, "control_horizon": 5}], ids=["soft constraints", "p 20, m 5"]
)
def test_soft_constraints_horizons_and_preview_export_too(options, tmp_path):
    # A five-sample reference preview in the observation, and the MPC variants the Build names.
    env = SCENARIOS["stress"].make_env("PAM-v0", reference_preview=5)
    difference, _, _, first, second = compare(
        env, MPCPolicy.from_env(env, **options), compiled(MPCPolicy.from_env(env, **options), tmp_path)
    )
    assert difference <= TOLERANCE["double"] and first.fallbacks == second.fallbacks
