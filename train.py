"""Train a Stable-Baselines3 agent (PPO, SAC, TD3) on a pam_envs env.

    python train.py --env PAM-v0 --algo sac
    python train.py --env DCMotor-v0 --algo sac --timesteps 200000 --n-envs 4 --output agents/DCMotor-v0/sac --overwrite
    python train.py --resume runs/PAM-v0-sac-0/checkpoints/model_50000_steps.zip
    python train.py --env DCMotor-v0 --algo sac --safety-filter   # the safety filter in the loop

Observations and rewards go through VecNormalize. Every ``--eval-freq`` steps
the agent is scored by the project's own evaluator (NRMSE, constraint
violations) on fixed seeds and the best model is kept. The output folder gets
``model.zip`` + ``vecnormalize.pkl`` + ``vecnormalize.npz`` (the best evaluated agent;
``SB3Policy.load`` and ``evaluate.py sb3:PATH`` read the ``.npz``, plain arrays, when present), ``last_model.zip`` +
``last_vecnormalize.pkl`` + ``last_vecnormalize.npz``, ``args.json`` (the resolved arguments),
``evaluations.csv`` and ``checkpoints/``.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import tyro

import pam_envs  # noqa: F401  (registers the ids)
from controllers.mpc.safety import FilteredActions, SafetyFilter
from controllers.sb3 import ALGORITHMS, ObservationStats, SB3Policy, algorithm_class
from pam_envs.evaluation import rollout, score, worst_violation

HYPERPARAMETERS: dict[str, dict[str, Any]] = {
    # One row per algorithm, shared by both envs; `timesteps` per env below.
    "ppo": {
        "n_steps": 1024,
        "batch_size": 256,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "learning_rate": 3e-4,
        "ent_coef": 0.0,
        "policy_kwargs": {"net_arch": [64, 64]},
    },
    "sac": {
        "buffer_size": 200_000,
        "batch_size": 256,
        "gamma": 0.98,
        "learning_rate": 1e-3,
        "learning_starts": 2000,
        "tau": 0.02,
        "train_freq": 1,
        "gradient_steps": 1,
        "policy_kwargs": {"net_arch": [64, 64]},
    },
    "td3": {
        "buffer_size": 200_000,
        "batch_size": 256,
        "gamma": 0.98,
        "learning_rate": 1e-3,
        "learning_starts": 2000,
        "train_freq": 1,
        "gradient_steps": 1,
        "policy_kwargs": {"net_arch": [64, 64]},
    },
}
TIMESTEPS = {"PAM-v0": 100_000, "PAMNonlinear-v0": 100_000, "DCMotor-v0": 100_000}
"""Default training budget per env [env steps]."""
EVAL_SEEDS = (10_000, 10_001, 10_002)
"""Seeds of the periodic evaluation episodes (never used by evaluate.py's defaults)."""


@dataclass(frozen=True)
class TrainArgs:
    """Train a Stable-Baselines3 agent on a pam_envs env."""

    env: str = "PAM-v0"
    """env id"""
    algo: str = "sac"
    """algorithm: ppo, sac or td3"""
    timesteps: int | None = None
    """training budget [env steps], at least 1; 100k per env by default"""
    n_envs: int = 1
    """parallel training envs"""
    subprocess: bool = False
    """SubprocVecEnv instead of DummyVecEnv"""
    seed: int = 0
    """seed of the agent and the training envs"""
    preview: int = 1
    """reference preview P in the observation (give evaluate.py the same)"""
    spread: float = 0.0
    """domain randomization: parameter_spread of the training envs' simulated plant"""
    output: str | None = None
    """output folder (default: runs/<env>-<algo>-<seed>)"""
    eval_freq: int = 10_000
    """evaluate every this many env steps (0: never)"""
    checkpoint_freq: int = 50_000
    """checkpoint every this many env steps (0: never)"""
    tensorboard: bool = False
    """log to TensorBoard in <output>/tensorboard (needs tensorboard)"""
    resume: str | None = None
    """continue from a checkpoint zip (its run's args.json supplies the rest)"""
    progress: bool = True
    """show SB3's progress bar"""
    safety_filter: bool = False
    """train with the predictive safety filter in the loop (the agent learns on filtered actions; evaluations filter too)"""
    overwrite: bool = False
    """train into an output folder that already holds a run (its agent is replaced)"""

    def resolved(self) -> TrainArgs:
        """These arguments with the budget and the output folder filled in."""
        return replace(
            self,
            timesteps=self.timesteps or TIMESTEPS.get(self.env, 100_000),
            output=self.output or f"runs/{self.env}-{self.algo}-{self.seed}",
        )


def parse_args(argv: Sequence[str] | None = None) -> TrainArgs:
    """Command line -> :class:`TrainArgs` (one option per field)."""
    return tyro.cli(TrainArgs, args=argv, prog="train.py", description=__doc__)


def check(args: TrainArgs) -> None:
    """Refuse a request that cannot run, before anything is created or trained.

    Raises
    ------
    ValueError
        For an unknown env or algorithm, a value out of its range, an output
        folder that already holds a run (without ``--overwrite`` or ``--resume``) or cannot be
        written, or ``--tensorboard`` without tensorboard installed; the message names the value and the fix.
    """
    known = sorted(env_id for env_id in gym.registry if env_id in TIMESTEPS)
    if args.env not in gym.registry:
        raise ValueError(f"unknown env {args.env!r}; pam_envs registers {known}")
    if args.algo not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {args.algo!r}; valid are {list(ALGORITHMS)}")
    if args.timesteps is not None and args.timesteps < 1:
        raise ValueError(f"--timesteps must be at least 1 env step, got {args.timesteps} (leave it out for the default budget)")
    for name, value, least in [
        ("n-envs", args.n_envs, 1),
        ("preview", args.preview, 1),
        ("eval-freq", args.eval_freq, 0),
        ("checkpoint-freq", args.checkpoint_freq, 0),
        ("seed", args.seed, 0),  # Gymnasium's seeds are >= 0
    ]:
        if value < least:
            raise ValueError(f"--{name} must be at least {least}, got {value}")
    if not 0.0 <= args.spread < 1.0:
        raise ValueError(f"--spread must be in [0, 1), got {args.spread}")
    if args.tensorboard and importlib.util.find_spec("tensorboard") is None:
        raise ValueError(
            '--tensorboard needs the tensorboard package: `pip install "pam-envs[tensorboard]"` (or `pip install tensorboard`), '
            "or leave the option out"
        )
    folder = Path(args.resolved().output)  # type: ignore[arg-type]
    if not args.resume and not args.overwrite and any((folder / name).exists() for name in ("model.zip", "args.json")):
        raise ValueError(
            f"{folder} already holds a training run; pass --overwrite to replace it, --output for another folder, "
            f"or --resume {folder}/checkpoints/<checkpoint>.zip to continue it"
        )
    # Writable? Probed with a temporary folder in its nearest existing parent, removed at once: nothing stays behind.
    ancestor = next(p for p in (folder.absolute(), *folder.absolute().parents) if p.exists())
    try:
        if not ancestor.is_dir():
            raise NotADirectoryError(f"{ancestor} is a file")
        os.rmdir(tempfile.mkdtemp(dir=ancestor, prefix=".train-probe-"))
    except OSError as err:
        raise ValueError(f"cannot write the run to {folder}: {err.strerror or err}; choose another --output") from None


def save_atomic(save: Any, path: Path) -> None:
    """Write a file whole or not at all: ``save(temporary)`` beside it, then a rename over ``path``.

    A kill during a save then leaves the previous file (the best agent so far) intact.
    """
    temporary = path.with_name(f".{path.name}.partial")
    try:
        save(temporary)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def save_normalization(normalizer: Any, folder: Path, prefix: str) -> None:
    """``<prefix>vecnormalize.pkl`` (SB3's, to resume training) and ``<prefix>vecnormalize.npz`` (plain arrays, what evaluation reads)."""
    save_atomic(normalizer.save, folder / f"{prefix}vecnormalize.pkl")
    save_atomic(ObservationStats.of(normalizer).save, folder / f"{prefix}vecnormalize.npz")


def previous_best(folder: Path) -> float:
    """The best NRMSE % a run's ``evaluations.csv`` recorded (the agent in its ``model.zip``); inf without one."""
    path = folder / "evaluations.csv"
    if not path.is_file():
        return float(np.inf)
    with open(path, newline="") as stream:
        values = [float(row["nrmse_pct"]) for row in csv.DictReader(stream) if row.get("nrmse_pct")]
    return min(values, default=float(np.inf))


def make_vec_env(args: TrainArgs) -> Any:
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    return sb3_make_vec_env(
        args.env,
        n_envs=args.n_envs,
        seed=args.seed,
        env_kwargs={"reference_preview": args.preview, "parameter_spread": args.spread},
        vec_env_cls=SubprocVecEnv if args.subprocess else DummyVecEnv,
        wrapper_class=FilteredActions if args.safety_filter else None,
    )


def evaluate_agent(model: Any, normalizer: Any, args: TrainArgs) -> dict[str, float]:
    """The project's metrics of the current agent on :data:`EVAL_SEEDS`: mean NRMSE % and worst violating fraction."""
    env = gym.make(args.env, reference_preview=args.preview)
    policy: Any = SB3Policy(model, normalizer)
    if args.safety_filter:
        policy = SafetyFilter.from_env(env, policy, offset_free=True)
    scores = [score(rollout(env, policy, seed)) for seed in EVAL_SEEDS]
    violation = max((worst_violation(s) for s in scores), default=0.0)
    return {
        "nrmse_pct": float(np.mean([s["nrmse_pct"] for s in scores])),
        "violation_fraction": violation,
        "return": float(np.mean([s["return"] for s in scores])),
    }


def callbacks(args: TrainArgs, folder: Path) -> list[Any]:
    from stable_baselines3.common.callbacks import BaseCallback

    class ProjectEvaluation(BaseCallback):
        """Score with the project's evaluator every ``eval_freq`` steps; keep the best model."""

        def __init__(self) -> None:
            super().__init__()
            # A resumed run must beat the agent it already kept, not start over at infinity.
            self.best = previous_best(folder) if args.resume else float(np.inf)
            self.saved = False  # whether this run kept an agent of its own
            self.next_at = args.eval_freq

        def _on_training_start(self) -> None:
            # A resumed model starts past 0: its next evaluation is the next multiple of eval_freq, not every step.
            if args.eval_freq:
                self.next_at = (self.model.num_timesteps // args.eval_freq + 1) * args.eval_freq

        def _on_step(self) -> bool:
            if args.eval_freq and self.num_timesteps >= self.next_at:
                self.next_at += args.eval_freq
                self.evaluate()
            return True

        def evaluate(self) -> None:
            normalizer = self.model.get_vec_normalize_env()
            metrics = evaluate_agent(self.model, normalizer, args)
            for key, value in metrics.items():
                self.logger.record(f"eval/{key}", value)
            new = not (folder / "evaluations.csv").exists()
            with open(folder / "evaluations.csv", "a", newline="") as stream:
                writer = csv.DictWriter(stream, fieldnames=["timesteps", "seconds", *metrics])
                if new:
                    writer.writeheader()
                writer.writerow({"timesteps": self.num_timesteps, "seconds": round(time.perf_counter() - started, 1), **metrics})
            if metrics["nrmse_pct"] < self.best:
                self.best = metrics["nrmse_pct"]
                save_atomic(self.model.save, folder / "model.zip")
                save_normalization(normalizer, folder, "")
                self.saved = True
            print(
                f"[{self.num_timesteps} steps] eval NRMSE {metrics['nrmse_pct']:.2f} % (best {self.best:.2f} %), violating {100 * metrics['violation_fraction']:.2f} % of steps",
                file=sys.stderr,
            )

    class Checkpoints(BaseCallback):
        """SB3's CheckpointCallback's files (the names --resume reads), each written atomically."""

        def __init__(self, every: int) -> None:
            super().__init__()
            self.every, self.path = every, folder / "checkpoints"

        def _on_step(self) -> bool:
            if self.n_calls % self.every == 0:
                self.path.mkdir(parents=True, exist_ok=True)
                steps = self.num_timesteps
                save_atomic(self.model.save, self.path / f"model_{steps}_steps.zip")
                save_atomic(self.model.get_vec_normalize_env().save, self.path / f"model_vecnormalize_{steps}_steps.pkl")
                if args.algo != "ppo":
                    save_atomic(self.model.save_replay_buffer, self.path / f"model_replay_buffer_{steps}_steps.pkl")
            return True

    started = time.perf_counter()
    out: list[Any] = [ProjectEvaluation()]
    if args.checkpoint_freq:
        out.append(Checkpoints(max(1, args.checkpoint_freq // args.n_envs)))
    return out


def resume_run(checkpoint: Path) -> tuple[TrainArgs, Path]:
    """The arguments of the run a checkpoint belongs to (``<run>/checkpoints/model_<n>_steps.zip``)."""
    if not checkpoint.is_file():
        raise FileNotFoundError(f"no checkpoint at {checkpoint}")
    folder = checkpoint.parent.parent
    saved = json.loads((folder / "args.json").read_text())
    return TrainArgs(**{k: v for k, v in saved.items() if k in {f.name for f in fields(TrainArgs)}}), folder


def request(args: TrainArgs) -> TrainArgs:
    """The arguments a run will use, checked: a resumed run's own (its ``args.json``) with this budget, resolved.

    Raises
    ------
    ValueError, FileNotFoundError
        As :func:`check`, or for a checkpoint that does not exist.
    """
    if args.resume:
        checkpoint = Path(args.resume)
        saved, _ = resume_run(checkpoint)
        timesteps = saved.timesteps if args.timesteps is None else args.timesteps
        args = replace(saved, resume=str(checkpoint), timesteps=timesteps, progress=args.progress)
    check(args)
    return args.resolved()


def main(argv: TrainArgs | Sequence[str] | None = None) -> Path:
    """Check the request (:func:`request`), train; return the output folder."""
    return train(request(argv if isinstance(argv, TrainArgs) else parse_args(argv)))


def train(args: TrainArgs) -> Path:
    """Train with arguments :func:`request` has checked and resolved; return the output folder."""
    from stable_baselines3.common.vec_env import VecNormalize

    folder = Path(args.output)  # type: ignore[arg-type]
    folder.mkdir(parents=True, exist_ok=True)
    if not args.resume:  # a new run (--overwrite): the replaced run's evaluations are not this one's
        (folder / "evaluations.csv").unlink(missing_ok=True)
    save_atomic(lambda path: path.write_text(json.dumps(asdict(args), indent=1)), folder / "args.json")
    venv = make_vec_env(args)
    algorithm = algorithm_class(args.algo)
    tensorboard = str(folder / "tensorboard") if args.tensorboard else None
    if args.resume:
        checkpoint = Path(args.resume)
        steps = checkpoint.stem.removeprefix("model_").removesuffix("_steps")
        venv = VecNormalize.load(str(checkpoint.parent / f"model_vecnormalize_{steps}_steps.pkl"), venv)
        model = algorithm.load(checkpoint, env=venv, device="cpu", tensorboard_log=tensorboard)
        buffer = checkpoint.parent / f"model_replay_buffer_{steps}_steps.pkl"
        if buffer.is_file():
            model.load_replay_buffer(buffer)
        remaining = max(0, args.timesteps - model.num_timesteps)
    else:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=HYPERPARAMETERS[args.algo]["gamma"])
        options = dict(HYPERPARAMETERS[args.algo])
        if args.algo == "td3":
            from stable_baselines3.common.noise import NormalActionNoise

            n = venv.action_space.shape[0]
            options["action_noise"] = NormalActionNoise(np.zeros(n), 0.1 * np.ones(n))
        model = algorithm("MlpPolicy", venv, seed=args.seed, device="cpu", verbose=0, tensorboard_log=tensorboard, **options)
        remaining = args.timesteps
    hooks = callbacks(args, folder)
    model.learn(
        total_timesteps=remaining,
        callback=hooks,
        progress_bar=args.progress,
        reset_num_timesteps=not args.resume,
    )
    save_atomic(model.save, folder / "last_model.zip")
    save_normalization(model.get_vec_normalize_env(), folder, "last_")
    # Never evaluated better: the last model is the best known, unless a resumed run already kept one.
    if not hooks[0].saved and (not args.resume or not (folder / "model.zip").exists()):
        for name in ("model.zip", "vecnormalize.pkl", "vecnormalize.npz"):
            save_atomic(lambda path, name=name: shutil.copy(folder / f"last_{name}", path), folder / name)
    venv.close()
    print(f"saved {folder}/model.zip ({model.num_timesteps} steps)")
    return folder


def cli(argv: Sequence[str] | None = None) -> int:
    """``python train.py``: train and return 0, or print a bad request's error and return 2 before anything runs."""
    try:
        args = request(parse_args(argv))
    except (ValueError, FileNotFoundError) as err:
        print(f"train.py: error: {err}", file=sys.stderr)
        return 2
    train(args)
    return 0


if __name__ == "__main__":
    sys.exit(cli())
