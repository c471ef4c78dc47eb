"""Train a Stable-Baselines3 agent (PPO, SAC, TD3) on a pam_envs env.

    python train.py --env PAM-v0 --algo sac
    python train.py --env DCMotor-v0 --algo sac --timesteps 200000 --n-envs 4 --output agents/DCMotor-v0/sac --overwrite
    python train.py --resume runs/PAM-v0-sac-0/checkpoints/model_50000_steps.zip
    python train.py --env DCMotor-v0 --algo sac --safety-filter   # the safety filter in the loop
    python train.py --env PAM-v0 --algo sac --seeds 0 1 2 --backend ray   # three seeds as Ray Tune trials, learning curves
    python train.py --env PAM-v0 --algo sac --search 20 --timesteps 30000 --backend ray   # Tune + Optuna search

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
import functools
import importlib.util
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import tyro
from numpy.typing import NDArray

import pam_envs  # noqa: F401  (registers the ids)
from controllers.mpc.safety import FilteredActions, SafetyFilter
from controllers.sb3 import ALGORITHMS, ObservationStats, SB3Policy, algorithm_class
from pam_envs.evaluation import rollout, score, worst_violation
from pam_envs.evaluation.metrics import t_interval
from pam_envs.evaluation.sweep import start_ray

HYPERPARAMETER_FILES = Path(__file__).resolve().parent / "hyperparams"
"""rl-zoo3 hyperparameter files, one per algorithm (``<algo>.yml``, an entry per env): the single source of the settings."""
ZOO_ONLY = ("n_timesteps", "policy", "normalize", "noise_type", "noise_std", "n_envs")
"""Keys of a zoo entry that are not SB3 keyword arguments (train.py reads them itself)."""


@functools.cache
def zoo_file(algo: str) -> dict[str, dict[str, Any]]:
    """The entries of ``hyperparams/<algo>.yml`` by env id (read once)."""
    import yaml

    path = HYPERPARAMETER_FILES / f"{algo}.yml"
    if not path.is_file():
        raise ValueError(f"no hyperparameter file {path} for --algo {algo}; valid algorithms are {list(ALGORITHMS)}")
    with open(path) as stream:
        return dict(yaml.safe_load(stream))


def zoo_entry(env: str, algo: str) -> dict[str, Any]:
    """The zoo entry of (env, algorithm), a deep copy.

    Raises
    ------
    ValueError
        If the file has no entry for the env.
    """
    entries = zoo_file(algo)
    if env not in entries:
        raise ValueError(f"{HYPERPARAMETER_FILES / f'{algo}.yml'} has no entry for {env}; it has {sorted(entries)}")
    return json.loads(json.dumps(entries[env]))


EVAL_SEEDS = (10_000, 10_001, 10_002)
"""Seeds of the periodic evaluation episodes (never used by evaluate.py's defaults)."""

TRAINING_REFERENCE = "emg-fresh"
"""The reference agents train and are periodically evaluated on: simulated EMG made afresh every episode.

The envs' default (``"emg"``) draws each episode from one 300 s pool per
process, the one ``evaluate.py`` scores on; training on it would show the
agent the very segments it is scored on.
"""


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
    seeds: tuple[int, ...] = ()
    """train one run per seed (--seeds 0 1 2), each in the folder --seed would give it (with --output: OUTPUT/seed-S), and draw their learning curves"""
    backend: str = "local"
    """with --seeds: local (one after another here) or ray (one Ray Tune trial per seed; pip install "pam-envs[ray]")"""
    address: str | None = None
    """with --backend ray: a running cluster (auto, or HOST:PORT); default: a local one of --workers CPUs"""
    workers: int = 2
    """with --backend ray and no --address: the local cluster's CPUs (trials at once)"""
    hyperparameters: str | None = None
    """JSON object of SB3 keyword arguments over the algorithm's table (net_width sets both hidden layers), e.g. '{"learning_rate": 3e-4}'"""
    curves: tuple[str, ...] = ()
    """draw, without training, the learning curves of these --seeds output folders (each holding seed-*/ runs): one figure per env, every algorithm on it, with MPC's and LQR's scores; into --output (default: beside the first)"""
    search: int = 0
    """with --backend ray: a hyperparameter search of this many trials (Ray Tune, Optuna's sampler), each a run of --timesteps on its own seed (SEARCH_SEEDS); writes search.csv and best.json"""

    @classmethod
    def from_saved(cls, saved: dict[str, Any]) -> TrainArgs:
        """Arguments saved as JSON (``args.json``, a Tune trial's config): lists back to tuples, unknown keys dropped."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items() if k in known})

    def resolved(self) -> TrainArgs:
        """These arguments with the budget and the output folder filled in."""
        return replace(
            self,
            timesteps=self.timesteps or int(zoo_entry(self.env, self.algo)["n_timesteps"]),
            output=self.output or f"runs/{self.env}-{self.algo}-{self.seed}",
        )


SEARCH_SEEDS = 1000
"""Trial i of a search trains with seed SEARCH_SEEDS + i (and evaluates on EVAL_SEEDS): none is an evaluation seed of evaluate.py."""
SEARCH_SPACE = {
    # gamma up to 0.999: its horizon 1 / (1 - gamma) must span the plant's slow mode, 77 steps on the DC motor
    # (1 ms steps) and 8 on the muscle (10 ms); 0.98, the hand-set value, sees 50.
    "sac": {
        "learning_rate": (1e-4, 3e-3),
        "gamma": [0.98, 0.99, 0.995, 0.999],
        "batch_size": [64, 128, 256],
        "net_width": [64, 128, 256],
    },
    "td3": {
        "learning_rate": (1e-4, 3e-3),
        "gamma": [0.98, 0.99, 0.995, 0.999],
        "batch_size": [64, 128, 256],
        "net_width": [64, 128, 256],
    },
    "ppo": {
        "learning_rate": (1e-4, 3e-3),
        "gamma": [0.98, 0.99, 0.995, 0.999],
        "n_steps": [256, 512, 1024],
        "net_width": [64, 128, 256],
    },
}
"""What a search varies per algorithm: (low, high) log-uniform, or a list to choose from."""


def hyperparameters(args: TrainArgs) -> dict[str, Any]:
    """The SB3 keyword arguments of a run: its zoo entry (``hyperparams/<algo>.yml``), with ``--hyperparameters`` over it.

    Raises
    ------
    ValueError
        For ``--hyperparameters`` that is not a JSON object, or an env the file has no entry for.
    """
    entry = zoo_entry(args.env, args.algo)
    options = {key: value for key, value in entry.items() if key not in ZOO_ONLY}
    if args.hyperparameters:
        try:
            given = json.loads(args.hyperparameters)
        except json.JSONDecodeError as err:
            raise ValueError(f"--hyperparameters must be a JSON object, got {args.hyperparameters!r} ({err.msg})") from None
        if not isinstance(given, dict):
            raise ValueError(f"--hyperparameters must be a JSON object, got {args.hyperparameters!r}")
        width = given.pop("net_width", None)
        if width is not None:
            options["policy_kwargs"] = {**options.get("policy_kwargs", {}), "net_arch": [int(width), int(width)]}
        options.update(given)
    return options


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
    known = sorted(env_id for env_id in gym.registry if env_id in zoo_file("sac"))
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
    hyperparameters(args)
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

    # The module-qualified id: SubprocVecEnv's workers start fresh (forkserver) and register the ids by importing it.
    return sb3_make_vec_env(
        args.env if ":" in args.env else f"pam_envs:{args.env}",
        n_envs=args.n_envs,
        seed=args.seed,
        env_kwargs={"reference": TRAINING_REFERENCE, "reference_preview": args.preview, "parameter_spread": args.spread},
        vec_env_cls=SubprocVecEnv if args.subprocess else DummyVecEnv,
        wrapper_class=FilteredActions if args.safety_filter else None,
    )


def evaluate_agent(model: Any, normalizer: Any, args: TrainArgs) -> dict[str, float]:
    """The project's metrics of the current agent on :data:`EVAL_SEEDS`: mean NRMSE % and worst violating fraction."""
    env = gym.make(args.env, reference=TRAINING_REFERENCE, reference_preview=args.preview)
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
            # Written now, as SB3's EvalCallback does: off-policy algorithms dump every few episodes, and a record
            # made between dumps is overwritten by the next one or, at the end of training, never written.
            self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
            self.logger.dump(self.num_timesteps)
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
    return TrainArgs.from_saved(saved), folder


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
        options = hyperparameters(args)
        entry = zoo_entry(args.env, args.algo)
        # The zoo's normalization: its `normalize` entry (a dict, or true for VecNormalize's defaults), with the
        # algorithm's discount for the returns it scales, as the zoo adds; none without the entry (an identity here).
        normalize = entry.get("normalize", {"norm_obs": False, "norm_reward": False})
        normalize = {} if normalize is True else normalize
        venv = VecNormalize(venv, **{**normalize, **({"gamma": options["gamma"]} if "gamma" in options else {})})
        if entry.get("noise_type") == "normal":
            from stable_baselines3.common.noise import NormalActionNoise

            n = venv.action_space.shape[0]
            options["action_noise"] = NormalActionNoise(np.zeros(n), float(entry["noise_std"]) * np.ones(n))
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


def seed_runs(args: TrainArgs) -> list[TrainArgs]:
    """The runs of ``--seeds``: one per seed, each as ``train.py --seed S`` (into OUTPUT/seed-S with --output), checked.

    Raises
    ------
    ValueError, FileNotFoundError
        As :func:`request`, for any of the seeds' runs, or for ``--seeds`` with ``--resume``, repeated seeds or a bad backend.
    """
    if args.backend not in ("local", "ray"):
        raise ValueError(f"--backend must be local or ray, got {args.backend!r}")
    if args.backend == "ray" and (importlib.util.find_spec("ray") is None or importlib.util.find_spec("ray.tune") is None):
        raise ValueError('--backend ray needs Ray Tune: `pip install "pam-envs[ray]"`')
    if args.resume:
        raise ValueError("--seeds starts new runs; resume each seed's run with its own --resume")
    if len(set(args.seeds)) != len(args.seeds):
        raise ValueError(f"--seeds must differ, got {list(args.seeds)}")
    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    runs = []
    for seed in args.seeds:
        output = None if args.output is None else str(Path(args.output) / f"seed-{seed}")
        single = replace(args, seed=seed, seeds=(), output=output, backend="local", address=None, workers=TrainArgs.workers)
        runs.append(request(replace(single, progress=args.progress and args.backend == "local")))
    return runs


def train_seeds(runs: Sequence[TrainArgs], backend: str = "local", address: str | None = None, workers: int = 2) -> list[Path]:
    """Train every run of :func:`seed_runs`, here one after another or as Ray Tune trials; return their folders."""
    if backend == "local":
        return [train(run) for run in runs]
    from ray import tune

    # Absolute folders: a Tune trial runs in its own working directory.
    runs = [replace(run, output=str(Path(run.output).absolute())) for run in runs]  # type: ignore[arg-type]
    results = _fit(
        _seed_trial, "seeds", {"args": tune.grid_search([asdict(run) for run in runs])}, address, workers, tune_config=None
    )
    failed = [str(error) for _, _, error in results if error is not None]
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(runs)} Tune trials failed; the first: {failed[0]}")
    return [Path(run.output) for run in runs]  # type: ignore[arg-type]


def _fit(
    trainable: Any, name: str, param_space: dict[str, Any], address: str | None, workers: int, tune_config: Any
) -> list[tuple[dict[str, Any], dict[str, Any], BaseException | None]]:
    """Run Tune trials of one CPU each on the cluster (:func:`~pam_envs.evaluation.sweep.start_ray`); their configs,
    last reported metrics and errors. Tune's own files go to a temporary folder, removed after."""
    import ray
    from ray import tune

    started = start_ray(address, workers)
    storage = Path(tempfile.mkdtemp(prefix="pam-envs-tune-"))
    try:
        tuner = tune.Tuner(
            tune.with_resources(trainable, {"cpu": 1}),
            param_space=param_space,
            tune_config=tune_config,
            run_config=tune.RunConfig(name=name, storage_path=str(storage), verbose=0),
        )
        return [(result.config, result.metrics or {}, result.error) for result in tuner.fit()]
    finally:
        shutil.rmtree(storage, ignore_errors=True)
        if started:
            ray.shutdown()


def train_and_report(args: TrainArgs, **extra: Any) -> None:
    """In a Tune trial: :func:`train` on ``args``, then report the run's best evaluated NRMSE (1e9 without one).

    Parameters
    ----------
    args : TrainArgs
        A checked, resolved run.
    **extra
        Further metrics to report beside ``best_nrmse_pct``.
    """
    from ray import tune

    best = previous_best(train(args))
    tune.report({"best_nrmse_pct": best if np.isfinite(best) else 1e9, **extra})


# Tune pickles a trial's function; the trials call into this file imported as a module in the worker
# (the driver may run it as __main__, whose functions would travel by value).
def _seed_trial(config: dict[str, Any]) -> None:
    """One trial of :func:`train_seeds`: a run's saved arguments trained."""
    import train as script

    script.train_and_report(script.TrainArgs.from_saved(config["args"]))


def search(args: TrainArgs) -> Path:
    """A hyperparameter search on Ray Tune with Optuna's sampler; writes ``search.csv`` and ``best.json``.

    Each trial trains a run of ``--timesteps`` with seed ``SEARCH_SEEDS + i`` into ``OUTPUT/trial-i`` and
    reports its best evaluated NRMSE (on ``EVAL_SEEDS``); Optuna minimizes it over :data:`SEARCH_SPACE`.

    Returns
    -------
    Path
        ``best.json``: the best trial's values, its NRMSE, and the search's budget and seeds.
    """
    from ray import tune
    from ray.tune.search.optuna import OptunaSearch

    base = args.resolved()
    root = Path(args.output or f"runs/{args.env}-{args.algo}-search").absolute()
    space = {
        name: tune.loguniform(*bounds) if isinstance(bounds, tuple) else tune.choice(bounds)
        for name, bounds in SEARCH_SPACE[args.algo].items()
    }
    template = replace(base, search=0, backend="local", address=None, progress=False, output=str(root))
    optuna = tune.TuneConfig(search_alg=OptunaSearch(seed=0), metric="best_nrmse_pct", mode="min", num_samples=args.search)
    results = _fit(_search_trial, "search", {**space, "base": asdict(template)}, args.address, args.workers, optuna)
    rows = [
        {"trial": metrics["trial"], **{name: config[name] for name in space}, "best_nrmse_pct": metrics["best_nrmse_pct"]}
        for config, metrics, error in results
        if error is None and "trial" in metrics
    ]
    if not rows:
        raise RuntimeError("every search trial failed")
    rows.sort(key=lambda row: row["trial"])
    with open(root / "search.csv", "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    best = min(rows, key=lambda row: row["best_nrmse_pct"])
    record = {
        "env": args.env,
        "algo": args.algo,
        "best": {name: best[name] for name in space},
        "best_nrmse_pct": best["best_nrmse_pct"],
        "trial": best["trial"],
        "trials": len(rows),
        "timesteps_per_trial": base.timesteps,
        "seeds": [SEARCH_SEEDS + row["trial"] for row in rows],
        "evaluation_seeds": list(EVAL_SEEDS),
        "space": {name: list(bounds) for name, bounds in SEARCH_SPACE[args.algo].items()},
        "use": f"python train.py --env {args.env} --algo {args.algo} --hyperparameters '{json.dumps({n: best[n] for n in space})}'",
    }
    save_atomic(lambda path: path.write_text(json.dumps(record, indent=1)), root / "best.json")
    return root / "best.json"


def _search_trial(config: dict[str, Any]) -> None:
    """One search trial: a run with the sampled hyperparameters on its own seed; reports its best NRMSE and number."""
    from ray import tune

    import train as script

    context = tune.get_context()
    # Tune numbers a run's trials 1, 2, ... in the trial folder's name: "<trainable>_<id>_<number>_<config>_<time>".
    trial = int(Path(context.get_trial_dir()).name.split(f"{context.get_trial_id()}_", 1)[1].split("_", 1)[0]) - 1
    args = script.TrainArgs.from_saved(config["base"])
    args = replace(
        args,
        seed=script.SEARCH_SEEDS + trial,
        output=str(Path(args.output) / f"trial-{trial}"),  # type: ignore[arg-type]
        hyperparameters=json.dumps({k: v for k, v in config.items() if k != "base"}),
    )
    script.train_and_report(args, trial=trial)


def baseline_scores(env: str, preview: int = 1) -> dict[str, dict[str, float]]:
    """MPC's and LQR's scores on the periodic evaluation's episodes (:data:`EVAL_SEEDS`), as :func:`evaluate_agent` scores an agent.

    Parameters
    ----------
    env : str
    preview : int
        The reference preview the agents see.

    Returns
    -------
    dict
        ``{"MPC": {"nrmse_pct": ..., "violation_fraction": ...}, "LQR": {...}}``.
    """
    from controllers.registry import make_policy

    made = gym.make(env, reference=TRAINING_REFERENCE, reference_preview=preview)
    out = {}
    for name, spec in (("MPC", "mpc"), ("LQR", "lqr")):
        scores = [score(rollout(made, make_policy(spec, made), seed)) for seed in EVAL_SEEDS]
        out[name] = {
            "nrmse_pct": float(np.mean([s["nrmse_pct"] for s in scores])),
            "violation_fraction": max(worst_violation(s) for s in scores),
        }
    return out


def read_curve(folder: Path) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """A run's periodic evaluations (``evaluations.csv``): env steps, NRMSE %, worst violation fraction."""
    with open(folder / "evaluations.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    return tuple(np.array([float(r[key]) for r in rows]) for key in ("timesteps", "nrmse_pct", "violation_fraction"))  # type: ignore[return-value]


def learning_curves(
    groups: Mapping[str, Sequence[Path]], path: Path, title: str, baselines: Mapping[str, Mapping[str, float]] | None = None
) -> Path:
    """Learning curves of runs grouped by algorithm: NRMSE and violations against env steps, with MPC's and LQR's lines.

    Each group's runs (one per training seed) are drawn thin, their mean
    thick with its 95 % t interval across the seeds shaded, over the
    evaluations all of them reached.

    Parameters
    ----------
    groups : mapping of str to sequence of Path
        Label (``"SAC"``) -> run folders (one per training seed).
    path : Path
        The PNG to write.
    title : str
    baselines : mapping, optional
        :func:`baseline_scores`: horizontal lines.

    Returns
    -------
    Path
    """
    from matplotlib.figure import Figure

    from pam_envs.evaluation.plots import save_figure

    figure = Figure(figsize=(9, 6.5), layout="constrained")
    axes = figure.subplots(2, 1, sharex=True)
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:purple"]
    tops = [0.0, 0.0]  # the runs' and the baselines' largest values: a wide interval of few seeds is cut at the top
    for (label, folders), color in zip(groups.items(), colors * 4):
        curves = [read_curve(folder) for folder in folders]
        tops = [
            max([tops[0], *(float(c[1].max()) for c in curves if c[1].size)]),
            max([tops[1], *(100 * float(c[2].max()) for c in curves if c[2].size)]),
        ]
        common = min((len(steps) for steps, _, _ in curves), default=0)
        for steps, nrmse, violation in curves:
            axes[0].plot(steps, nrmse, color=color, linewidth=0.8, alpha=0.35)
            axes[1].plot(steps, 100 * violation, color=color, linewidth=0.8, alpha=0.35)
        aligned = common and all(np.array_equal(c[0][:common], curves[0][0][:common]) for c in curves)
        if aligned:
            steps = curves[0][0][:common]
            for ax, index, scale in ((axes[0], 1, 1.0), (axes[1], 2, 100.0)):
                stacked = scale * np.stack([c[index][:common] for c in curves])
                low, high = t_interval(stacked)
                ax.plot(steps, stacked.mean(axis=0), color=color, linewidth=2, label=f"{label}: mean of {len(curves)} seeds")
                if len(curves) > 1:
                    ax.fill_between(steps, low, high, color=color, alpha=0.2, label=f"{label}: 95 % interval")
    for (name, scores), style in zip((baselines or {}).items(), ("-", "--")):
        axes[0].axhline(scores["nrmse_pct"], color="black", linestyle=style, linewidth=1.2, label=name)
        axes[1].axhline(100 * scores["violation_fraction"], color="black", linestyle=style, linewidth=1.2, label=name)
    for ax, top, key, scale in ((axes[0], tops[0], "nrmse_pct", 1.0), (axes[1], tops[1], "violation_fraction", 100.0)):
        top = max([top, *(scale * scores[key] for scores in (baselines or {}).values())])
        ax.set_ylim(0.0, 1.15 * top if top > 0 else 1.0)
    # NRMSE over more than a decade (an algorithm far from MPC's line): a log axis keeps the close ones readable.
    least = min([*(scores["nrmse_pct"] for scores in (baselines or {}).values()), tops[0]], default=0.0)
    if least > 0 and tops[0] / least > 20:
        axes[0].set_yscale("log")
        axes[0].set_ylim(0.5 * least, 1.5 * tops[0])
    axes[0].set_ylabel("evaluation NRMSE [%]")
    axes[1].set_ylabel("steps violating a bound [%]\n(worst evaluation episode)")
    axes[1].set_xlabel("training steps [env steps]")
    axes[0].set_title(title)
    for ax in axes:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    save_figure(figure, path)
    return path


def draw_curves(groups: Sequence[str], output: str | None = None) -> list[Path]:
    """``--curves``: one learning-curve figure per env over the runs of several ``--seeds`` folders.

    Parameters
    ----------
    groups : sequence of str
        ``--seeds`` output folders, each holding ``seed-*/`` runs of one env and algorithm.
    output : str, optional
        Where the figures go (default: the first folder's parent).

    Returns
    -------
    list of Path
        ``learning_curves_<env>.png`` per env.

    Raises
    ------
    ValueError
        For a folder without ``seed-*/`` runs that have evaluations.
    """
    by_env: dict[tuple[str, int], dict[str, list[Path]]] = {}
    for group in groups:
        runs = sorted(path.parent for path in Path(group).glob("seed-*/evaluations.csv"))
        if not runs:
            raise ValueError(f"{group} holds no seed-*/evaluations.csv; give train.py --seeds output folders")
        saved = [json.loads((run / "args.json").read_text()) for run in runs]
        for run, args in zip(runs, saved):
            key = (args["env"], int(args.get("preview", 1)))
            by_env.setdefault(key, {}).setdefault(args["algo"].upper(), []).append(run)
    folder = Path(output) if output else Path(groups[0]).absolute().parent
    folder.mkdir(parents=True, exist_ok=True)
    figures = []
    for (env, preview), algorithms in sorted(by_env.items()):
        seeds = ", ".join(f"{name} {len(runs)}" for name, runs in algorithms.items())
        title = f"{env}: {seeds} training seeds, each evaluated on {len(EVAL_SEEDS)} fixed episodes"
        figures.append(learning_curves(algorithms, folder / f"learning_curves_{env}.png", title, baseline_scores(env, preview)))
    return figures


def cli(argv: Sequence[str] | None = None) -> int:
    """``python train.py``: train and return 0, or print a bad request's error and return 2 before anything runs."""
    try:
        parsed = parse_args(argv)
        if parsed.curves:
            for figure in draw_curves(parsed.curves, parsed.output):
                print(f"learning curves in {figure}")
            return 0
        if parsed.search:
            if parsed.backend != "ray" or parsed.seeds or parsed.search < 1:
                raise ValueError("--search N (N >= 1) runs on Ray Tune: give --backend ray, and no --seeds")
            if importlib.util.find_spec("ray") is None or importlib.util.find_spec("optuna") is None:
                raise ValueError('--search needs Ray Tune and Optuna: `pip install "pam-envs[ray]"`')
            check(replace(parsed, search=0, output=parsed.output or f"runs/{parsed.env}-{parsed.algo}-search"))
            runs = []
        elif not parsed.seeds and (parsed.backend != "local" or parsed.address is not None):
            raise ValueError("--backend and --address run the seeds of --seeds (or a --search); give them too")
        else:
            runs = seed_runs(parsed) if parsed.seeds else [request(parsed)]
    except (ValueError, FileNotFoundError) as err:
        print(f"train.py: error: {err}", file=sys.stderr)
        return 2
    if parsed.search:
        print(f"best hyperparameters in {search(parsed)}")
        return 0
    if not parsed.seeds:
        train(runs[0])
        return 0
    folders = train_seeds(runs, parsed.backend, parsed.address, parsed.workers)
    if not all((folder / "evaluations.csv").is_file() for folder in folders):
        print("no learning curves: the runs have no evaluations (--eval-freq 0, or shorter than it)", file=sys.stderr)
        return 0
    parent = Path(parsed.output) if parsed.output else folders[0].parent
    name = f"learning_curves_{parsed.env}-{parsed.algo}.png"
    figure = learning_curves(
        {parsed.algo.upper(): folders},
        parent / name,
        f"{parsed.env}, {parsed.algo.upper()}: {len(folders)} training seeds, evaluated on {len(EVAL_SEEDS)} fixed episodes",
        baseline_scores(parsed.env, parsed.preview),
    )
    print(f"learning curves in {figure}")
    return 0


if __name__ == "__main__":
    sys.exit(cli())
