# halfcheetah.yaml's trials of qc-sane, popsan, sac and qc-sane-mse extended to 100,000 steps:
# the same trial directories; each done 50,000-step trial continues from its last checkpoint
# (not retrained, not refused: a larger budget is the one change a done trial accepts), so the
# first 50,000 steps of each curve are the 50,000-step run's.
#   qcsane sweep experiments/halfcheetah-100k.yaml --workers 2
extends: halfcheetah.yaml
base: {total_steps: 100000}
grid: {variant: [qc-sane, popsan, sac, qc-sane-mse]}
smoke:
  base: {total_steps: 600}
