# rl-zoo3 hyperparameters for pam_envs (td3): the single source of the tuned settings.
#
#   python -m rl_zoo3.train --algo td3 --env PAM-v0 --gym-packages pam_envs -conf hyperparams/td3.yml
#   python train.py --algo td3 --env PAM-v0        # reads this file too
#
# One entry per env, in rl-zoo3's format (https://rl-baselines3-zoo.readthedocs.io/en/master/guide/config.html).
# Chosen by hand (not searched yet): as SAC, with Gaussian exploration noise of 0.1.

DCMotor-v0:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  buffer_size: 200000
  batch_size: 256
  gamma: 0.98
  learning_rate: !!float 1e-3
  learning_starts: 2000
  train_freq: 1
  gradient_steps: 1
  noise_type: 'normal'
  noise_std: 0.1
  policy_kwargs: {net_arch: [64, 64]}

PAM-v0:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  buffer_size: 200000
  batch_size: 256
  gamma: 0.98
  learning_rate: !!float 1e-3
  learning_starts: 2000
  train_freq: 1
  gradient_steps: 1
  noise_type: 'normal'
  noise_std: 0.1
  policy_kwargs: {net_arch: [64, 64]}

PAMNonlinear-v0:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  normalize: {norm_obs: true, norm_reward: true, clip_obs: 10.0}
  buffer_size: 200000
  batch_size: 256
  gamma: 0.98
  learning_rate: !!float 1e-3
  learning_starts: 2000
  train_freq: 1
  gradient_steps: 1
  noise_type: 'normal'
  noise_std: 0.1
  policy_kwargs: {net_arch: [64, 64]}
