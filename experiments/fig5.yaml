# Fig. 5 of the paper: the robustness heatmaps of the best model of every Fig. 4 run
# (Gaussian noise N(0, sigma) in one state dimension at a time, sigma in {1, 0.8, 0.6, 0.4,
# 0.2}, 10 seeds x 5 episodes per cell). It extends fig4.yaml: same trials, same directory,
# so a finished Fig. 4 sweep is not trained again; only the grids run.
#   qcsane sweep experiments/fig5.yaml && qcsane report runs/fig4
extends: fig4.yaml
studies:
  robustness: {sigmas: [1.0, 0.8, 0.6, 0.4, 0.2], seeds: 10, episodes: 5, model: best}
smoke:
  studies:
    robustness: {sigmas: [0.5], seeds: 1, episodes: 1, dims: "0,1"}
