# Seed 0 of QC_SANE, PopSAN and popsan-quantile retrained on one commit (issue 29, item 4). The
# ablation's runs of these three came from 1dc2ec9, whose first epoch neither today's code nor
# 1dc2ec9's own reproduces on this project's machine (docs/results/ablation.md, "Which of these
# runs the current code trains alike"); the 13 other runs behind the critic-loss pairs are
# retrained bit for bit by today's code. Into their own directory, so the recorded runs stay:
#   qcsane sweep experiments/ablation-rerun.yaml --workers 1 && qcsane report runs/ablation-rerun --baseline popsan
extends: ablation.yaml
out: ../runs/ablation-rerun
grid:
  seed: [0]
  variant: [qc-sane, popsan, popsan-quantile]
smoke:
  out: ../runs/ablation-rerun-smoke
