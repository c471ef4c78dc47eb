#!/usr/bin/env bash
# The RL side's runs, in order: hyperparameter searches (Optuna; until issue 31 on Ray Tune), then three training seeds per
# (env, algorithm) from the hyperparameter files, then the learning curves. Run from the repository root with
# `pip install -e ".[dev]"`; two cores. What each step chose is recorded in hyperparams/search/. The searches
# recorded there drew the same six configurations in every search (Ray's OptunaSearch(seed=0)); a trial trains on
# seed 1000 + i.
set -euo pipefail
export OMP_NUM_THREADS=1
step="${1:-all}"  # search, seeds or plateau; all three without an argument

search() {  # env algo trials timesteps
    python train.py search --env "$1" --algo "$2" --trials "$3" --timesteps "$4" --eval-freq 5000 --checkpoint-freq 0 \
        --workers 2 --output "runs/search/$1-$2"
    mkdir -p "hyperparams/search/$1-$2"
    cp "runs/search/$1-$2/best.json" "runs/search/$1-$2/search.csv" "hyperparams/search/$1-$2/"
}

if [ "$step" = all ] || [ "$step" = search ]; then
    search DCMotor-v0 sac 6 25000
    search PAM-v0 sac 6 25000
    search DCMotor-v0 ppo 6 50000
    search PAM-v0 ppo 6 50000
    python experiments/write_hyperparams.py   # the searches' choices into hyperparams/*.yml
fi

if [ "$step" = all ] || [ "$step" = seeds ]; then
    # Three seeds each, from hyperparams/*.yml (the searches' choices written into them).
    for run in "PAM-v0 sac" "DCMotor-v0 sac" "PAMNonlinear-v0 sac" "PAM-v0 ppo" "DCMotor-v0 ppo"; do
        read -r env algo <<< "$run"
        python train.py seeds --env "$env" --algo "$algo" --seeds 0 1 2 --backend ray --workers 2 --checkpoint-freq 0 \
            --no-progress --output "agents/$env/$algo-seeds" --overwrite
    done
    # PPO on the native batched env (16 sub-envs, SB3's 2048-step rollout as 128 steps each) to the plateau: five
    # seeds, each until its best evaluation NRMSE gains less than 5 % over the last quarter of its steps, or 1M.
    python train.py seeds --env DCMotor-v0 --algo ppo --batched --n-envs 16 --hyperparameters '{"n_steps": 128}' \
        --timesteps 1000000 --plateau 0.05 --eval-freq 50000 --checkpoint-freq 0 --seeds 0 1 2 3 4 --workers 2 \
        --no-progress --output agents/DCMotor-v0/ppo-batched-seeds --overwrite
    python train.py curves agents/PAM-v0/sac-seeds agents/PAM-v0/ppo-seeds --output docs
    python train.py curves agents/DCMotor-v0/sac-seeds agents/DCMotor-v0/ppo-seeds agents/DCMotor-v0/ppo-batched-seeds --output docs
    python train.py curves agents/PAMNonlinear-v0/sac-seeds --output docs
fi

if [ "$step" = all ] || [ "$step" = plateau ]; then
    # Issue 31: the trainer bench (seven trainers, three seeds, on the three envs; skips the runs its file holds),
    # then the chosen trainer's (the batched PPO) 30-trial searches and five seeds to the plateau with their values
    # (docs/rl.md, with the CPU each took). PAMNonlinear-v0's seeds are not shipped: their curve data is in
    # experiments/plateau/.
    python -m bench.trainers --envs DCMotor-v0 PAM-v0 PAMNonlinear-v0 --seeds 0 1 2 --plot docs/trainers.png
    batched="--algo ppo --batched --n-envs 16 --timesteps 400000 --eval-freq 50000 --workers 1 --no-progress"
    python train.py search --env DCMotor-v0 $batched --trials 30 --output runs/search-DCMotor-v0-ppo-batched
    python train.py search --env PAM-v0 $batched --trials 30 --output runs/search-PAM-v0-ppo-batched
    python train.py search --env PAM-v0 $batched --trials 30 --sampler-seed 2 --output runs/search-PAM-v0-ppo-batched-sampler2
    python train.py search --env PAMNonlinear-v0 $batched --trials 30 --sampler-seed 1 --output runs/search-PAMNonlinear-v0-ppo-batched
    plateau="--algo ppo --batched --n-envs 16 --timesteps 1000000 --plateau 0.05 --eval-freq 50000 --checkpoint-freq 0 --seeds 0 1 2 3 4 --workers 1 --no-progress --overwrite"
    python train.py seeds --env DCMotor-v0 $plateau --output agents/DCMotor-v0/search/ppo-batched-seeds --hyperparameters \
        '{"learning_rate": 0.000405470412408708, "gamma": 0.98, "gae_lambda": 0.95, "n_steps": 128, "batch_size": 512, "net_width": 64}'
    python train.py seeds --env PAM-v0 $plateau --output agents/PAM-v0/search/ppo-batched-seeds --hyperparameters \
        '{"learning_rate": 0.000405470412408708, "gamma": 0.98, "gae_lambda": 0.95, "n_steps": 128, "batch_size": 512, "net_width": 64}'
    python train.py seeds --env PAMNonlinear-v0 $plateau --output agents/PAMNonlinear-v0/search/ppo-batched-seeds --hyperparameters \
        '{"learning_rate": 0.0007935420889861762, "gamma": 0.98, "gae_lambda": 0.9, "n_steps": 256, "batch_size": 512, "net_width": 256}'
    python train.py curves agents/PAM-v0/search/ppo-batched-seeds --output docs/plateau
    python train.py curves experiments/plateau/PAMNonlinear-v0/ppo-batched-seeds --output docs/plateau
fi
