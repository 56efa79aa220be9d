# Fig. 4 of the paper: training curves of PopSAN, its three add-ons alone, QC_SANE, and SAC
# on Walker2d, HalfCheetah and Reacher, with Table I's budget (100 epochs x 10,000 steps).
# The paper shows one run per variant; we default to 5 seeds (mean and band in the plot).
# Reacher-v4 has the paper's 11 state dimensions (Reacher-v5 drops one), so Fig. 5's
# heatmap has the paper's rows.
#   qcsane sweep experiments/fig4.yaml && qcsane plot curves runs/fig4 --out runs/fig4/fig4.png
out: ../runs/fig4
base:
  epochs: 100
  steps_per_epoch: 10000
grid:
  env: [Walker2d-v5, HalfCheetah-v5, Reacher-v4]
  variant: [popsan, popsan-selu, popsan-quantile, popsan-ensemble, qc-sane, sac]
  seed: [0, 1, 2, 3, 4]
runtime: {backend: compiled-update, precision: fp32}
resources: {cpus: 1, gpus: 0}
studies:
  evaluate: {episodes: 10}
retries: 1
smoke:                               # 6 trials of 200 steps on one env: what the tests run end to end
  out: ../runs/fig4-smoke
  base: {epochs: 2, steps_per_epoch: 100, start_steps: 50, update_after: 50, update_every: 25, batch_size: 16,
         hidden_sizes: [8, 8], num_test_episodes: 1, max_ep_len: 40, replay_size: 1000}
  grid: {env: [Reacher-v4], seed: [0]}
  runtime: {backend: stacked}
  studies:
    evaluate: {episodes: 1}
