# Table II of the paper: sensitivity of QC_SANE (n = 3) on Walker2d to the number c of
# quantiles, with the paper's kappa sets, at Table I's budget; each run's best model gets
# the robustness grid, and `qcsane report` builds the table (mean, std across the settings).
#   qcsane sweep experiments/table2.yaml && qcsane report runs/table2
out: ../runs/table2
base:
  env: Walker2d-v5
  variant: qc-sane               # n = 3 agents
  epochs: 100
  steps_per_epoch: 10000
grid:
  quantiles: [[0.1, 0.9], [0.1, 0.5, 0.9], [0.1, 0.9, 0.2, 0.8]]
  seed: [0]
runtime: {backend: compiled-update, precision: fp32}
studies:
  evaluate: {episodes: 10}
  robustness: {sigmas: [1.0, 0.8, 0.6, 0.4, 0.2], seeds: 10, episodes: 5}
smoke:
  out: ../runs/table2-smoke
  base: {epochs: 2, steps_per_epoch: 100, start_steps: 50, update_after: 50, update_every: 25, batch_size: 16,
         hidden_sizes: [8, 8], num_test_episodes: 1, max_ep_len: 40, replay_size: 1000}
  runtime: {backend: stacked}
  studies:
    evaluate: {episodes: 1}
    robustness: {sigmas: [0.5], seeds: 1, episodes: 1, dims: "0,1"}
