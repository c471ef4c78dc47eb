"""A training run's arguments, :class:`TrainArgs`: the ``train.py run`` command line, one field each with its help."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Annotated, Any

import tyro

from training.zoo import zoo_entry

__all__ = ["TrainArgs"]


@dataclass(frozen=True)
class TrainArgs:
    """Train a Stable-Baselines3 agent on a pam_envs env."""

    env: str = "PAM-v0"
    """env id"""
    algo: str = "sac"
    """algorithm: ppo, sac or td3 (Stable-Baselines3), or sbx-sac or sbx-tqc (SBX, on JAX: the jax extra; they read sac's hyperparameters)"""
    timesteps: int | None = None
    """training budget [env steps], at least 1; 100k per env by default"""
    n_envs: int = 1
    """parallel training envs"""
    subprocess: bool = False
    """SubprocVecEnv instead of DummyVecEnv"""
    batched: bool = False
    """the n-envs as one native batched env (pam_envs.sb3_vec.SB3VecEnv: one numpy step of all of them) instead of DummyVecEnv; SB3's n_steps stays per env"""
    seed: int = 0
    """seed of the agent and the training envs"""
    preview: int = 1
    """reference preview P in the observation (give evaluate.py the same)"""
    rate_weight: float | None = None
    """the reward's move weight (the env's rate_weight; its default 0.01 if not given): agents for the benchmark's trade-off fronts"""
    spread: float = 0.0
    """domain randomization: parameter_spread of the training envs' simulated plant"""
    output: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: runs/<env>-<algo>-<seed>)")] = None
    """output folder"""
    eval_freq: int = 10_000
    """evaluate every this many env steps (0: never)"""
    checkpoint_freq: int = 50_000
    """checkpoint every this many env steps (0: never)"""
    tensorboard: bool = False
    """log to TensorBoard in <output>/tensorboard (needs tensorboard)"""
    resume: str | None = None
    """continue from a checkpoint zip (its run's args.json supplies the rest)"""
    resume_without_buffer: bool = False
    """with --resume of SAC or TD3: continue although the checkpoint's replay buffer is missing (training restarts from an empty buffer)"""
    progress: bool = True
    """show SB3's progress bar"""
    threads: int = 1
    """torch and BLAS threads of this training process: one per process and a process per core (on these small nets more threads buy nothing: uncapped, a SAC run alone took the same wall time for 1.8x the CPU, python -m bench.train_threads); 0 keeps the libraries' defaults"""
    plateau: float = 0.0
    """stop at the plateau: once the best evaluation NRMSE has improved by less than this fraction over the last quarter of the steps (0.05 is the issue's rule; 0 never stops early); --timesteps is the cap"""
    safety_filter: bool = False
    """train with the predictive safety filter in the loop (the agent learns on filtered actions; evaluations filter too)"""
    overwrite: bool = False
    """train into an output folder that already holds a run (its agent is replaced)"""
    hyperparameters: str | None = None
    """JSON object of SB3 keyword arguments over the algorithm's table (net_width sets both hidden layers), e.g. '{"learning_rate": 3e-4}'"""

    @classmethod
    def from_saved(cls, saved: dict[str, Any]) -> TrainArgs:
        """Arguments saved as JSON (``args.json``, a Tune trial's config): lists back to tuples, unknown keys dropped.

        Parameters
        ----------
        saved : dict

        Returns
        -------
        TrainArgs
        """
        known = {f.name for f in fields(cls)}
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items() if k in known}
        return cls(**values)

    def resolved(self) -> TrainArgs:
        """These arguments with the budget and the output folder filled in.

        Returns
        -------
        TrainArgs
        """
        return replace(
            self,
            timesteps=self.timesteps or int(zoo_entry(self.env, self.algo)["n_timesteps"]),
            output=self.output or f"runs/{self.env}-{self.algo}-{self.seed}",
        )
