# What QC_SANE's parts do (Fig. 4's ablation, and two options beyond the paper) on Hopper-v5 at
# hopper.yaml's schedule: PopSAN, each add-on alone (SELU, quantile critic, ensemble), QC_SANE,
# SAC, QC_SANE with the per-head quantile loss, with a learned alpha and without its quantile
# critic (qc-sane-mse, the leave-one-out test of the add-on the single add-ons implicate); 4 seeds each
# (the IQM needs 4). 30,000 steps per run, a test round every 2,500 steps; every best model's
# robustness grid (the paper's sigmas, 10 seeds x 2 episodes per cell) and a 10-episode evaluation.
# fp32: on CPUs without bf16 units (this machine) bf16 products are slower, not faster.
# Trials run seed-major (every variant's seed 0, then seed 1, ...), so a part of the study is
# already a complete comparison. About 21 core-hours here (docs/results/ablation.md).
#   qcsane sweep experiments/ablation.yaml --workers 2 && qcsane report runs/ablation --baseline popsan
out: ../runs/ablation
base:
  env: Hopper-v5
  total_steps: 30000
  steps_per_epoch: 2500
runtime:
  backend: compiled-update
  precision: fp32
grid:
  seed: [0, 1, 2, 3]
  variant: [qc-sane, popsan, sac, popsan-selu, popsan-quantile, popsan-ensemble, qc-sane-per-head, qc-sane-alpha, qc-sane-mse]
resources: {cpus: 1, gpus: 0}
studies:
  evaluate: {episodes: 10}
  robustness: {sigmas: [1.0, 0.8, 0.6, 0.4, 0.2], seeds: 10, episodes: 2}
retries: 1
snapshots: true                  # every epoch's model, for the attack study's matched-quality comparison
smoke:
  out: ../runs/ablation-smoke
  base: {total_steps: 400, steps_per_epoch: 200, start_steps: 100, update_after: 100, batch_size: 32,
         hidden_sizes: [16, 16], num_test_episodes: 1, max_ep_len: 50}
  runtime: {backend: stacked, precision: fp32}
  grid: {seed: [0]}
  studies:
    evaluate: {episodes: 1}
    robustness: {sigmas: [0.5], seeds: 1, episodes: 1, dims: "0,1"}
