# PPO hyperparameters, keyed by env id (as rl-baselines3-zoo). Large batches were measured
# at 3-3.6x the defaults' training rate on 2 cores.
coalenv/Platoon-v0:
  n_envs: 8
  policy: MlpPolicy
  n_steps: 256
  batch_size: 1024
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: 3.0e-4
  ent_coef: 0.005
  clip_range: 0.2
  policy_kwargs: {net_arch: [64, 64]}
coalenv/PlatoonShielded-v0:
  n_envs: 8
  policy: MlpPolicy
  n_steps: 256
  batch_size: 1024
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: 3.0e-4
  ent_coef: 0.005
  clip_range: 0.2
  policy_kwargs: {net_arch: [64, 64]}
coalenv/PlatoonMA-v1:
  n_envs: 4
  policy: MlpPolicy
  n_steps: 256
  batch_size: 1024
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: 3.0e-4
  ent_coef: 0.005
  clip_range: 0.2
  policy_kwargs: {net_arch: [64, 64]}
