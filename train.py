"""Train a Stable-Baselines3 agent (PPO, SAC, TD3) on a pam_envs env.

    python train.py --env PAM-v0 --algo sac
    python train.py --env DCMotor-v0 --algo sac --timesteps 200000 --n-envs 4 --output agents/DCMotor-v0/sac
    python train.py --resume runs/PAM-v0-sac-0/checkpoints/model_50000_steps.zip
    python train.py --env DCMotor-v0 --algo sac --safety-filter   # the safety filter in the loop

Observations and rewards go through VecNormalize. Every ``--eval-freq`` steps
the agent is scored by the project's own evaluator (NRMSE, constraint
violations) on fixed seeds and the best model is kept. The output folder gets
``model.zip`` + ``vecnormalize.pkl`` (the best evaluated agent; what
``SB3Policy.load`` and ``evaluate.py sb3:PATH`` read), ``last_model.zip`` +
``last_vecnormalize.pkl``, ``args.json`` (the resolved arguments),
``evaluations.csv`` and ``checkpoints/``.
"""

from __future__ import annotations

import csv
import json
import shutil
import sys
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
from controllers.sb3 import ALGORITHMS, SB3Policy, algorithm_class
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
    """training budget [env steps]; 100k per env by default"""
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
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback

    class ProjectEvaluation(BaseCallback):
        """Score with the project's evaluator every ``eval_freq`` steps; keep the best model."""

        def __init__(self) -> None:
            super().__init__()
            self.best = np.inf
            self.next_at = args.eval_freq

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
                self.model.save(folder / "model.zip")
                normalizer.save(folder / "vecnormalize.pkl")
            print(
                f"[{self.num_timesteps} steps] eval NRMSE {metrics['nrmse_pct']:.2f} % (best {self.best:.2f} %), violating {100 * metrics['violation_fraction']:.2f} % of steps",
                file=sys.stderr,
            )

    started = time.perf_counter()
    out: list[Any] = [ProjectEvaluation()]
    if args.checkpoint_freq:
        out.append(
            CheckpointCallback(
                save_freq=max(1, args.checkpoint_freq // args.n_envs),
                save_path=str(folder / "checkpoints"),
                name_prefix="model",
                save_vecnormalize=True,
                save_replay_buffer=args.algo != "ppo",
            )
        )
    return out


def resume_run(checkpoint: Path) -> tuple[TrainArgs, Path]:
    """The arguments of the run a checkpoint belongs to (``<run>/checkpoints/model_<n>_steps.zip``)."""
    if not checkpoint.is_file():
        raise FileNotFoundError(f"no checkpoint at {checkpoint}")
    folder = checkpoint.parent.parent
    saved = json.loads((folder / "args.json").read_text())
    return TrainArgs(**{k: v for k, v in saved.items() if k in {f.name for f in fields(TrainArgs)}}), folder


def main(argv: TrainArgs | Sequence[str] | None = None) -> Path:
    """Train; return the output folder."""
    from stable_baselines3.common.vec_env import VecNormalize

    args = argv if isinstance(argv, TrainArgs) else parse_args(argv)
    if args.resume:
        checkpoint = Path(args.resume)
        saved, folder = resume_run(checkpoint)
        args = replace(saved, resume=str(checkpoint), timesteps=args.timesteps or saved.timesteps, progress=args.progress)
    if args.algo not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {args.algo!r}; valid are {list(ALGORITHMS)}")
    args = args.resolved()
    folder = Path(args.output)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "args.json").write_text(json.dumps(asdict(args), indent=1))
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
    model.learn(
        total_timesteps=remaining,
        callback=callbacks(args, folder),
        progress_bar=args.progress,
        reset_num_timesteps=not args.resume,
    )
    model.save(folder / "last_model.zip")
    model.get_vec_normalize_env().save(folder / "last_vecnormalize.pkl")
    if not (folder / "model.zip").exists():  # never evaluated: the last model is the best known
        shutil.copy(folder / "last_model.zip", folder / "model.zip")
        shutil.copy(folder / "last_vecnormalize.pkl", folder / "vecnormalize.pkl")
    venv.close()
    print(f"saved {folder}/model.zip ({model.num_timesteps} steps)")
    return folder


if __name__ == "__main__":
    main()
