# The scenario suite: every named scenario (coalenv.scenarios) x every learner variant x 3 training
# seeds, and the reference policies once per scenario, all scored on the same 100 held-out
# episodes per scenario (paired). One sweep; the table is OUT/suite.md (policies x scenarios).
#   python benchmarks/suite.py [--quick] [--workers 2]        (writes benchmarks/results/suite.md)
#   coalenv sweep benchmarks/sweeps/suite.yml --workers 2 [--quick] [--resume]
name: suite
trial:
  timesteps: 100000        # env steps (decisions) of training per trial; the variants set their own
  eval_episodes: 100       # held-out initial conditions per scenario (the same for every policy)
  eval_seed: 0
  eval_freq: 50000         # the validation callback (20 episodes) every 50k steps
  checkpoint_freq: 50000
  policies: [lmi]          # beside each trained model: the reference of the paired difference
  plots: false             # the suite writes one plot per scenario (OUT/suite/SCENARIO.png)
variants:
  ppo: {algo: ppo}
  dqn: {algo: dqn}
  # one policy shared by every car; its steps are car-steps (N per decision)
  mappo: {algo: ppo, env_id: coalenv/PlatoonMA-v1, timesteps: 400000}
  ppo-shield-0: {algo: ppo, env_id: coalenv/PlatoonShielded-v0, shield_budget: 0.0}
  ppo-shield-0.1: {algo: ppo, env_id: coalenv/PlatoonShielded-v0, shield_budget: 0.1}
  # the reference policies: evaluated once per scenario (algo none: no training, no seed)
  reference: {algo: none, policies: [lmi:box, lmi:ellipsoid, centralized, decentralized, random]}
  # the depth-1 lookahead oracle tries every topology each period and follows the LMI switcher:
  # minutes per episode at N = 6 (32 topologies) and beyond at N = 8 (256), so N = 4 only
  oracle:
    algo: none
    policies: [oracle]
    only: {scenario: [paper, noisy, brake, lossy, bursty, hetero, costly]}
  # the exact bounds: the cheapest schedule of each episode in hindsight, free and certified
  bounds: {algo: none, policies: [hindsight, hindsight:paper]}
grid:
  scenario: [paper, noisy, brake, lossy, bursty, hetero, chain6, longlink8, costly]
  variant: [ppo, dqn, mappo, ppo-shield-0, ppo-shield-0.1, reference, oracle, bounds]
  seed: [0, 1, 2]
# coalenv sweep benchmarks/sweeps/suite.yml --quick: the same study, small (one seed, short
# training, 10 episodes per scenario); the `quick` section is merged over the spec
quick:
  trial: {timesteps: 4096, eval_episodes: 10}
  variants:
    mappo: {timesteps: 16384}
  grid: {seed: [0]}
