"""A training run's SB3 callbacks: the project's periodic evaluation that keeps the best agent, and checkpoints written whole."""

from __future__ import annotations

import csv
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from pam_envs.evaluation.runs import save_atomic
from training import curves, scoring
from training.saving import previous_key, save_model, selection_key

if TYPE_CHECKING:
    from training.config import TrainArgs

__all__ = ["callbacks"]


def callbacks(args: TrainArgs, folder: Path, evaluated: Callable[[int, float], bool] | None = None) -> list[Any]:
    """The run's callbacks: the project's periodic evaluation (keeping the best agent) and, if asked for, checkpoints.

    Parameters
    ----------
    args : TrainArgs
        The checked, resolved run.
    folder : Path
        Its output folder.
    evaluated : callable, optional
        ``evaluated(steps, best_nrmse_pct)`` after each evaluation; training stops when it returns False (a
        search's pruner).

    Returns
    -------
    list
        ``[evaluation]`` or ``[evaluation, checkpoints]`` (SB3 callbacks); the evaluation's ``saved`` says whether
        it kept an agent.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class ProjectEvaluation(BaseCallback):
        """Score with the project's evaluator every ``eval_freq`` steps; keep the best model."""

        def __init__(self) -> None:
            super().__init__()
            # A resumed run must beat the agent it already kept, not start over at infinity.
            self.kept = previous_key(folder) if args.resume else (True, float(np.inf))
            self.saved = False  # whether this run kept an agent of its own
            self.saved_at = 0  # and at how many steps
            self.next_at = args.eval_freq
            # The evaluations so far, for the plateau rule: a resumed run's earlier ones count.
            done = folder / "evaluations.csv"
            steps, nrmse, _ = curves.read_curve(folder) if args.resume and done.is_file() else ((), (), ())
            self.history: tuple[list[float], list[float]] = (list(steps), list(nrmse))
            self.plateau: float | None = None  # the last quarter's gain when the plateau rule stopped the run

        @property
        def best(self) -> float:
            """The kept agent's NRMSE %."""
            return self.kept[1]

        def _on_training_start(self) -> None:
            # A resumed model starts past 0: its next evaluation is the next multiple of eval_freq, not every step.
            if args.eval_freq:
                self.next_at = (self.model.num_timesteps // args.eval_freq + 1) * args.eval_freq
            # Resumed from an earlier checkpoint, the evaluations past it were another branch of the run.
            kept = [(t, e) for t, e in zip(*self.history) if t <= self.model.num_timesteps]
            self.history = ([t for t, _ in kept], [e for _, e in kept])

        def _on_step(self) -> bool:
            if args.eval_freq and self.num_timesteps >= self.next_at:
                self.next_at += args.eval_freq
                self.evaluate()
                gain = curves.plateau_gain(*self.history)
                if args.plateau and gain is not None and gain < args.plateau:
                    self.plateau = gain
                    print(
                        f"[{self.num_timesteps} steps] plateau: the best NRMSE improved {100 * gain:.1f} % over the last "
                        f"quarter of the steps (< {100 * args.plateau:g} %); training stops",
                        file=sys.stderr,
                    )
                    return False  # SB3 ends learn() here
                if evaluated is not None and not evaluated(self.num_timesteps, self.best):
                    return False
            return True

        def evaluate(self) -> None:
            normalizer = self.model.get_vec_normalize_env()
            metrics = scoring.evaluate_agent(self.model, normalizer, args)
            for key, value in metrics.items():
                self.logger.record(f"eval/{key}", value)
            # Written now, as SB3's EvalCallback does: off-policy algorithms dump every few episodes, and a record
            # made between dumps is overwritten by the next one or, at the end of training, never written.
            self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
            self.logger.dump(self.num_timesteps)
            ranked = selection_key(metrics)
            if ranked < self.kept:
                # Kept: the lowest NRMSE among the agents that kept every bound on the evaluation episodes (one
                # that violated only until one that did not comes). The model, its normalization and its score as
                # one unit: a resumed run is held to what was saved.
                save_model(self.model, normalizer, folder, "", {"timesteps": self.num_timesteps, **metrics})
                self.kept, self.saved, self.saved_at = ranked, True, self.num_timesteps
            self.history[0].append(self.num_timesteps)
            self.history[1].append(metrics["nrmse_pct"])
            new = not (folder / "evaluations.csv").exists()
            with open(folder / "evaluations.csv", "a", newline="") as stream:
                writer = csv.DictWriter(stream, fieldnames=["timesteps", "seconds", *metrics])
                if new:
                    writer.writeheader()
                writer.writerow({"timesteps": self.num_timesteps, "seconds": round(time.perf_counter() - started, 1), **metrics})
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
                steps, model = self.num_timesteps, cast(Any, self.model)  # SAC/TD3 (the buffer) or PPO
                # The model last: a checkpoint --resume can name has its buffer and normalization.
                if args.algo != "ppo":
                    save_atomic(self.path / f"model_replay_buffer_{steps}_steps.pkl", model.save_replay_buffer)
                save_atomic(self.path / f"model_vecnormalize_{steps}_steps.pkl", model.get_vec_normalize_env().save)
                save_atomic(self.path / f"model_{steps}_steps.zip", model.save)
            return True

    started = time.perf_counter()
    out: list[Any] = [ProjectEvaluation()]
    if args.checkpoint_freq:
        out.append(Checkpoints(max(1, args.checkpoint_freq // args.n_envs)))
    return out
