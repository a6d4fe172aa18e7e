coalenv/Platoon-v0:
  n_envs: 8
  policy: MlpPolicy
  n_steps: 20
  gamma: 0.99
  learning_rate: 7.0e-4
  ent_coef: 0.005
  policy_kwargs: {net_arch: [64, 64]}
coalenv/PlatoonShielded-v0:
  n_envs: 8
  policy: MlpPolicy
  n_steps: 20
  gamma: 0.99
  learning_rate: 7.0e-4
  ent_coef: 0.005
  policy_kwargs: {net_arch: [64, 64]}
