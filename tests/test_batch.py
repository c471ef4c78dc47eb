"""Batched rollouts (``evaluate.py --batch``): the rows of one rollout per episode, for every kind of policy."""

import csv

import gymnasium as gym
import numpy as np
import pytest

import evaluate
from controllers import make_policy
from controllers.agents import shipped_agents
from pam_envs.evaluation import rollout_batch
from pam_envs.evaluation.scenarios import scenario
from pam_envs.evaluation.sweep import Job, batch_jobs, env_options, paired_jobs, run_batch, run_episode, run_episodes

TIMING = ("predict_mean", "predict_p99", "predict_max", "predict_over_dt_fraction")


def untimed(results):
    return [{k: v for k, v in row.items() if k not in TIMING} for row, _ in results]


class Constant:
    """A user's policy without ``batch_exact``: the evaluator gives each seed its own instance."""

    @classmethod
    def from_env(cls, env):
        return cls(env.action_space.shape)

    def __init__(self, shape):
        self.shape, self.calls = shape, 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        return np.full(np.asarray(observation).shape[:-1] + self.shape, 0.1 * np.sin(self.calls), dtype=np.float32), state


def factory(spec, env):
    return Constant.from_env(env) if spec == "constant" else make_policy(spec, env)


# Every env with every sweep option on (the shipped agents observe one reference sample: preview 1 where they run),
# and the scenarios whose episodes differ most (EMG, a recording, a disturbance, stress limits).
CASES = [
    ("DCMotor-v0", ("emg", "stress"), 1, ["lqr", "mpc", "pid", "mpc-of", "constant", shipped_agents("DCMotor-v0")[0]]),
    ("PAM-v0", ("steps", "emg-file"), 1, ["lqr-of", "mpc", f"filtered:{shipped_agents('PAM-v0')[0]}", "filtered:pid"]),
    ("PAMNonlinear-v0", ("emg",), 2, ["mpc", "adaptive-mpc", "scheduled-mpc"]),
]


@pytest.mark.parametrize(("env_id", "scenarios", "preview", "controllers"), CASES, ids=[c[0] for c in CASES])
def test_batched_rollouts_give_every_row_of_one_rollout_per_episode(env_id, scenarios, preview, controllers):
    options = env_options(env_id, preview=preview, mismatch=0.2, noise=0.01, disturbance="random", duration=0.3)
    jobs = paired_jobs({env_id: controllers}, scenarios, range(4), {env_id: options}, trace_seed=1)
    alone = list(run_episodes(jobs, factory))
    batched = list(run_episodes(jobs, factory, batch=3))  # cells of 3 and 1 seeds
    assert untimed(batched) == untimed(alone)
    # The traced seed's recording too, step by step.
    traces = [(a, b) for (_, a), (_, b) in zip(alone, batched) if a is not None]
    assert len(traces) == len(scenarios) * len(controllers)
    for a, b in traces:
        for key in ("state", "input", "reward", "reference"):
            assert np.array_equal(getattr(a, key), getattr(b, key)), key
        assert a.metadata == b.metadata and a.fallbacks == b.fallbacks


def test_the_controllers_predict_a_batch_at_once_and_other_policies_one_seed_each(monkeypatch):
    calls = []
    real = rollout_batch

    def spy(env, policy, seeds, options=None, metadata=None):
        calls.append(policy)
        return real(env, policy, seeds, options, metadata)

    monkeypatch.setattr("pam_envs.evaluation.sweep.rollout_batch", spy)
    options = env_options("PAM-v0", duration=0.2)
    for spec in ("mpc", "filtered:pid", "constant", shipped_agents("PAM-v0")[0], f"filtered:{shipped_agents('PAM-v0')[0]}"):
        run_batch([Job("PAM-v0", "emg", spec, seed, options) for seed in range(3)], factory)
    one, filtered_pid, constant, agent, filtered_agent = calls
    assert one.batch_exact and filtered_pid.batch_exact
    # One seed per call; an agent (loaded once per process, memoryless) may be the same object three times.
    assert all(isinstance(p, list) and len(p) == 3 for p in (constant, agent, filtered_agent))
    assert len({id(p) for p in constant}) == 3 and len({id(p) for p in filtered_agent}) == 3
    assert not filtered_agent[0].batch_exact


def test_a_batched_policys_predict_time_is_the_batch_time_per_observation():
    jobs = [Job("DCMotor-v0", "step", "lqr", seed, env_options("DCMotor-v0", duration=0.05)) for seed in range(4)]
    rows = [row for row, _ in run_batch(jobs, make_policy)]
    assert all(0.0 < row["predict_mean"] <= row["predict_max"] for row in rows)
    # One call per step for all four: each seed's time is the same quarter of it.
    assert len({row["predict_mean"] for row in rows}) == 1


def test_cells_are_runs_of_one_env_scenario_controller_and_options():
    shared, other = {"parameter_spread": 0.0}, {"parameter_spread": 0.0}
    jobs = [
        *(Job("PAM-v0", "emg", "mpc", s, shared) for s in range(5)),
        *(Job("PAM-v0", "emg", "lqr", s, shared) for s in range(2)),
        Job("PAM-v0", "emg", "lqr", 2, other),  # equal options, but another cell's object
        *(Job("PAM-v0", "emg", "lqr", s, shared, extra={"axis": "mass", "level": 0.3}) for s in range(2)),
    ]
    sizes = [[job.seed for job in cell] for cell in batch_jobs(jobs, 2)]
    assert sizes == [[0, 1], [2, 3], [4], [0, 1], [2], [0, 1]]
    assert [len(c) for c in batch_jobs(jobs, 1)] == [1] * len(jobs)
    with pytest.raises(ValueError, match="batch size must be >= 1, got 0"):
        batch_jobs(jobs, 0)


def test_episodes_that_may_end_apart_run_one_by_one():
    options = {**env_options("DCMotor-v0", duration=0.2), "terminate_on_violation": True, "limits": {"current": 5.0}}
    jobs = [Job("DCMotor-v0", "step", "lqr", seed, options) for seed in range(3)]
    batched = run_batch(jobs, make_policy)
    assert untimed(batched) == untimed([run_episode(job, make_policy) for job in jobs])
    assert any(row["current.violating_steps"] > 0 for row, _ in batched)
    env = scenario("step").make_vec_env("DCMotor-v0", 3, **options)
    with pytest.raises(ValueError, match="terminate_on_violation ends them apart: use rollout"):
        rollout_batch(env, make_policy("lqr", gym.make("DCMotor-v0")), [0, 1, 2])


def test_rollout_batch_names_what_it_needs():
    policy = make_policy("lqr", gym.make("PAM-v0"))
    with pytest.raises(ValueError, match=r"needs a pam_envs batched env .*got SyncVectorEnv"):
        rollout_batch(gym.make_vec("PAM-v0", 2, vectorization_mode="sync"), policy, [0, 1])
    with pytest.raises(ValueError, match="needs infos='full' and autoreset_mode='Disabled', got 'lean' and 'NextStep'"):
        rollout_batch(gym.make_vec("PAM-v0", 2, vectorization_mode="vector_entry_point", infos="lean"), policy, [0, 1])
    env = scenario("emg").make_vec_env("PAM-v0", 2)
    with pytest.raises(ValueError, match=r"one of its seeds per sub-env \(2\), got 3"):
        rollout_batch(env, policy, [0, 1, 2])
    with pytest.raises(ValueError, match=r"one of its policies per sub-env \(2\), got 1"):
        rollout_batch(env, [policy], [0, 1])


def test_evaluate_batch_gives_the_rows_of_an_unbatched_run_and_says_how_it_timed(tmp_path, capsys):
    tiny = ["--envs", "PAM-v0", "--scenarios", "step", "emg", "--controllers", "lqr", "mpc", "--seeds", "3", "--no-plots"]
    tiny += ["--duration", "0.5", "--output", str(tmp_path)]
    assert evaluate.main([*tiny, "--run", "one"]) == 0
    assert evaluate.main([*tiny, "--batch", "3", "--workers", "2", "--run", "three"]) == 0
    one, three = (evaluate_rows(tmp_path / run / "episodes.csv") for run in ("one", "three"))
    assert three == one and len(one) == 2 * 2 * 3 + 2 * 2 * 3  # lqr, mpc and the two shipped agents
    assert "batched up to 3 seeds per rollout" in (tmp_path / "three" / "columns.md").read_text()
    assert "batched" not in (tmp_path / "one" / "columns.md").read_text()
    assert evaluate.main([*tiny, "--batch", "0", "--run", "bad"]) == 2
    assert "--batch must be >= 1, got 0" in capsys.readouterr().err


def evaluate_rows(path):
    with open(path) as stream:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(stream)]
