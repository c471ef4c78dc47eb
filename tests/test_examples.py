"""Every command the README, the docs pages and the scripts' --help show, checked as written.

Each example goes through its script's own parsing and every check the
script makes before it starts work (evaluate.py's plan: envs, scenarios,
options, controllers and agent files; train.py's request; the bench
scripts' parsers). Then every evaluate.py and train.py example runs end to
end as written plus a small budget appended (one seed of 0.2 s episodes;
200 training steps into a temporary folder): in full they would take hours.
Placeholders (``RUN``, ``patient.mat``, a checkpoint of a run made by the
example before it) are parsed only; the bench and docs scripts are parsed,
not run (they are measurements of minutes).
"""

import argparse
import re
import runpy
import shlex
import sys
from pathlib import Path

import documents
import pytest

import evaluate
import fit_koopman
import train

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = [
    "evaluate.py",
    "train.py",
    "fit_koopman.py",
    *sorted(f"bench/{p.name}" for p in (ROOT / "bench").glob("*.py") if p.name != "__init__.py"),
]
# Outputs of the example before it (a train.py run, its --seeds folders, an rl-zoo3 run) and --address (a running cluster).
PLACEHOLDERS = ("RUN", "patient.mat", "<", "...", "runs/PAM-v0-sac-0/", "runs/sac", "logs/sac/", "--address")


def commands():
    """``(where, script, arguments)`` of every ``python <script>.py ...`` line in README.md, docs/*.md and the scripts' docstrings."""
    found = []
    sources = documents.pages()
    for script in SCRIPTS:
        # evaluate.py, train.py and fit_koopman.py run pam_cli's modules: their docstrings are what --help prints.
        text = (ROOT / ("pam_cli/" + script if "/" not in script else script)).read_text()
        sources[script] = text[: text.find('"""', 3) + 3]  # the module docstring: what --help prints
    for where, text in sources.items():
        for line in text.splitlines():
            for match in re.finditer(r"python ((?:bench/)?[a-z_]+\.py|-m bench\.[a-z_]+)((?: [^`#\n]*)?)", line):
                script, rest = match.group(1), match.group(2).strip()
                if script.startswith("-m bench."):  # python -m bench.name: the module bench/name.py
                    script = f"bench/{script.removeprefix('-m bench.')}.py"
                if script in SCRIPTS and "[" not in rest:  # "[--steps N]" is a synopsis, not a command
                    found.append((where, script, rest))
    return sorted(set(found))


COMMANDS = commands()


def test_the_readme_and_the_scripts_show_examples_of_every_script():
    assert {script for _, script, _ in COMMANDS} >= {"evaluate.py", "train.py", "fit_koopman.py", "bench/mpc_solve.py"}
    assert len(COMMANDS) >= 30


class Parsed(Exception):
    """Raised once a bench script's parser accepted its arguments (before the bench runs)."""


@pytest.mark.parametrize(("where", "script", "rest"), COMMANDS, ids=[f"{w}:{s} {r}"[:90] for w, s, r in COMMANDS])
def test_every_example_runs_as_written(where, script, rest, monkeypatch):
    arguments = shlex.split(re.sub(r"<[^>]*>", "PLACEHOLDER", rest))
    placeholder = any(p in rest for p in PLACEHOLDERS)
    if "--help" in arguments:
        with pytest.raises(SystemExit) as exit_:
            evaluate.parse_args(arguments) if script == "evaluate.py" else train.parse_args(arguments)
        assert exit_.value.code == 0
    elif script == "evaluate.py":
        args = evaluate.parse_args(arguments)
        if isinstance(args, evaluate.EvaluateArgs) and not placeholder:
            assert evaluate.plan(args), rest
    elif script == "train.py":
        args = train.parse_args(arguments)
        if not placeholder:
            train.check(args)
    elif script == "fit_koopman.py":
        import tyro

        tyro.cli(fit_koopman.FitArgs, args=arguments)
    else:
        original = argparse.ArgumentParser.parse_args

        def parse(self, args=None, namespace=None):
            original(self, args, namespace)
            raise Parsed

        monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse)
        monkeypatch.setattr(sys, "argv", [script, *arguments])
        with pytest.raises(Parsed):
            runpy.run_path(str(ROOT / script), run_name="__main__")


RAY_SWEEP = "--backend ray --workers 2"
"""The documented Ray sweep: tests/test_ray.py runs it (beside the same sweep run locally), so it is not run twice."""
SWEEPS = [
    rest
    for _, script, rest in COMMANDS
    if script == "evaluate.py"
    and not any(p in rest for p in PLACEHOLDERS)
    and "--help" not in rest
    and not rest.startswith("reproduce-report")  # run whole by test_evaluate.py
    and not rest.startswith("benchmark")  # run whole (small) by test_benchmark.py
    and rest != RAY_SWEEP
]


@pytest.mark.parametrize(
    "rest", [pytest.param(r, marks=pytest.mark.slow) if "--backend ray" in r else r for r in sorted(set(SWEEPS))]
)
def test_every_evaluate_example_runs_end_to_end_on_a_small_budget(rest, tmp_path):
    # As written, then one seed of 0.2 s episodes, no figures and one process: every controller and scenario of it runs.
    budget = ["--seeds", "1", "--duration", "0.2", "--no-plots", "--workers", "1", "--output", str(tmp_path), "--run", "x"]
    assert evaluate.main([*shlex.split(rest), *budget]) == 0, rest
    assert (tmp_path / "x" / "summary.json").is_file()


RAY_SEEDS = "seeds --env PAM-v0 --algo sac --seeds 0 1 2 --backend ray"
"""The documented Ray seeds command: tests/test_ray.py runs it (and each seed alone beside it), so it is not run twice."""
TRAININGS = sorted(
    {
        rest
        for _, script, rest in COMMANDS
        if script == "train.py" and not any(p in rest for p in PLACEHOLDERS) and rest != RAY_SEEDS
    }
)


@pytest.mark.slow
@pytest.mark.parametrize("rest", TRAININGS)
def test_every_train_example_trains_on_a_small_budget(rest, tmp_path):
    # As written, then 200 steps (and two trials of a search) into a temporary folder: the algorithm, env and options train and save.
    # PPO collects a whole rollout (2048 steps) whatever the budget: two evaluations of it, not twenty.
    budget = [
        "--timesteps",
        "200",
        "--eval-freq",
        "1000" if "--algo ppo" in rest else "100",
        "--checkpoint-freq",
        "0",
        "--no-progress",
        "--output",
        str(tmp_path / "run"),
    ]
    if rest.startswith("search"):
        budget += ["--trials", "2"]  # two trials
    if rest.startswith(("curves", "export-zoo")):
        return  # draws or copies what earlier runs made: parsed and checked above (test_zoo.py plays an export)
    words = shlex.split(rest)
    if rest.startswith("seeds"):
        # Two of the seeds it lists: more train the same code again (the parallel workers, if any, still get one each).
        start = words.index("--seeds") + 1
        end = next((i for i in range(start, len(words)) if words[i].startswith("--")), len(words))
        words[start:end] = words[start : start + 2]
    assert train.cli([*words, *budget]) == 0, rest
    if rest.startswith("search"):
        assert (tmp_path / "run" / "best.json").is_file()
    elif rest.startswith("seeds"):  # one run per seed under the output folder
        assert len(list((tmp_path / "run").glob("seed-*/model.zip"))) == min(
            2, len(rest.split("--seeds")[1].split("--")[0].split())
        )
    else:
        assert (tmp_path / "run" / "model.zip").is_file()


HELPS = [("evaluate.py", c) for c in ("sweep", "mismatch", "resume", "reproduce-report")] + [
    ("train.py", c) for c in ("run", "seeds", "search", "curves")
]


@pytest.mark.parametrize(("script", "command"), HELPS, ids=[f"{s} {c}" for s, c in HELPS])
def test_help_states_each_default_once(script, command, capsys):
    with pytest.raises(SystemExit):
        (evaluate.parse_args if script == "evaluate.py" else train.parse_args)([command, "--help"])
    # One option's help is a paragraph of the box; the box's borders and line breaks go.
    text = " ".join(line.strip("│ ") for line in capsys.readouterr().out.splitlines())
    options = re.split(r" (?=--[a-z])", " ".join(text.split()))
    assert [o[:60] for o in options if o.count("(default:") > 1 or "(default: )" in o] == []
    assert "(default:" in text
