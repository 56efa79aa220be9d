# The paper's learning claim where policies do their task: HalfCheetah-v5 (the paper's environment
# where QC_SANE "started outperforming from the middle of the training"; no terminations, so it
# also tests whether the quantile critic's Hopper plateau comes from rare fall transitions).
# Table I's schedule: 10,000 steps per epoch and test round, 10,000 random start steps, updates
# every 50 steps, 10 test episodes (the Config defaults). 50,000 steps, 4 seeds, six variants,
# every epoch's model kept (snapshots) for the attack study at matched quality. fp32: on CPUs
# without bf16 units bf16 products are slower. Trials run seed-major (every variant's seed 0,
# then seed 1, ...), so a part of the study is already a complete comparison.
#   qcsane sweep experiments/halfcheetah.yaml --workers 2 && qcsane report runs/halfcheetah --baseline popsan
# The 100,000-step extension (halfcheetah-100k.yaml) raises the budget of four of the variants:
# each done trial continues from its last checkpoint; its first 50,000 steps stay as they were.
out: ../runs/halfcheetah
base:
  env: HalfCheetah-v5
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
  variant: [qc-sane, popsan, sac, qc-sane-mse, popsan-quantile, popsan-ensemble]
resources: {cpus: 1, gpus: 0}
studies:
  evaluate: {episodes: 10}
retries: 1
snapshots: true
smoke:
  out: ../runs/halfcheetah-smoke
  base: {total_steps: 400, steps_per_epoch: 200, start_steps: 100, update_after: 100, batch_size: 32,
         hidden_sizes: [16, 16], num_test_episodes: 1, max_ep_len: 50}
  runtime: {backend: stacked, precision: fp32}
  grid: {seed: [0]}
  studies:
    evaluate: {episodes: 1}
