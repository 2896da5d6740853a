# The baseline comparison's algorithms as a sweep (kind: comparison): NetPG, Ind, IPPO and
# MAPPO on the newsvendor game under one env-step budget and yardstick (the team value of
# the stochastic policy, benchmarks/compare_baselines.py). Fields: ComparisonSettings
# (newsvendor: EnvBudget fields, ppo: PPOConfig fields). NetPG / Ind trials run
# `seeds` replications in one engine; a PPO trial is one seed.
name: baselines_newsvendor
kind: comparison
base:
  env: newsvendor
  seeds: 3
  newsvendor: {env_steps: 20000, cpu_cap_s: 60.0, eval_points: 5, eval_episodes: 32, horizon: 100}
  ppo: {num_epochs: 4, minibatch_size: 800}
trials:
  - {name: netpg, algorithm: netpg}
  - {name: ind, algorithm: ind}
  - {name: ippo, algorithm: ippo}
  - {name: mappo, algorithm: mappo, ppo.lr: 0.0003}
seeds: [0, 1, 2]
checkpoints:
  env_steps: [5000, 20000]
