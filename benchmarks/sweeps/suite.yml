# The scenario suite: every named scenario (coalenv.scenarios) x every learner variant x 3 training
# seeds, and the reference policies once per scenario, all scored on the same 100 held-out
# episodes per scenario (paired). One sweep; the table is OUT/suite.md (policies x scenarios).
#   python benchmarks/suite.py [--quick] [--workers 2]        (writes benchmarks/results/suite.md)
#   coalenv sweep benchmarks/sweeps/suite.yml --workers 2 [--quick] [--resume]
# Sized for <= 3 h on 2 cores with 2 Ray workers (an estimated 14,000 s of trials, about 2 h on two
# free cores, from the single-run rates in docs/choices.md, "The scenario suite"): the noisy and
# brake scenarios step the plant one 10 ms step at a time (the closed-form period jump needs an
# undisturbed loop), 5 to 8 times slower.
name: suite
trial:
  timesteps: 60000         # env steps (decisions) of training per trial; mappo sets its own
  eval_episodes: 100       # held-out initial conditions per scenario (the same for every policy)
  eval_seed: 0
  eval_freq: 50000         # the validation callback (20 episodes) at 50k steps
  checkpoint_freq: 50000
  # the LMI switcher is scored once per scenario, by the reference trial (at N = 6 its box worst
  # case takes seconds an episode); every trial scores the no-links policy, microseconds an episode,
  # whose per-episode costs prove that it ran on the reference trial's episodes (the pairing)
  lmi_reference: false
  policies: [decentralized]
  plots: false             # the suite writes one plot per scenario (OUT/suite/SCENARIO.png)
variants:
  ppo: {algo: ppo}
  dqn: {algo: dqn}
  mappo:                   # one policy shared by every car; its steps are car-steps (N per decision)
    algo: ppo
    env_id: coalenv/PlatoonMA-v1
    timesteps: 240000
  ppo-shield-0:
    algo: ppo
    env_id: coalenv/PlatoonShielded-v0
    shield_budget: 0.0
    only: {scenario: [paper, noisy, brake, lossy, bursty, hetero, longlink8, costly]}
    note: "not on chain6: the shield evaluates r with the box worst case at N = 6, 9 env steps/s (1.9 h a trial)"
  ppo-shield-0.01:
    algo: ppo
    env_id: coalenv/PlatoonShielded-v0
    shield_budget: 0.01       # the best budget of benchmarks/price_of_certification.py (B = 0.01: -5.02 % on every seed)
    only: {scenario: [paper, noisy, brake, lossy, bursty, hetero, longlink8, costly]}
    note: "not on chain6: the shield evaluates r with the box worst case at N = 6, 9 env steps/s (1.9 h a trial)"
  # the reference policies: evaluated once per scenario (algo none: no training, no seed)
  reference: {algo: none, lmi_reference: true, policies: [lmi:ellipsoid, centralized, decentralized, random]}
  lmi-box:
    algo: none
    policies: [lmi:box, decentralized]
    only: {scenario: [paper, noisy, brake, lossy, bursty, hetero, chain6, costly]}
    note: "not on longlink8: the box worst case is exact up to N = 6 only (2^(3N) vertices)"
  oracle:
    algo: none
    policies: [oracle, decentralized]
    only: {scenario: [paper, noisy, brake, lossy, bursty, hetero, costly]}
    note: "N = 4 only: the depth-1 oracle tries every topology each period, then follows the LMI switcher (one episode at N = 6 took over 3 min)"
  bounds:                  # the exact bounds: the cheapest schedule of each episode in hindsight
    algo: none
    policies: [hindsight, hindsight:paper, decentralized]
    only: {scenario: [paper, noisy, brake, lossy, bursty, hetero, chain6, costly]}
    note: "not on longlink8: one episode's free bound had not finished after more than 6 CPU minutes"
grid:
  scenario: [paper, noisy, brake, lossy, bursty, hetero, chain6, longlink8, costly]
  variant: [ppo, dqn, mappo, ppo-shield-0, ppo-shield-0.01, reference, lmi-box, oracle, bounds]
  seed: [0, 1, 2]
# coalenv sweep benchmarks/sweeps/suite.yml --quick: the same study, small (one seed, short
# training, 10 episodes per scenario); the `quick` section is merged over the spec
quick:
  trial: {timesteps: 2048, eval_episodes: 10}
  variants:
    mappo: {timesteps: 8192}
  grid: {seed: [0]}
