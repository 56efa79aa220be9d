# Reacher, the paper's third environment, where 50,000 steps is near convergence (SAC reaches
# about -4.3 after 15,000 steps, a random policy about -43: docs/results/learning_reacher.md).
# Reacher-v4: the paper's 11 state dimensions (Reacher-v5 drops one). Table I's schedule:
# 10,000 steps per epoch and test round, 10,000 random start steps, updates every 50 steps,
# 10 test episodes; fp32, compiled-update; QC_SANE, PopSAN and SAC x seeds 0-3, seed-major.
# Primary comparisons, fixed here before the runs (Holm across the two): the final held-out return at
# 50,000 steps of QC_SANE against PopSAN and against SAC; every other p exploratory.
#   qcsane sweep experiments/reacher.yaml --workers 2 && qcsane sweep collect experiments/reacher.yaml \
#     docs/results/reacher --zoo zoo
#   qcsane report docs/results/reacher --baseline popsan --primary qc-sane:popsan --primary qc-sane:sac
out: ../runs/reacher
base:
  env: Reacher-v4
  total_steps: 50000
  steps_per_epoch: 10000
  start_steps: 10000
  update_every: 50
  num_test_episodes: 10
runtime:
  backend: compiled-update
  precision: fp32
grid:
  seed: [0, 1, 2, 3]
  variant: [qc-sane, popsan, sac]
resources: {cpus: 1, gpus: 0}
studies:
  evaluate: {episodes: 10}
retries: 1
smoke:
  out: ../runs/reacher-smoke
  base: {total_steps: 400, steps_per_epoch: 200, start_steps: 100, update_after: 100, batch_size: 32,
         hidden_sizes: [16, 16], num_test_episodes: 1}
  runtime: {backend: stacked, precision: fp32}
  grid: {seed: [0]}
  studies:
    evaluate: {episodes: 1}
