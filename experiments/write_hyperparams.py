"""Write hyperparams/{ppo,sac,td3}.yml: the hand-set base of each algorithm, with what the searches chose, and ppo-batched.yml.

    python experiments/write_hyperparams.py

A search's choice (``hyperparams/search/<env>-<algo>/best.json``, written by
``experiments/rl_runs.sh search``) replaces the base values it searched for that env;
PAMNonlinear-v0 and PAMExo-v0 take PAM-v0's (the same muscles at the same 10 ms, not searched on their own).
Each entry's comment says where its values came from. TD3 was not searched.

``ppo-batched.yml`` holds the 30-trial searches of PPO on 16 sub-envs (``hyperparams/search/<env>-ppo-batched*/``,
the best of an env's searches; PAMExo-v0 takes PAM-v0's), as an rl-zoo3 file with ``n_envs: 16``:
``python -m rl_zoo3.train --algo ppo --env PAM-v0 --gym-packages pam_envs -conf hyperparams/ppo-batched.yml``.
train.py's batched runs take the same values as ``--hyperparameters`` (each entry's comment gives them).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ENVS = ("DCMotor-v0", "PAM-v0", "PAMNonlinear-v0", "PAMExo-v0")
SEARCHED_FOR = {"PAMNonlinear-v0": "PAM-v0", "PAMExo-v0": "PAM-v0"}
BASE = {
    "ppo": {"n_timesteps": 300000, "n_steps": 1024, "batch_size": 256, "gamma": 0.99, "gae_lambda": 0.95,
            "learning_rate": 3e-4, "ent_coef": 0.0, "net_width": 64},
    "sac": {"n_timesteps": 100000, "buffer_size": 200000, "batch_size": 256, "gamma": 0.98, "learning_rate": 1e-3,
            "learning_starts": 2000, "tau": 0.02, "train_freq": 1, "gradient_steps": 1, "net_width": 64},
    "td3": {"n_timesteps": 100000, "buffer_size": 200000, "batch_size": 256, "gamma": 0.98, "learning_rate": 1e-3,
            "learning_starts": 2000, "train_freq": 1, "gradient_steps": 1, "noise_type": "normal", "noise_std": 0.1,
            "net_width": 64},
}  # fmt: skip


def value(v: object) -> str:
    if isinstance(v, float):
        return f"!!float {v:.6g}" if (v != int(v) or abs(v) >= 1e5) else f"!!float {v:g}"
    if isinstance(v, str):
        return f"'{v}'"
    return str(v)


def entry(algo: str, env: str) -> str:
    values = dict(BASE[algo])
    source = SEARCHED_FOR.get(env, env)
    record_path = ROOT / "hyperparams" / "search" / f"{source}-{algo}" / "best.json"
    if record_path.is_file():
        record = json.loads(record_path.read_text())
        values.update(record["best"])
        note = (
            f"  # Searched on {source}: {record['trials']} trials of {record['timesteps_per_trial']} steps on seeds "
            f"{min(record['seeds'])}-{max(record['seeds'])}, best evaluation NRMSE {record['best_nrmse_pct']:.2f} % "
            f"(hyperparams/search/{source}-{algo}/)\n"
        )
    else:
        note = "  # Hand-set (not searched).\n"
    width = int(values.pop("net_width"))
    lines = [f"{env}:\n", note, f"  n_timesteps: {value(float(values.pop('n_timesteps')))}\n", "  policy: 'MlpPolicy'\n",
             "  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}\n"]  # fmt: skip
    lines += [f"  {key}: {value(v)}\n" for key, v in values.items()]
    lines.append(f"  policy_kwargs: {{net_arch: [{width}, {width}]}}\n")
    return "".join(lines)


BATCHED_ENVS = {"DCMotor-v0": "DCMotor-v0", "PAM-v0": "PAM-v0", "PAMNonlinear-v0": "PAMNonlinear-v0", "PAMExo-v0": "PAM-v0"}
"""Each env's batched-PPO search (the elbow was not searched: it takes PAM-v0's)."""


def batched_entry(env: str) -> str:
    """The zoo entry of PPO on 16 sub-envs for an env, from the best of its batched searches."""
    source = BATCHED_ENVS[env]
    folders = sorted((ROOT / "hyperparams" / "search").glob(f"{source}-ppo-batched*/best.json"))
    record_path = min(folders, key=lambda path: json.loads(path.read_text())["best_nrmse_pct"])
    record = json.loads(record_path.read_text())
    values = {**BASE["ppo"], **record["best"], "n_timesteps": 1_000_000}
    width = int(values.pop("net_width"))
    chosen = json.dumps(record["best"])
    lines = [
        f"{env}:\n",
        f"  # Searched on {source} ({record['sampler']}): {record['trials']} trials of {record['timesteps_per_trial']} steps, "
        f"best evaluation NRMSE {record['best_nrmse_pct']:.2f} % ({record_path.parent.relative_to(ROOT).as_posix()}/)\n",
        f"  # train.py: --algo ppo --batched --n-envs 16 --hyperparameters '{chosen}'\n",
        f"  n_timesteps: {value(float(values.pop('n_timesteps')))}\n",
        "  policy: 'MlpPolicy'\n",
        "  n_envs: 16\n",
        "  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}\n",
    ]
    # The searched values to the last digit (the file is their record): train.py's runs took them so.
    lines += [f"  {key}: {f'!!float {v!r}' if isinstance(v, float) else value(v)}\n" for key, v in values.items()]
    lines.append(f"  policy_kwargs: {{net_arch: [{width}, {width}]}}\n")
    return "".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output", type=Path, default=ROOT / "hyperparams", help="folder to write the files into")
    output = parser.parse_args(argv).output
    output.mkdir(parents=True, exist_ok=True)
    for algo in BASE:
        head = (
            f"# rl-zoo3 hyperparameters for pam_envs ({algo}): the single source of the settings.\n#\n"
            f"#   python -m rl_zoo3.train --algo {algo} --env PAM-v0 --gym-packages pam_envs -conf hyperparams/{algo}.yml \\\n"
            "#       --env-kwargs reference:\"'emg-fresh'\"   # EMG simulated afresh, as train.py trains (not the evaluator's pool)\n"
            f"#   python train.py --algo {algo} --env PAM-v0        # reads this file too\n#\n"
            "# One entry per env, in rl-zoo3's format (https://rl-baselines3-zoo.readthedocs.io/en/master/guide/config.html).\n"
            "# Written by experiments/write_hyperparams.py from its base values and the searches' choices.\n"
        )
        text = head + "".join("\n" + entry(algo, env) for env in ENVS)
        (output / f"{algo}.yml").write_text(text)
        print(f"wrote {output / f'{algo}.yml'}")
    head = (
        "# rl-zoo3 hyperparameters for pam_envs: PPO on 16 sub-envs, the batched searches' choices.\n#\n"
        "#   python -m rl_zoo3.train --algo ppo --env PAM-v0 --gym-packages pam_envs -conf hyperparams/ppo-batched.yml \\\n"
        "#       --env-kwargs reference:\"'emg-fresh'\"\n"
        "#   python train.py seeds --env PAM-v0 --algo ppo --batched --n-envs 16 --hyperparameters '...'   # each entry's comment\n#\n"
        "# Written by experiments/write_hyperparams.py from hyperparams/search/<env>-ppo-batched*/best.json.\n"
    )
    (output / "ppo-batched.yml").write_text(head + "".join("\n" + batched_entry(env) for env in BATCHED_ENVS))
    print(f"wrote {output / 'ppo-batched.yml'}")


if __name__ == "__main__":
    main()
