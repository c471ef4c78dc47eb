"""The experiments that made the documentation's numbers run, and the ones cheap enough to repeat still make them."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
from documents import all_text

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = sorted((ROOT / "experiments").glob("*.py"))


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_every_experiment_says_what_it_makes_and_writes_nothing_when_asked_for_help(script):
    before = subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True).stdout
    result = subprocess.run([sys.executable, str(script), "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage:")
    assert subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True).stdout == before


def test_the_shell_runs_parse():
    assert subprocess.run(["bash", "-n", str(ROOT / "experiments" / "rl_runs.sh")]).returncode == 0


def test_the_docs_name_every_experiment():
    readme = all_text() + (ROOT / "experiments" / "README.md").read_text()
    assert [s.name for s in SCRIPTS if f"experiments/{s.name}" not in readme and f"`{s.name}`" not in readme] == []


def test_write_hyperparams_writes_the_shipped_files_again(tmp_path):
    subprocess.run([sys.executable, "experiments/write_hyperparams.py", "--output", str(tmp_path)], cwd=ROOT, check=True)
    for shipped in sorted((ROOT / "hyperparams").glob("*.yml")):
        assert (tmp_path / shipped.name).read_text() == shipped.read_text(), shipped.name


@pytest.mark.slow
def test_offset_free_peak_prints_the_documented_numbers():
    result = subprocess.run(
        [sys.executable, "experiments/offset_free_peak.py"], cwd=ROOT, capture_output=True, text=True, check=True
    )
    plain, backoff = result.stdout.splitlines()[1:3]
    readme = all_text()
    peak = float(plain.split("peak ")[1].split(" A")[0])
    episodes, steps = plain.split("), ")[1].split(" of ")[0], plain.split("episodes and ")[1].split(" steps")[0]
    assert f"peaks at {peak:.3f} A" in readme and f"in {steps} steps of {episodes} of the 20 episodes" in readme, plain
    assert f"holds {float(backoff.split('peak ')[1].split(' A')[0]):.3f} A" in readme, backoff


ORACLE_TABLES = [
    ([], "## A bound on what is achievable"),
    (["--preview-ms", "60", "--controllers", "lqr", "mpc", "mpc-matched"], "### With the preview the EMG delay"),
]


@pytest.mark.slow
def test_oracle_gap_prints_the_documented_tables():
    # Both settings at once, one process per core.
    runs = [
        subprocess.Popen([sys.executable, "experiments/oracle_gap.py", *arguments], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        for arguments, _ in ORACLE_TABLES
    ]
    outputs = [run.communicate(timeout=600)[0] for run in runs]
    assert [run.returncode for run in runs] == [0, 0]
    for output, (_, section) in zip(outputs, ORACLE_TABLES):
        page = (ROOT / "docs" / "mpc-vs-rl.md").read_text().split(section)[1]
        printed = output.splitlines()[2:]
        assert len(printed) == 4
        for line in printed:
            env_id, scenario, oracle = line.split()[:3]
            medians = [float(oracle)] + [float(m) for m in re.findall(r"(\S+) \[\s*\S+,\s*\S+\]", line)]  # "median [min, max]"
            row = next(text for text in page.splitlines() if text.startswith(f"| {env_id}, {scenario} |"))
            documented = [float(cell.split()[0]) for cell in row.strip("|").split("|")[1:]]
            assert documented == pytest.approx(medians, rel=5e-3), (row, medians)
