"""One training run: its arguments (:class:`TrainArgs`, the ``train.py run`` command line), their checks, and :func:`train`.

Observations and rewards go through VecNormalize. Every ``eval_freq`` steps
the agent is scored by the project's own evaluator (NRMSE, constraint
violations) on fixed seeds and the best model is kept (the lowest NRMSE of those that kept every bound). The output folder gets
``model.zip`` + ``vecnormalize.pkl`` + ``vecnormalize.npz`` + ``model.json``
(the best evaluated agent, saved as one unit), the same with ``last_``,
``args.json`` (the resolved arguments), ``evaluations.csv`` and ``checkpoints/``.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from controllers.saved import check_agent, finish_save
from controllers.sb3 import ALGORITHMS, algorithm_class
from pam_envs.evaluation.runs import write_atomic
from training.callbacks import callbacks
from training.config import TrainArgs
from training.saving import checkpoint_buffer, save_model
from training.scoring import TRAINING_REFERENCE
from training.wrappers import FilteredActions
from training.zoo import hyperparameters, zoo_entry, zoo_file

__all__ = ["TrainArgs", "check", "limit_threads", "make_vec_env", "quiet", "request", "resume_run", "train"]


def check(args: TrainArgs) -> None:
    """Refuse a request that cannot run, before anything is created or trained.

    Parameters
    ----------
    args : TrainArgs

    Raises
    ------
    ValueError
        For an unknown env or algorithm, a value out of its range, an output
        folder that already holds a run (without ``--overwrite`` or ``--resume``) or cannot be
        written, or ``--tensorboard`` without tensorboard installed; the message names the value and the fix.
    """
    known = sorted(env_id for env_id in gym.registry if env_id in zoo_file("sac"))
    if args.env not in gym.registry:
        raise ValueError(f"unknown env {args.env!r}; pam_envs registers {known}")
    if args.algo not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {args.algo!r}; valid are {list(ALGORITHMS)}")
    if args.algo.startswith("sbx-") and importlib.util.find_spec("sbx") is None:
        raise ValueError(
            f'--algo {args.algo} trains with SBX (Stable-Baselines3 on JAX): pip install "pam-envs[jax]", '
            f"or --algo {args.algo.removeprefix('sbx-')} for SB3's"
        )
    if args.timesteps is not None and args.timesteps < 1:
        raise ValueError(f"--timesteps must be at least 1 env step, got {args.timesteps} (leave it out for the default budget)")
    for name, value, least in [
        ("n-envs", args.n_envs, 1),
        ("preview", args.preview, 1),
        ("eval-freq", args.eval_freq, 0),
        ("checkpoint-freq", args.checkpoint_freq, 0),
        ("seed", args.seed, 0),  # Gymnasium's seeds are >= 0
        ("threads", args.threads, 0),
    ]:
        if value < least:
            raise ValueError(f"--{name} must be at least {least}, got {value}")
    if args.batched and (args.subprocess or args.safety_filter):
        which = "--subprocess" if args.subprocess else "--safety-filter"
        raise ValueError(f"--batched steps the envs as one native batch, which {which} cannot wrap; leave one of them out")
    if not 0.0 <= args.plateau < 1.0:
        raise ValueError(f"--plateau must be a fraction in [0, 1), e.g. 0.05, got {args.plateau}")
    if args.plateau and not args.eval_freq:
        raise ValueError("--plateau stops on the evaluations' NRMSE; give an --eval-freq above 0 too")
    if args.rate_weight is not None and not (math.isfinite(args.rate_weight) and args.rate_weight >= 0):
        raise ValueError(f"--rate-weight must be a finite weight >= 0 (the env's default is 0.01), got {args.rate_weight}")
    if not 0.0 <= args.spread < 1.0:
        raise ValueError(f"--spread must be in [0, 1), got {args.spread}")
    if args.resume_without_buffer and not args.resume:
        raise ValueError("--resume-without-buffer goes with --resume CHECKPOINT; give that too, or leave it out")
    hyperparameters(args.env, args.algo, args.hyperparameters)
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
            raise OSError(f"{ancestor} is a file")
        os.rmdir(tempfile.mkdtemp(dir=ancestor, prefix=".train-probe-"))
    except OSError as err:
        raise ValueError(f"cannot write the run to {folder}: {err.strerror or err}; choose another --output") from None


def make_vec_env(args: TrainArgs) -> Any:
    """The run's training envs: ``n_envs`` of ``--env`` on :data:`~training.scoring.TRAINING_REFERENCE`, seeded, maybe filtered or batched.

    Parameters
    ----------
    args : TrainArgs

    Returns
    -------
    VecEnv
    """
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    options = {"reference": TRAINING_REFERENCE, "reference_preview": args.preview, "parameter_spread": args.spread}
    if args.rate_weight is not None:
        options["rate_weight"] = args.rate_weight
    if args.batched:
        from pam_envs.sb3_vec import SB3VecEnv

        batched = SB3VecEnv(args.env, args.n_envs, **options)
        batched.seed(args.seed)
        return batched
    # The module-qualified id: SubprocVecEnv's workers start fresh (forkserver) and register the ids by importing it.
    return sb3_make_vec_env(
        args.env if ":" in args.env else f"pam_envs:{args.env}",
        n_envs=args.n_envs,
        seed=args.seed,
        env_kwargs=options,
        vec_env_cls=SubprocVecEnv if args.subprocess else DummyVecEnv,
        wrapper_class=FilteredActions if args.safety_filter else None,
    )


def resume_run(checkpoint: Path) -> tuple[TrainArgs, Path]:
    """The arguments of the run a checkpoint belongs to (``<run>/checkpoints/model_<n>_steps.zip``).

    Parameters
    ----------
    checkpoint : Path

    Returns
    -------
    args : TrainArgs
    folder : Path

    Raises
    ------
    FileNotFoundError
        For a checkpoint that does not exist.
    """
    if not checkpoint.is_file():
        raise FileNotFoundError(f"no checkpoint at {checkpoint}")
    folder = checkpoint.parent.parent
    saved = json.loads((folder / "args.json").read_text())
    return TrainArgs.from_saved(saved), folder


def limit_threads(threads: int) -> None:
    """Cap torch's and the BLAS libraries' threads in this process (and, through the environment, in its children).

    Parameters
    ----------
    threads : int
        Threads per library; 0 leaves the defaults.
    """
    if threads < 1:
        return
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    threadpool_limits(limits=threads)
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[variable] = str(threads)  # SubprocVecEnv workers and Tune trials started from here
    flags = os.environ.get("XLA_FLAGS", "")
    if threads == 1 and "xla_cpu_multi_thread_eigen" not in flags:
        # SBX's JAX: read when JAX starts its CPU backend (before an sbx model is built here, not if one ran before).
        os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1".strip()


def request(args: TrainArgs) -> TrainArgs:
    """The arguments a run will use, checked: a resumed run's own (its ``args.json``) with this budget, resolved.

    Parameters
    ----------
    args : TrainArgs

    Returns
    -------
    TrainArgs

    Raises
    ------
    ValueError, FileNotFoundError
        As :func:`check`, or for a checkpoint that does not exist.
    """
    if args.resume:
        checkpoint = Path(args.resume)
        saved, _ = resume_run(checkpoint)
        if saved.algo != "ppo" and not checkpoint_buffer(checkpoint).is_file() and not args.resume_without_buffer:
            raise ValueError(
                f"--resume {checkpoint}: its replay buffer {checkpoint_buffer(checkpoint).name} is missing (a save that was "
                f"killed, or removed); {saved.algo.upper()} would go on from an empty buffer. Resume from an earlier "
                "checkpoint, or pass --resume-without-buffer to go on without it"
            )
        timesteps = saved.timesteps if args.timesteps is None else args.timesteps
        args = replace(
            saved,
            resume=str(checkpoint),
            timesteps=timesteps,
            progress=args.progress,
            threads=args.threads,
            plateau=args.plateau or saved.plateau,
            resume_without_buffer=args.resume_without_buffer,
        )
    check(args)
    return args.resolved()


def quiet(model: Any) -> None:
    """Give ``model`` a logger that writes nothing, so that ``learn()`` leaves no empty ``SB3-<date>`` folder in the
    temporary directory (Stable-Baselines3 makes one per call when no logger is set; the run's own files are its
    ``evaluations.csv`` and checkpoints)."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))


def train(args: TrainArgs, evaluated: Callable[[int, float], bool] | None = None) -> Path:
    """Train with arguments :func:`request` has checked and resolved; return the output folder.

    Parameters
    ----------
    args : TrainArgs
    evaluated : callable, optional
        ``evaluated(steps, best_nrmse_pct)`` after each periodic evaluation; False stops the run there (a search's
        pruner).

    Returns
    -------
    Path
    """
    from stable_baselines3.common.vec_env import VecNormalize

    limit_threads(args.threads)
    folder = Path(args.output)  # type: ignore[arg-type]
    folder.mkdir(parents=True, exist_ok=True)
    for prefix in ("", "last_"):
        finish_save(folder, prefix)  # a save a kill interrupted: completed, or dropped if it had not counted yet
    if not args.resume:  # a new run (--overwrite): the replaced run's evaluations are not this one's
        (folder / "evaluations.csv").unlink(missing_ok=True)
    write_atomic(folder / "args.json", json.dumps(asdict(args), indent=1))
    venv = make_vec_env(args)
    algorithm = algorithm_class(args.algo)
    tensorboard = str(folder / "tensorboard") if args.tensorboard else None
    if args.resume:
        checkpoint = Path(args.resume)
        steps = checkpoint.stem.removeprefix("model_").removesuffix("_steps")
        venv = VecNormalize.load(str(checkpoint.parent / f"model_vecnormalize_{steps}_steps.pkl"), venv)
        model: Any = algorithm.load(checkpoint, env=venv, device="cpu", tensorboard_log=tensorboard)
        buffer = checkpoint_buffer(checkpoint)
        if buffer.is_file():
            model.load_replay_buffer(buffer)
        elif args.algo != "ppo":
            print(f"resuming {checkpoint} without its replay buffer (--resume-without-buffer): it starts empty", file=sys.stderr)
        remaining = max(0, int(args.timesteps or 0) - model.num_timesteps)
    else:
        options = hyperparameters(args.env, args.algo, args.hyperparameters)
        entry = zoo_entry(args.env, args.algo)
        # The zoo's normalization: its `normalize` entry (a dict, or true for VecNormalize's defaults), with the
        # algorithm's discount for the returns it scales, as the zoo adds; none without the entry (an identity here).
        normalize = entry.get("normalize", {"norm_obs": False, "norm_reward": False})
        normalize = {} if normalize is True else normalize
        venv = VecNormalize(venv, **{**normalize, **({"gamma": options["gamma"]} if "gamma" in options else {})})
        if entry.get("noise_type") == "normal":
            from stable_baselines3.common.noise import NormalActionNoise

            n = int(np.prod(venv.action_space.shape or (1,)))
            options["action_noise"] = NormalActionNoise(np.zeros(n), float(entry["noise_std"]) * np.ones(n))
        model = algorithm("MlpPolicy", venv, seed=args.seed, device="cpu", verbose=0, tensorboard_log=tensorboard, **options)
        remaining = int(args.timesteps or 0)
    if tensorboard is None:
        quiet(model)
    hooks = callbacks(args, folder, evaluated)
    model.learn(
        total_timesteps=remaining,
        callback=hooks,
        progress_bar=args.progress,
        reset_num_timesteps=not args.resume,
    )
    normalizer = model.get_vec_normalize_env()
    kept = hooks[0]
    stopped = {} if kept.plateau is None else {"plateau_gain": round(kept.plateau, 6)}
    save_model(model, normalizer, folder, "last_", {"timesteps": model.num_timesteps, **stopped})
    if kept.saved or (args.resume and (folder / "model.zip").exists()):
        best = check_agent(folder) or {}
        what = (
            f"the best agent ({best.get('timesteps', '?')} steps, evaluation NRMSE {best.get('nrmse_pct', float('nan')):.2f} %)"
        )
    else:
        # Never evaluated better (or never evaluated): the last model is the best known.
        save_model(model, normalizer, folder, "", {"timesteps": model.num_timesteps})
        what = f"the last agent as the best ({model.num_timesteps} steps, not evaluated better)"
    venv.close()
    end = "at its plateau, " if stopped else ""
    print(f"saved {what} as {folder}/model.zip, and the last ({end}{model.num_timesteps} steps) as {folder}/last_model.zip")
    return folder
