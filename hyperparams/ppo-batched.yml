# rl-zoo3 hyperparameters for pam_envs: PPO on 16 sub-envs, the batched searches' choices.
#
#   python -m rl_zoo3.train --algo ppo --env PAM-v0 --gym-packages pam_envs -conf hyperparams/ppo-batched.yml \
#       --env-kwargs reference:"'emg-fresh'"
#   python train.py seeds --env PAM-v0 --algo ppo --batched --n-envs 16 --hyperparameters '...'   # each entry's comment
#
# Written by experiments/write_hyperparams.py from hyperparams/search/<env>-ppo-batched*/best.json.

DCMotor-v0:
  # Searched on DCMotor-v0 (TPE, seed 0, 10 random trials first): 30 trials of 400000 steps, best evaluation NRMSE 0.32 % (hyperparams/search/DCMotor-v0-ppo-batched/)
  # train.py: --algo ppo --batched --n-envs 16 --hyperparameters '{"learning_rate": 0.000405470412408708, "gamma": 0.98, "gae_lambda": 0.95, "n_steps": 128, "batch_size": 512, "net_width": 64}'
  n_timesteps: !!float 1e+06
  policy: 'MlpPolicy'
  n_envs: 16
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  n_steps: 128
  batch_size: 512
  gamma: !!float 0.98
  gae_lambda: !!float 0.95
  learning_rate: !!float 0.000405470412408708
  ent_coef: !!float 0.0
  policy_kwargs: {net_arch: [64, 64]}

PAM-v0:
  # Searched on PAM-v0 (TPE, seed 0, 10 random trials first): 30 trials of 400000 steps, best evaluation NRMSE 2.55 % (hyperparams/search/PAM-v0-ppo-batched/)
  # train.py: --algo ppo --batched --n-envs 16 --hyperparameters '{"learning_rate": 0.000405470412408708, "gamma": 0.98, "gae_lambda": 0.95, "n_steps": 128, "batch_size": 512, "net_width": 64}'
  n_timesteps: !!float 1e+06
  policy: 'MlpPolicy'
  n_envs: 16
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  n_steps: 128
  batch_size: 512
  gamma: !!float 0.98
  gae_lambda: !!float 0.95
  learning_rate: !!float 0.000405470412408708
  ent_coef: !!float 0.0
  policy_kwargs: {net_arch: [64, 64]}

PAMNonlinear-v0:
  # Searched on PAMNonlinear-v0 (TPE, seed 1, 10 random trials first): 30 trials of 400000 steps, best evaluation NRMSE 2.71 % (hyperparams/search/PAMNonlinear-v0-ppo-batched/)
  # train.py: --algo ppo --batched --n-envs 16 --hyperparameters '{"learning_rate": 0.0007935420889861762, "gamma": 0.98, "gae_lambda": 0.9, "n_steps": 256, "batch_size": 512, "net_width": 256}'
  n_timesteps: !!float 1e+06
  policy: 'MlpPolicy'
  n_envs: 16
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  n_steps: 256
  batch_size: 512
  gamma: !!float 0.98
  gae_lambda: !!float 0.9
  learning_rate: !!float 0.0007935420889861762
  ent_coef: !!float 0.0
  policy_kwargs: {net_arch: [256, 256]}

PAMExo-v0:
  # Searched on PAM-v0 (TPE, seed 0, 10 random trials first): 30 trials of 400000 steps, best evaluation NRMSE 2.55 % (hyperparams/search/PAM-v0-ppo-batched/)
  # train.py: --algo ppo --batched --n-envs 16 --hyperparameters '{"learning_rate": 0.000405470412408708, "gamma": 0.98, "gae_lambda": 0.95, "n_steps": 128, "batch_size": 512, "net_width": 64}'
  n_timesteps: !!float 1e+06
  policy: 'MlpPolicy'
  n_envs: 16
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  n_steps: 128
  batch_size: 512
  gamma: !!float 0.98
  gae_lambda: !!float 0.95
  learning_rate: !!float 0.000405470412408708
  ent_coef: !!float 0.0
  policy_kwargs: {net_arch: [64, 64]}
