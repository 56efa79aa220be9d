# The robustness result of docs/results.md: QC_SANE, PopSAN and SAC on Hopper-v5, 3 seeds each,
# 30,000 environment steps (what about 90 minutes of this project's 2-core CPU affords), then
# each best model's robustness grid (the paper's sigmas; 10 seeds x 2 episodes per cell).
#   qcsane sweep experiments/hopper.yaml && qcsane report runs/hopper
out: ../runs/hopper
base:
  env: Hopper-v5
  total_steps: 30000
  steps_per_epoch: 2500          # test round (t_test) every 2,500 steps: 12 points per curve
runtime:
  backend: compiled-update
  precision: bf16                # learning equal to fp32 at 3x the update speed (docs/results.md)
grid:
  variant: [qc-sane, popsan, sac]
  seed: [0, 1, 2]
resources: {cpus: 1, gpus: 0}
studies:
  evaluate: {episodes: 10}
  robustness: {sigmas: [1.0, 0.8, 0.6, 0.4, 0.2], seeds: 10, episodes: 2}
retries: 1
smoke:
  out: ../runs/hopper-smoke
  base: {total_steps: 400, steps_per_epoch: 200, start_steps: 100, update_after: 100, batch_size: 32,
         hidden_sizes: [16, 16], num_test_episodes: 1, max_ep_len: 50}
  runtime: {backend: stacked, precision: fp32}
  grid: {variant: [qc-sane, popsan, sac], seed: [0]}
  studies:
    evaluate: {episodes: 1}
    robustness: {sigmas: [0.5], seeds: 1, episodes: 1, dims: "0,1"}
