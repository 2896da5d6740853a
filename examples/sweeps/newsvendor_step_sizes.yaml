# NetPG on the newsvendor game (Section V): two step sizes x three seeds, fused engine.
# Each trial: 20 replications x 500 iterations (a few seconds); the summary reads the
# seeds' replication means (after the paper's EMA) at 100, 250, 500 iterations and at
# 10k / 30k env steps per replication.
#
#   python -m netpg_torchrl.sweeps examples/sweeps/newsvendor_step_sizes.yaml --out runs/sweep_nv
#   (--local for a process pool without Ray; --address auto on a Ray cluster)
name: newsvendor_step_sizes
kind: netpg
base:
  n_replications: 20
  n_iterations: 500
  backend: fused
  estimator: advantage
  topology: tv_star
  logger: [wandb, csv]      # W&B offline (RunConfig.wandb_mode), one group per configuration
grid:
  alpha0: [0.5, 0.05]       # with the default 1/(1-gamma) gradient scale: the paper's 10 and 1
seeds: [0, 1, 2]
checkpoints:
  iterations: [100, 250, 500]
  env_steps: [10000, 30000]
metrics: [reward, belief_error]
