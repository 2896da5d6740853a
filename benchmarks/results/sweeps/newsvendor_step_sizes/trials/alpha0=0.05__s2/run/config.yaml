netpg:
  n_agents: 5
  n_replications: 20
  estimator: advantage
  policy: coupled
  topology: tv_star
  period: 5
  weights: equal
  gamma: 0.95
  alpha0: 0.05
  beta: 0.5
  init_std: 0.3
  belief_init: independent
  seed: 2
  demand: 1.0
  opportunity_cost: 0.3
  inventory_cost: 0.1
  initial_inventory: 1.0
  unbiased_scale: true
run:
  n_iterations: 500
  output_dir: /work/main/benchmarks/results/sweeps/newsvendor_step_sizes/trials/alpha0=0.05__s2/run
  logger:
  - wandb
  - csv
  wandb_mode: offline
  wandb_project: netpg-torchrl
  wandb_group: newsvendor_step_sizes/alpha0=0.05
  checkpoint_every: 100
  resume: false
  overwrite: true
  backend: fused
  progress: false
  plot: true
  exp_name: newsvendor_step_sizes__alpha0=0.05__s2
