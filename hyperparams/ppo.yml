# rl-zoo3 hyperparameters for pam_envs (ppo): the single source of the tuned settings.
#
#   python -m rl_zoo3.train --algo ppo --env PAM-v0 --gym-packages pam_envs -conf hyperparams/ppo.yml
#   python train.py --algo ppo --env PAM-v0        # reads this file too
#
# One entry per env, in rl-zoo3's format (https://rl-baselines3-zoo.readthedocs.io/en/master/guide/config.html).
# Chosen by hand (not searched yet): the usual MuJoCo-scale PPO settings with 1024-step rollouts.

DCMotor-v0:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  n_steps: 1024
  batch_size: 256
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  ent_coef: 0.0
  policy_kwargs: {net_arch: [64, 64]}

PAM-v0:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  n_steps: 1024
  batch_size: 256
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  ent_coef: 0.0
  policy_kwargs: {net_arch: [64, 64]}

PAMNonlinear-v0:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  n_steps: 1024
  batch_size: 256
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  ent_coef: 0.0
  policy_kwargs: {net_arch: [64, 64]}
