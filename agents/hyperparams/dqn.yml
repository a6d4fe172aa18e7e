coalenv/Platoon-v0:
  n_envs: 4
  policy: MlpPolicy
  learning_rate: 5.0e-4
  buffer_size: 100000
  learning_starts: 2000
  batch_size: 256
  gamma: 0.99
  train_freq: 4
  gradient_steps: 1
  target_update_interval: 2000
  exploration_fraction: 0.3
  exploration_final_eps: 0.02
  policy_kwargs: {net_arch: [64, 64]}
coalenv/PlatoonShielded-v0:
  n_envs: 4
  policy: MlpPolicy
  learning_rate: 5.0e-4
  buffer_size: 100000
  learning_starts: 2000
  batch_size: 256
  gamma: 0.99
  train_freq: 4
  gradient_steps: 1
  target_update_interval: 2000
  exploration_fraction: 0.3
  exploration_final_eps: 0.02
  policy_kwargs: {net_arch: [64, 64]}
