"""What a broken sensor or a broken policy sends (NaN, inf, huge values) never comes out of a controller as NaN.

Hypothesis corrupts recorded observations and the proposals a filter gets:
every safety filter (Python and compiled, double and single) and every
compiled controller answers with a finite action inside ``[-1, 1]``; the
readings it cannot trust are answered as ``"invalid observation"`` and never
reach the estimator, so that from the next good reading on it acts exactly as
if the bad ones had never been sent. The Python controllers that are not
filters refuse what they cannot act on with a ValueError, or act finitely.
"""

import atexit
import functools
import math
import shutil
import tempfile
from pathlib import Path

import hypothesis
import numpy as np
import pytest
from hypothesis import strategies as st

from controllers import AdaptiveMPCPolicy, LQRPolicy, MPCPolicy, NonlinearSafetyFilter, PIDPolicy, SafetyFilter
from controllers.export import CPolicy, compile_controller, export_c
from controllers.safety import AdaptiveSafetyFilter
from pam_envs.evaluation import SCENARIOS

BROKEN = [math.nan, math.inf, -math.inf, 1e300, -1e300, 3e38, -3e38, 1e30, -1e30]
"""What a broken reading holds: nothing an env produces (its observation space is far narrower)."""
SETTINGS = hypothesis.settings(max_examples=40, deadline=None, derandomize=True)


@functools.cache
def recording(env_id, offset_free=False):
    """Observations of a stress episode under MPC (the bounds active), as float64 rows."""
    env = SCENARIOS["stress"].make_env(env_id)
    policy = MPCPolicy.from_env(env, offset_free=offset_free)
    obs, _ = env.reset(seed=3)
    rows = []
    for _ in range(300):
        rows.append(np.asarray(obs, dtype=np.float64))
        action, _ = policy.predict(obs)
        obs, *_ = env.step(action)
    return env, np.array(rows)


class Scripted:
    """A policy that proposes what it is given, in order, one per call (a broken one sends NaN, inf, None)."""

    def __init__(self, proposals):
        self.proposals, self.calls = list(proposals), 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        proposal = self.proposals[self.calls % len(self.proposals)]
        self.calls += 1
        return (None if proposal is None else np.array([proposal], dtype=np.float64)), state


FILTERS = {
    "filter": ("DCMotor-v0", lambda env, policy: SafetyFilter.from_env(env, policy)),
    "filter-of": ("DCMotor-v0", lambda env, policy: SafetyFilter.from_env(env, policy, offset_free=True)),
    "muscle filter-of": ("PAM-v0", lambda env, policy: SafetyFilter.from_env(env, policy, offset_free=True)),
    "nonlinear filter-of": (
        "PAMNonlinear-v0",
        lambda env, policy: NonlinearSafetyFilter.from_env(env, policy, offset_free="load"),
    ),
    "adaptive filter-of": ("PAMNonlinear-v0", lambda env, policy: AdaptiveSafetyFilter.from_env(env, policy, offset_free=True)),
}

corruption = st.tuples(st.integers(0, 10**6), st.sampled_from(BROKEN), st.booleans())
"""(which entry, its value, whether the whole row is that value)."""
proposal = st.one_of(
    st.none(),
    st.sampled_from(BROKEN),
    st.floats(-1.5, 1.5),
)


def corrupt(row, entry, value, whole):
    bad = row.copy()
    if whole:
        bad[:] = value
    else:
        bad[entry % bad.size] = value
    return bad


def episode(policy, rows, start=True):
    """The policy's actions and diagnostics over rows, the first an episode start."""
    actions, statuses = [], []
    for k, row in enumerate(rows):
        action, _ = policy.predict(row, episode_start=np.array([start and k == 0]))
        actions.append(np.array(action, dtype=np.float64))
        statuses.append(dict(policy.diagnostics[0]))
    return actions, statuses


def assert_finite_and_in_bounds(actions, n_inputs):
    for k, action in enumerate(actions):
        assert action.shape == (n_inputs,), (k, action.shape)
        assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0), (k, action)


def corrupted_run(draw, rows):
    """Hypothesis's corruption of a window of rows: the rows, and which of them were broken."""
    start = draw(st.integers(0, rows.shape[0] - 20))
    window = rows[start : start + draw(st.integers(4, 20))]
    broken = draw(st.lists(st.tuples(st.integers(0, window.shape[0] - 1), corruption), max_size=6))
    sent, bad = window.copy(), np.zeros(window.shape[0], dtype=bool)
    for k, (entry, value, whole) in broken:
        sent[k], bad[k] = corrupt(sent[k], entry, value, whole), True
    return window, sent, bad


@pytest.mark.parametrize("name", list(FILTERS))
@SETTINGS
@hypothesis.given(data=st.data())
def test_a_filter_answers_every_broken_observation_and_proposal_with_a_safe_finite_action(name, data):
    env_id, make = FILTERS[name]
    env, rows = recording(env_id)
    _, sent, bad = corrupted_run(data.draw, rows)
    proposals = data.draw(st.lists(proposal, min_size=1, max_size=20))
    policy = make(env, Scripted(proposals))
    actions, statuses = episode(policy, sent)
    assert_finite_and_in_bounds(actions, 1)
    asked = 0
    for k, status in enumerate(statuses):
        if bad[k]:
            assert status["status"] == "invalid observation" and status["intervened"], (k, status)
            continue
        given = proposals[asked % len(proposals)]
        asked += 1
        if given is None or not math.isfinite(given):
            assert status["status"] == "invalid proposal" and status["intervened"], (k, given, status)
    assert policy.invalid_counts["observation"] == bad.sum()


# Not the nonlinear filter: its guess is the last plan shifted by the steps that passed, broken or not.
@pytest.mark.parametrize("name", ["filter-of", "muscle filter-of", "adaptive filter-of"])
@SETTINGS
@hypothesis.given(data=st.data())
def test_an_estimate_never_takes_a_broken_reading_and_acts_as_if_it_had_never_come(name, data):
    env_id, make = FILTERS[name]
    env, rows = recording(env_id, offset_free=True)
    _, sent, bad = corrupted_run(data.draw, rows)
    proposals = data.draw(st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=5))
    hypothesis.assume(not bad[0])
    with_bad, _ = episode(make(env, Scripted(proposals)), sent)
    without, statuses = episode(make(env, Scripted(proposals)), sent[~bad])
    # From the next good reading on, the estimate, the plan and the actions are those of a run without the bad ones.
    good = [a for a, b in zip(with_bad, bad) if not b]
    for k, (got, expected) in enumerate(zip(good, without)):
        if statuses[k]["fallback"] is None:
            np.testing.assert_allclose(got, expected, atol=1e-9, err_msg=f"good reading {k}")


def test_a_filter_keeps_its_last_plan_through_broken_readings_and_holds_its_last_input_past_it():
    env, rows = recording("DCMotor-v0")
    policy = SafetyFilter.from_env(env, Scripted([0.2]))
    policy.predict(rows[0], episode_start=np.array([True]))
    assert policy.diagnostics[0]["status"] == "solved"
    # Its plan's moves, one per broken reading, then its last move held.
    answers = [policy.predict(np.full(rows.shape[1], np.nan))[0] for _ in range(policy.settings.horizon + 3)]
    horizon = policy.settings.horizon
    assert policy.fallback_counts["shifted"] == horizon - 1 and policy.fallback_counts["held"] == 4, policy.fallback_counts
    assert policy.invalid_counts["observation"] == horizon + 3
    np.testing.assert_array_equal(answers[-1], answers[horizon - 2])


def test_a_filter_before_any_action_answers_a_broken_reading_with_the_operating_point():
    env, rows = recording("PAM-v0")
    policy = SafetyFilter.from_env(env, Scripted([0.5]))
    action, _ = policy.predict(np.full(rows.shape[1], np.inf), episode_start=np.array([True]))
    expected = policy.to_action(policy.plant.u_op)
    np.testing.assert_allclose(action, expected, atol=1e-7)
    assert policy.diagnostics[0]["fallback"] == "operating point"


def test_the_policy_is_not_asked_on_a_broken_reading_and_gets_the_episode_start_it_missed():
    env, rows = recording("DCMotor-v0")
    starts = []

    class Recording(Scripted):
        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            starts.append(None if episode_start is None else bool(np.asarray(episode_start).reshape(-1)[0]))
            return super().predict(observation, state, episode_start, deterministic)

    policy = SafetyFilter.from_env(env, Recording([0.1]))
    policy.predict(rows[0], episode_start=np.array([True]))
    policy.predict(np.full(rows.shape[1], np.nan), episode_start=np.array([True]))  # a new episode, but a broken reading
    policy.predict(rows[1], episode_start=np.array([False]))
    assert starts == [True, True], starts


def test_a_proposal_of_the_wrong_size_is_refused_naming_its_shape():
    env, rows = recording("DCMotor-v0")

    class Wide:
        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            return np.zeros(3, dtype=np.float32), state

    with pytest.raises(ValueError, match=r"must have 1 entries per env \(1 envs\), got shape \(3,\)"):
        SafetyFilter.from_env(env, Wide()).predict(rows[0])


def test_a_batch_with_one_broken_row_answers_every_row():
    env, rows = recording("DCMotor-v0", offset_free=True)
    policy = SafetyFilter.from_env(env, PIDPolicy.from_env(env), offset_free=True)
    batch = rows[:3].copy()
    policy.predict(batch, episode_start=np.ones(3, dtype=bool))
    batch = rows[1:4].copy()
    batch[1, 0] = np.nan
    actions, _ = policy.predict(batch)
    assert np.all(np.isfinite(actions)) and actions.shape == (3, 1)
    assert [d["status"] for d in policy.diagnostics] == ["invalid proposal", "invalid observation", "invalid proposal"]


CONTROLLERS = {
    "lqr": lambda env: LQRPolicy.from_env(env),
    "lqr-of": lambda env: LQRPolicy.from_env(env, offset_free=True),
    "mpc": lambda env: MPCPolicy.from_env(env),
    "mpc osqp": lambda env: MPCPolicy.from_env(env, solver="osqp"),
    "mpc-of": lambda env: MPCPolicy.from_env(env, offset_free=True),
    "pid": lambda env: PIDPolicy.from_env(env),
}


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
@pytest.mark.parametrize("name", list(CONTROLLERS))
@SETTINGS
@hypothesis.given(data=st.data())
def test_a_controller_refuses_what_it_cannot_act_on_and_otherwise_acts_finitely(env_id, name, data):
    env, rows = recording(env_id)
    policy = CONTROLLERS[name](env)
    _, sent, _ = corrupted_run(data.draw, rows)
    for k, row in enumerate(sent):
        try:
            action, _ = policy.predict(row, episode_start=np.array([k == 0]))
        except ValueError as error:
            assert "observation" in str(error), str(error)
            continue
        assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0), (k, row, action)


def test_adaptive_mpc_refuses_a_huge_state_instead_of_answering_nan():
    env, rows = recording("PAMNonlinear-v0")
    policy = AdaptiveMPCPolicy.from_env(env)
    row = rows[5].copy()
    row[0] = 1e300
    try:
        action, _ = policy.predict(row)
    except ValueError as error:
        assert "observation" in str(error)
    else:
        assert np.all(np.isfinite(action)), action


needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc) on this machine")

COMPILED = {
    "lqr": ("DCMotor-v0", lambda env, _: LQRPolicy.from_env(env)),
    "lqr-of": ("PAM-v0", lambda env, _: LQRPolicy.from_env(env, offset_free=True)),
    "mpc": ("DCMotor-v0", lambda env, _: MPCPolicy.from_env(env)),
    "mpc-of": ("DCMotor-v0", lambda env, _: MPCPolicy.from_env(env, offset_free=True)),
    "muscle mpc-of": ("PAM-v0", lambda env, _: MPCPolicy.from_env(env, offset_free=True)),
    "filter": ("DCMotor-v0", lambda env, policy: SafetyFilter.from_env(env, policy)),
    "filter-of": ("PAM-v0", lambda env, policy: SafetyFilter.from_env(env, policy, offset_free=True)),
}


@functools.cache
def library(name, precision):
    """One controller exported and compiled once (every example's CPolicy loads it)."""
    env_id, make = COMPILED[name]
    env, _ = recording(env_id)
    build = Path(tempfile.mkdtemp(prefix="pam-broken-inputs-"))
    atexit.register(shutil.rmtree, build, ignore_errors=True)
    folder = export_c(make(env, Scripted([0.0])), build / "export", precision=precision)
    return env, folder, compile_controller(folder)


def fresh(name, precision, proposer):
    env, folder, path = library(name, precision)
    return env, CPolicy(folder, library=path, proposer=proposer if "filter" in name else None)


@needs_cc
@pytest.mark.parametrize("precision", ["double", "single"])
@pytest.mark.parametrize("name", list(COMPILED))
@SETTINGS
@hypothesis.given(data=st.data())
def test_the_compiled_step_answers_every_broken_reading_with_a_finite_action_and_says_so(name, precision, data):
    env_id = COMPILED[name][0]
    _, rows = recording(env_id)
    _, sent, bad = corrupted_run(data.draw, rows)
    proposals = data.draw(st.lists(proposal, min_size=1, max_size=20))
    _, c_policy = fresh(name, precision, Scripted(proposals))
    actions, statuses = episode(c_policy, sent)
    assert_finite_and_in_bounds(actions, 1)
    for k, status in enumerate(statuses):
        if bad[k]:
            assert status["status"] == "invalid observation", (k, sent[k], status)
        else:
            assert status["status"] != "invalid observation", (k, sent[k], status)


@needs_cc
@pytest.mark.parametrize("precision", ["double", "single"])
@pytest.mark.parametrize("name", [n for n in COMPILED if "-of" in n])
@SETTINGS
@hypothesis.given(data=st.data())
def test_the_compiled_estimate_never_takes_a_broken_reading(name, precision, data):
    env_id = COMPILED[name][0]
    _, rows = recording(env_id, offset_free=True)
    _, sent, bad = corrupted_run(data.draw, rows)
    hypothesis.assume(not bad[0])
    proposals = data.draw(st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=5))
    with_bad, _ = episode(fresh(name, precision, Scripted(proposals))[1], sent)
    without, statuses = episode(fresh(name, precision, Scripted(proposals))[1], sent[~bad])
    good = [a for a, b in zip(with_bad, bad) if not b]
    for k, (got, expected) in enumerate(zip(good, without)):
        if statuses[k]["fallback"] is None:
            np.testing.assert_array_equal(got, expected, err_msg=f"good reading {k}")


@needs_cc
@pytest.mark.parametrize("name", ["filter", "filter-of"])
def test_the_compiled_filter_answers_broken_inputs_as_the_python_one(name):
    # Double precision: the same statuses and, to rounding, the same actions on a run full of broken inputs.
    env_id, make = COMPILED[name]
    env, rows = recording(env_id, offset_free="-of" in name)
    rng = np.random.default_rng(7)
    sent = rows[:120].copy()
    for k in rng.choice(120, 25, replace=False):
        sent[k] = corrupt(
            sent[k], int(rng.integers(sent.shape[1])), BROKEN[int(rng.integers(len(BROKEN)))], bool(rng.random() < 0.2)
        )
    proposals = [float(p) for p in rng.uniform(-1.2, 1.2, 120)]
    for k in rng.choice(120, 15, replace=False):
        proposals[k] = [math.nan, math.inf, None][k % 3]
    python_actions, python_diagnostics = episode(make(env, Scripted(proposals)), sent)
    c_actions, c_diagnostics = episode(fresh(name, "double", Scripted(proposals))[1], sent)
    answered = {"invalid observation", "invalid proposal"}
    for k, (python, c) in enumerate(zip(python_diagnostics, c_diagnostics)):
        assert (python["status"] in answered) == (c["status"] in answered) and (
            python["status"] not in answered or python["status"] == c["status"]
        ), (k, python, c)
    np.testing.assert_allclose(np.array(c_actions), np.array(python_actions), atol=2e-6)
    assert sum(d["status"] == "invalid observation" for d in c_diagnostics) == 25
