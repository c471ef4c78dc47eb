"""What an install brings: the light core loads no RL stack, the wheel carries the shipped files and the console
commands, and the installed package finds those files outside a clone."""

import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
import tomllib

import pam_envs.shipped as shipped

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SHIPPED_TREES = ("agents", "models", "hyperparams")


def tracked_shipped_files() -> set[str]:
    listed = subprocess.run(["git", "ls-files", *SHIPPED_TREES], cwd=ROOT, capture_output=True, text=True, check=True)
    return set(listed.stdout.split())


def test_the_wheel_lists_exactly_the_shipped_files_git_tracks():
    data_files = PYPROJECT["tool"]["setuptools"]["data-files"]
    listed = {file for files in data_files.values() for file in files}
    assert listed == tracked_shipped_files()
    # Each file goes to its own folder below share/pam-envs.
    assert all(
        all(f.rpartition("/")[0] == target.removeprefix("share/pam-envs/") for f in files) for target, files in data_files.items()
    )


def test_the_shipped_agents_stay_under_50_mb():
    """Issue 31's limit on the wheel's agents/ (a 256-wide PPO is 1.65 MB a seed: such groups are kept out)."""
    data_files = PYPROJECT["tool"]["setuptools"]["data-files"]
    agents = [f for files in data_files.values() for f in files if f.startswith("agents/")]
    assert sum((ROOT / f).stat().st_size for f in agents) < 50e6


def test_the_core_requires_no_rl_stack_and_the_extras_add_it():
    core = " ".join(PYPROJECT["project"]["dependencies"])
    assert "stable-baselines3" not in core and "torch" not in core and "ray" not in core
    extras = PYPROJECT["project"]["optional-dependencies"]
    assert any(r.startswith("stable-baselines3") for r in extras["rl"]) and any(r.startswith("torch") for r in extras["rl"])
    # The test extra pins nothing that moves a user's other packages (rl-zoo3 pins pillow < 12; Ray brings pandas).
    assert not any(r.startswith(("rl-zoo3", "ray", "tensorboard", "pam-envs")) for r in extras["test"])
    assert set(PYPROJECT["project"]["scripts"]) == {"pam-evaluate", "pam-train", "pam-fit-koopman"}


def test_importing_the_core_loads_no_torch_sb3_or_ray():
    code = (
        "import sys, gymnasium as gym, pam_envs, controllers, pam_envs.evaluation\n"
        "from controllers import LQRPolicy, MPCPolicy, PIDPolicy, SafetyFilter\n"
        "env = gym.make('PAM-v0'); obs, _ = env.reset(seed=0)\n"
        "for P in (LQRPolicy, MPCPolicy, PIDPolicy): P.from_env(env).predict(obs)\n"
        "print(sorted(m for m in ('torch', 'stable_baselines3', 'ray') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


def test_the_shipped_files_are_found_in_a_clone_in_a_chosen_folder_and_in_an_installed_copy(tmp_path, monkeypatch):
    monkeypatch.delenv(shipped.DATA_VARIABLE, raising=False)
    assert shipped.shipped_root() == ROOT
    monkeypatch.setenv(shipped.DATA_VARIABLE, str(tmp_path))
    assert shipped.shipped_root() == tmp_path
    monkeypatch.setenv(shipped.DATA_VARIABLE, str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match=r"PAM_ENVS_DATA=.*missing is no folder"):
        shipped.shipped_root()
    # An installed wheel: no checkout above the package, the files below the scheme's data path.
    monkeypatch.delenv(shipped.DATA_VARIABLE)
    site = tmp_path / "prefix" / "lib" / "site-packages" / "pam_envs"
    site.mkdir(parents=True)
    monkeypatch.setattr(shipped, "__file__", str(site / "shipped.py"))
    monkeypatch.setattr(sysconfig, "get_path", lambda name, scheme=None: str(tmp_path / ("user" if scheme else "prefix")))
    with pytest.raises(FileNotFoundError, match="reinstall pam-envs, or set PAM_ENVS_DATA"):
        shipped.shipped_root()
    (tmp_path / "prefix" / shipped.SHARE / "agents").mkdir(parents=True)
    assert shipped.shipped_root() == tmp_path / "prefix" / shipped.SHARE


def test_the_built_wheel_carries_the_shipped_files_and_the_commands(tmp_path):
    build = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(ROOT)]
    done = subprocess.run(build, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    (wheel,) = tmp_path.glob("pam_envs-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        data = {n.split("/data/share/pam-envs/", 1)[1] for n in names if "/data/share/pam-envs/" in n}
        (entry_points,) = [n for n in names if n.endswith("entry_points.txt")]
        scripts = archive.read(entry_points).decode()
    assert data == tracked_shipped_files()
    for line in (
        "pam-evaluate = pam_cli.evaluate:cli",
        "pam-train = pam_cli.train:cli",
        "pam-fit-koopman = pam_cli.fit_koopman:cli",
    ):
        assert line in scripts
    assert {"pam_cli/evaluate.py", "controllers/export/templates/mpc.c", "pam_envs/data/sample_emg.mat"} <= names


def test_the_console_commands_run_and_call_themselves_by_their_own_name(capsys):
    for command, script in (("pam-evaluate", "evaluate.py"), ("pam-train", "train.py"), ("pam-fit-koopman", None)):
        path = Path(sys.executable).parent / command
        assert path.is_file(), f"{command} is not installed: pip install -e . installs the console commands"
        installed = subprocess.run([str(path), "--help"], capture_output=True, text=True, timeout=120)
        assert installed.returncode == 0 and installed.stdout.startswith(f"usage: {command} "), installed.stderr[-500:]
        if script:  # the same program from a clone calls itself by the script's name
            module = __import__(script.removesuffix(".py"))
            with pytest.raises(SystemExit):
                module.parse_args(["--help"])
            assert capsys.readouterr().out.startswith(f"usage: {script} ")
