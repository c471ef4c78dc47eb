"""The benchmark suite (pam_envs.evaluation.benchmark, ``evaluate.py benchmark``): its tables, statistics and report."""

import csv
import math
import re
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from pam_envs.evaluation import benchmark
from pam_envs.evaluation import runs as runs_module
from pam_envs.evaluation.benchmark import SEEDS, SETTINGS
from pam_envs.evaluation.stats import iqm, performance_profile


def _typed(value):
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


def read_csv(path):
    """A run's CSV as typed rows (empty cells dropped), as the report's numbers are read back."""
    with open(path, newline="") as stream:
        return [{k: _typed(v) for k, v in row.items() if v != ""} for row in csv.DictReader(stream)]


def test_suite_seeds_are_disjoint_from_every_training_search_tuning_and_evaluation_seed():
    from training.scoring import EVAL_SEEDS
    from training.search import SEARCH_SEEDS

    assert len(SEEDS) >= 20 and len(set(SEEDS)) == len(SEEDS)
    used = set(range(10)) | set(range(100, 105)) | set(range(SEARCH_SEEDS, SEARCH_SEEDS + 1000)) | set(EVAL_SEEDS)
    assert not used & set(SEEDS)


def test_the_delay_setting_previews_the_emg_chains_electromechanical_delay():
    from pam_envs.emg import EMGProcessing

    assert benchmark.DELAY_S == EMGProcessing().delay == 0.06
    assert benchmark.preview_steps("PAM-v0", "none") == 1
    assert benchmark.preview_steps("PAM-v0", "delay") == 7  # 1 + 60 ms / 10 ms
    assert benchmark.preview_steps("DCMotor-v0", "delay") == 61  # 1 + 60 ms / 1 ms
    with pytest.raises(ValueError, match="unknown information setting 'later'; valid are"):
        benchmark.preview_steps("PAM-v0", "later")


def test_performance_profile_is_the_fraction_of_runs_at_or_below_each_threshold():
    gaps = np.array([[0.0, 2.0], [0.5, 4.0], [1.0, 8.0]])
    fraction, low, high = performance_profile(gaps, np.array([0.0, 1.0, 5.0, 10.0]))
    np.testing.assert_allclose(fraction, [1 / 6, 3 / 6, 5 / 6, 1.0])
    assert np.all(low <= fraction + 1e-12) and np.all(fraction <= high + 1e-12)
    assert low[-1] == high[-1] == 1.0  # every resample is wholly below the largest threshold


def _cell(method, spread, low, high):
    return {"env": "PAM-v0", "task": "emg", "method": method, "spec": method, "spread": spread, "J_low": low, "J_high": high}


def test_crossing_is_the_first_spread_where_the_learned_interval_lies_wholly_below():
    table = [
        _cell("mpc", 0.0, 1.0, 2.0), _cell("sb3:sac", 0.0, 1.5, 3.0),
        _cell("mpc", 0.2, 2.0, 3.0), _cell("sb3:sac", 0.2, 1.0, 2.5),  # overlapping: no crossing yet
        _cell("mpc", 0.4, 4.0, 5.0), _cell("sb3:sac", 0.4, 1.0, 3.9),
    ]  # fmt: skip
    assert benchmark.crossing(table, "PAM-v0", "emg", "sb3:sac", "mpc") == 0.4
    assert benchmark.crossing(table[:4], "PAM-v0", "emg", "sb3:sac", "mpc") is None
    _header, row = benchmark.break_even_cells([{**c, "J_iqm": 1.0} for c in table])
    assert row == ["PAM-v0", "emg", "sb3:sac", "40 %"]


def test_a_seed_groups_members_share_the_break_evens_episodes_and_are_one_method():
    from controllers.agents import seed_group

    group = [f"sb3:agents/PAM-v0/sac-seeds/seed-{k}" for k in (2, 0, 1)]
    shares = benchmark.shared_seeds(["mpc", "sb3:agents/PAM-v0/sac", *group], SEEDS[:7], seed_group)
    assert shares["mpc"] == shares["sb3:agents/PAM-v0/sac"] == list(SEEDS[:7])
    # Member k of 3 (by training seed) takes every third episode from the k-th: together, each episode once.
    assert [shares[m] for m in sorted(group)] == [list(SEEDS[0:7:3]), list(SEEDS[1:7:3]), list(SEEDS[2:7:3])]
    rows = []
    for spec in ("mpc", *group):
        for seed in shares[spec]:
            base = {"env": "PAM-v0", "scenario": "emg", "controller": spec, "seed": seed, "J": seed - 19_990.0}
            rows.append({**base, "part": "break-even", "setting": "none", "spread": 0.2, "nrmse_pct": 1.0})
        for seed in SEEDS[:7]:  # the headline runs every episode; spread 0 keeps the break-even's share of them
            rows.append({**base, "seed": seed, "part": "headline", "setting": "none", "J": 1.0, "nrmse_pct": 1.0})
    table = benchmark.break_even_table(rows, group=seed_group)
    runs = {(e["spec"], e["spread"]): e["runs"] for e in table}
    assert runs == {("mpc", 0.0): 7, ("mpc", 0.2): 7, ("sb3:agents/PAM-v0/sac-seeds", 0.0): 7,
                    ("sb3:agents/PAM-v0/sac-seeds", 0.2): 7}  # fmt: skip
    grouped = next(e for e in table if e["spec"] == "sb3:agents/PAM-v0/sac-seeds" and e["spread"] == 0.2)
    assert grouped["J_iqm"] == pytest.approx(iqm(np.arange(10.0, 17.0)))


def test_rl_trained_at_each_move_weight_is_one_swept_method_of_the_fronts(tmp_path):
    import json

    from controllers.agents import front_groups, seed_group

    rows = []
    for weight in (0.0, 0.1):
        for k in (0, 1):
            spec = f"sb3:agents/PAM-v0/fronts/sac-rate{weight:g}-seeds/seed-{k}"
            for seed in SEEDS[: benchmark.FRONT_EPISODES]:
                rows.append({"env": "PAM-v0", "scenario": "emg", "part": "fronts", "setting": "none", "rate_weight": weight,
                             "controller": spec, "seed": seed, "nrmse_pct": 2.0 + 10 * weight + k,
                             "mean_abs_input_rate": 50.0 - 100 * weight, "worst_violation": 0.0})  # fmt: skip
    for seed in SEEDS[: benchmark.FRONT_EPISODES]:
        rows.append({"env": "PAM-v0", "scenario": "emg", "part": "headline", "setting": "none", "controller": "mpc",
                     "seed": seed, "nrmse_pct": 2.0, "mean_abs_input_rate": 30.0, "worst_violation": 0.0})  # fmt: skip
    from controllers.registry import display_name

    table = benchmark.fronts_table(rows, display_name, seed_group)
    points = {(p["method"], p["rate_weight"]): (p["nrmse_mean"], p["input_rate_mean"], p["episodes"]) for p in table}
    # Two seeds of five episodes each are one point per weight; both weights are one method.
    assert points == {("sb3:sac-rate*-seeds", 0.0): (2.5, 50.0, 10), ("sb3:sac-rate*-seeds", 0.1): (3.5, 40.0, 10),
                      ("mpc", ""): (2.0, 30.0, 5)}  # fmt: skip
    [claim] = benchmark.front_claims(table)
    assert "at weight 0: 2.5 % at 50/s, dominated by mpc;" in claim and "at weight 0.1: 3.5 % at 40/s, dominated by mpc." in claim
    # The groups are found in agents/<env>/fronts/ with the weight their seeds learned.
    for weight, folder in ((0.0, "sac-rate0-seeds"), (0.1, "sac-rate0.1-seeds")):
        for k in (0, 1):
            run = tmp_path / "agents" / "PAM-v0" / "fronts" / folder / f"seed-{k}"
            run.mkdir(parents=True)
            (run / "model.zip").write_bytes(b"")
            (run / "args.json").write_text(json.dumps({"rate_weight": weight}))
    assert [w for _, w in front_groups("PAM-v0", tmp_path)] == [0.0, 0.1]
    (run / "args.json").write_text(json.dumps({"rate_weight": 0.3}))
    with pytest.raises(ValueError, match="must share one --rate-weight"):
        front_groups("PAM-v0", tmp_path)


def test_costs_gaps_and_violations_per_row():
    base = {"env": "PAM-v0", "scenario": "emg", "part": "headline", "setting": "none", "seed": 20000}
    rows = [
        {**base, "controller": "oracle", "return": -2.0, "x.violating_steps": 0.0},
        {**base, "controller": "mpc", "return": -5.0, "x.violating_steps": 3.0, "y.violating_steps": 1.0},
        {**base, "controller": "mpc", "return": -5.0, "setting": "delay"},  # the same episode: the same bound
        {**base, "controller": "mpc", "return": -5.0, "seed": 20001},  # no oracle on this episode
    ]
    scored = benchmark.with_costs(rows)
    assert [r["J"] for r in scored] == [2.0, 5.0, 5.0, 5.0]
    assert scored[1]["gap"] == scored[2]["gap"] == pytest.approx(1.5) and scored[1]["violating_steps"] == 4.0
    assert math.isnan(scored[3]["gap"])


def test_headline_statistics_are_rliables_iqm_and_the_mann_whitney_probability():
    rng = np.random.default_rng(0)
    rows = []
    for method, scale in (("mpc", 1.0), ("sb3:sac", 1.3), ("oracle", 0.2)):
        for seed, cost in zip(SEEDS, rng.lognormal(0.0, 0.4, 8) * scale):
            rows.append({"env": "PAM-v0", "scenario": "emg", "part": "headline", "setting": "none", "seed": seed,
                         "controller": method, "return": -cost, "nrmse_pct": cost, "mean_abs_input_rate": 1.0})  # fmt: skip
    table = {e["method"]: e for e in benchmark.headline_table(benchmark.with_costs(rows))}
    cost = {m: np.array([-r["return"] for r in rows if r["controller"] == m]) for m in table}
    assert table["sb3:sac"]["J_iqm"] == pytest.approx(scipy.stats.trim_mean(cost["sb3:sac"], 0.25))
    assert table["sb3:sac"]["J_low"] <= table["sb3:sac"]["J_iqm"] <= table["sb3:sac"]["J_high"]
    # P(J_sac < J_mpc) over all pairs, by hand.
    pairs = np.mean(cost["sb3:sac"][:, None] < cost["mpc"][None, :])
    assert table["sb3:sac"]["p_beats_mpc"] == pytest.approx(pairs)
    assert table["oracle"]["gap_iqm"] == 0.0
    assert table["mpc"]["gap_iqm"] == pytest.approx(iqm(cost["mpc"] / cost["oracle"] - 1))


def test_the_report_is_markdown_and_one_self_contained_html_page(tmp_path):
    from matplotlib.figure import Figure

    figure = Figure()
    figure.subplots().plot([0, 1])
    figure.savefig(tmp_path / "a.png")
    blocks = [
        benchmark.Block("h1", "Title"),
        benchmark.Block("p", "Made by `python evaluate.py benchmark` <here>."),
        benchmark.Block("table", items=[["a", "b|c"], ["1", "x|y"]]),
        benchmark.Block("figure", "A figure", path="a.png"),
    ]
    markdown = benchmark.markdown_text(blocks)
    assert "# Title" in markdown and "| 1 | x\\|y |" in markdown and "![A figure](a.png)" in markdown
    page = benchmark.html_text(blocks, tmp_path)
    assert "<code>python evaluate.py benchmark</code> &lt;here&gt;." in page
    assert 'src="data:image/png;base64,' in page and "a.png" not in page.replace('alt="A figure"', "")


# ------------------------------------------------------------------------------------------------ a whole run
ARGS = ["benchmark", "--envs", "PAM-v0", "--tasks", "emg", "stress", "--episodes", "2", "--no-progress"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same small benchmark run twice: once whole, once interrupted after 40 episodes and resumed."""
    import evaluate
    from pam_envs.evaluation import runner

    first, second = (tmp_path_factory.mktemp(name) for name in ("first", "second"))
    assert evaluate.main([*ARGS, "--output", str(first), "--run", "run"]) == 0
    episodes = runner.run_episodes

    def cut(*args, **options):
        for count, result in enumerate(episodes(*args, **options)):
            if count == 40:
                raise KeyboardInterrupt
            yield result

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(runner, "run_episodes", cut)
        assert evaluate.main([*ARGS, "--output", str(second), "--run", "run"]) == 130
    assert len(runs_module.read_partial(second / "run" / runs_module.PARTIAL)) == 40
    assert evaluate.main(["resume", str(second / "run"), "--workers", "2", "--no-progress"]) == 0
    return first / "run", second / "run"


@pytest.mark.slow
def test_a_second_run_with_the_same_arguments_gives_the_same_numbers(runs):
    # The second was interrupted and resumed (the fixture): its kept episodes did not run again, and nothing moved.
    first, second = runs
    assert not (second / runs_module.PARTIAL).exists()
    assert len(read_csv(first / "episodes.csv")) == len(read_csv(second / "episodes.csv"))
    for name in ("headline.csv", "fronts.csv", "break_even.csv"):
        assert (first / name).read_text() == (second / name).read_text(), name
    drop = re.compile(r"^Made by .*$", re.M)
    assert drop.sub("", (first / "report.md").read_text()) == drop.sub("", (second / "report.md").read_text())


@pytest.mark.slow
def test_the_oracle_is_at_most_every_controllers_cost_on_the_same_episode(runs):
    rows = read_csv(runs[0] / "episodes.csv")
    oracle = {
        (r["scenario"], r["part"], r["setting"], r.get("rate_weight"), r["seed"]): r["J"]
        for r in rows
        if r["controller"] == "oracle"
    }
    compared = 0
    for row in rows:
        bound = oracle.get((row["scenario"], row["part"], row["setting"], row.get("rate_weight"), row["seed"]))
        if bound is not None and row["controller"] != "oracle":
            assert row["J"] >= bound * (1 - 1e-9), row
            compared += 1
    assert compared > 100
    # Both settings track the same episode: the oracle (who sees everything) finds the same optimum in each.
    for task in ("emg", "stress"):
        for seed in SEEDS[:2]:
            none, delay = (oracle[task, "headline", s, None, seed] for s in SETTINGS)
            assert none == pytest.approx(delay, rel=1e-6)


def check_report(folder):
    """Every number of a run's report is read back from its CSV files: the tables formatted, the findings recomputed."""
    headline = read_csv(folder / "headline.csv")
    fronts = read_csv(folder / "fronts.csv")
    break_even = read_csv(folder / "break_even.csv")
    for entry in fronts:
        entry.setdefault("rate_weight", "")
    report = (folder / "report.md").read_text()
    tasks = tuple(f"| {task} |" for task in benchmark.TASKS)
    table = [line for line in report.splitlines() if line.startswith(tasks)]
    expected = ["| " + " | ".join(c.replace("|", "\\|") for c in benchmark.headline_cells(e)) + " |" for e in headline]
    assert table == expected
    findings = report.split("## Findings\n\n")[1].split("\n\n")[0].splitlines()
    assert findings == [f"- {claim}" for claim in benchmark.claims(headline, fronts)]
    assert findings, "no findings"
    for row in benchmark.break_even_cells(break_even)[1:]:
        assert "| " + " | ".join(row) + " |" in report
    return headline


@pytest.mark.slow
def test_every_number_of_the_report_is_read_back_from_its_csv_files(runs):
    check_report(runs[0])
    page = (runs[0] / "report.html").read_text()
    assert page.count('src="data:image/png;base64,') == 3  # profiles, fronts, break-even: all embedded


def test_the_committed_report_and_the_readmes_table_are_read_back_from_the_committed_run():
    folder = Path(__file__).parents[1] / "docs" / "benchmark"
    headline = check_report(folder)
    assert {e["env"] for e in headline} == set(benchmark.ENVS) and {e["task"] for e in headline} == set(benchmark.TASKS)
    assert {e["runs"] for e in headline if e["training_seeds"] == 1 and e["spec"] != "oracle"} == {len(SEEDS)}
    figures = re.findall(r"!\[[^]]*\]\(([^)]+)\)", (folder / "report.md").read_text())
    assert len(figures) == 3 and all((folder / f).is_file() for f in figures), figures
    readme = (folder.parents[1] / "README.md").read_text()
    for row in benchmark.summary_cells(headline):
        assert "| " + " | ".join(row) + " |" in readme, row


def test_bad_requests_are_refused_before_anything_runs(tmp_path, capsys):
    import evaluate

    for arguments, message in [
        (["--envs", "CartPole-v1"], f"'CartPole-v1' is not an env of {benchmark.SUITE}; its envs are"),
        (["--tasks", "sine"], f"'sine' is not a task of {benchmark.SUITE}; its tasks are"),
        (["--episodes", "21"], "--episodes must be in 1..20 (the suite's fixed seeds), got 21"),
    ]:
        assert evaluate.main(["benchmark", *arguments, "--output", str(tmp_path)]) == 2
        assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_an_interrupted_benchmark_keeps_its_episodes_and_says_how_to_resume(tmp_path, capsys, monkeypatch):
    import evaluate
    from pam_envs.evaluation import runner, runs

    def interrupted(args, plan, folder, *rest, **options):
        (folder / runs.PARTIAL).write_text("{}\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "run_benchmark", interrupted)
    arguments = ["benchmark", "--envs", "PAM-v0", "--tasks", "emg", "--episodes", "1", "--output", str(tmp_path), "--run", "x"]
    assert evaluate.main(arguments) == 130
    message = capsys.readouterr().err
    assert f"kept in {tmp_path / 'x' / runs.PARTIAL}: finish the run with `python evaluate.py resume {tmp_path / 'x'}`" in message
    # A kept row this run does not plan (agents changed since) is refused before anything runs.
    (tmp_path / "x" / runs.PARTIAL).write_text(
        '{"env": "PAM-v0", "scenario": "emg", "controller": "gone", "seed": 1, "part": "headline", "setting": "none"}\n'
    )
    assert evaluate.main(["resume", str(tmp_path / "x")]) == 2
    assert "the kept episodes include ('PAM-v0', 'emg', 'gone', 1" in capsys.readouterr().err


def test_the_emg_file_task_runs_the_recorded_biceps_emg_and_the_others_no_file():
    from pam_envs.recordings import RECORDED_EMG

    args = benchmark.BenchmarkArgs(envs=("PAM-v0",), episodes=2, fronts=False, break_even=False)
    plan = {("PAM-v0", s): ["mpc"] for s in SETTINGS}
    jobs = benchmark.benchmark_jobs(args, plan, benchmark.is_learned)
    assert {j.scenario: j.recording for j in jobs} == {
        "emg": None, "emg-file": benchmark.Recording(str(RECORDED_EMG)), "stress": None
    }  # fmt: skip


def test_the_elbow_runs_emg_and_stress_and_the_report_says_why_it_has_no_emg_file():
    from pam_envs.evaluation.runner import benchmark_notes

    args = benchmark.BenchmarkArgs(envs=("PAM-v0", "PAMExo-v0"), episodes=1, fronts=False, break_even=False)
    plan = {(e, s): ["mpc"] for e in args.envs for s in SETTINGS}
    jobs = benchmark.benchmark_jobs(args, plan, benchmark.is_learned)
    assert {j.scenario for j in jobs if j.env_id == "PAMExo-v0"} == {"emg", "stress"}
    assert {j.scenario for j in jobs if j.env_id == "PAM-v0"} == set(benchmark.TASKS)
    notes = benchmark_notes(args, plan)
    assert any(n.startswith("PAMExo-v0 has no emg-file task") for n in notes)
    only_elbow = benchmark.BenchmarkArgs(envs=("PAMExo-v0",), episodes=1)
    assert not any(n.startswith("emg-file is one person") for n in benchmark_notes(only_elbow, plan))
