# A tiny sweep: 2 algorithms x 2 seeds x 2 platoon sizes = 8 trials of a few seconds each.
#   coalenv sweep --spec benchmarks/sweeps/tiny.yml --out sweeps/tiny --workers 2
name: tiny
trial:
  timesteps: 2048          # env steps (decisions) of training per trial
  n_envs: 2
  hyperparams:             # updates of the shipped agents/hyperparams/ALGO.yml, per algorithm
    ppo: {n_steps: 128, batch_size: 128, n_epochs: 4}
    a2c: {n_steps: 16}
  eval_episodes: 20        # held-out initial conditions per trial (the same for every trial)
  eval_seed: 0
  policies: [lmi, decentralized]
  plots: false             # evaluate's plots per trial (box plot, scatter, timelines)
  platoon: {}              # PlatoonConfig fields shared by every trial
  env: {horizon_s: 10.0}   # EnvOptions fields shared by every trial
grid:
  algo: [ppo, a2c]
  seed: [0, 1]
  n_cars: [2, 4]
metric: total
mode: min
