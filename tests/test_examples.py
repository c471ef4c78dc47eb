"""Every command the README and the scripts' --help show, checked as written.

Each example goes through its script's own parsing and every check the
script makes before it starts work (evaluate.py's plan: envs, scenarios,
options, controllers and agent files; train.py's request; the bench
scripts' parsers). Running each in full would take hours (trainings,
ten-seed sweeps); the tests of each script run them on small sizes.
Placeholders (``RUN``, ``patient.mat``, a checkpoint of a run made by the
example before it) are parsed only.
"""

import argparse
import re
import runpy
import shlex
import sys
from pathlib import Path

import pytest

import evaluate
import fit_koopman
import train

ROOT = Path(evaluate.__file__).resolve().parent
SCRIPTS = ["evaluate.py", "train.py", "fit_koopman.py", *sorted(f"bench/{p.name}" for p in (ROOT / "bench").glob("*.py"))]
PLACEHOLDERS = ("RUN", "patient.mat", "<", "...", "runs/PAM-v0-sac-0/")


def commands():
    """``(where, script, arguments)`` of every ``python <script>.py ...`` line in README.md and the scripts' docstrings."""
    found = []
    sources = {"README.md": (ROOT / "README.md").read_text()}
    for script in SCRIPTS:
        text = (ROOT / script).read_text()
        sources[script] = text[: text.find('"""', 3) + 3]  # the module docstring: what --help prints
    for where, text in sources.items():
        for line in text.splitlines():
            for match in re.finditer(r"python ((?:bench/)?[a-z_]+\.py)((?: [^`#\n]*)?)", line):
                script, rest = match.group(1), match.group(2).strip()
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
            train.request(args)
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
