# Estimators x topologies, plus the independent-policy baseline ("Ind"), three seeds each.
# torchrl backend: checkpoints every 50 iterations, so an interrupted sweep run again
# with the same --out continues its unfinished trials from their checkpoints.
name: estimators_topologies
kind: netpg
base:
  n_replications: 10
  n_iterations: 200
  checkpoint_every: 50
  backend: torchrl
  alpha0: 0.05
grid:
  estimator: [q, advantage, td]
  topology: [tv_star, complete, ring]
trials:
  - {name: ind-advantage, policy: independent, estimator: advantage}
seeds: [0, 1, 2]
checkpoints:
  iterations: [50, 100, 200]
