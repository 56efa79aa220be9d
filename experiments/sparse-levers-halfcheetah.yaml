# Sparse firing's cheaper lever (issue 48), beside the penalty of sparse-halfcheetah.yaml: fewer spike time
# steps, no penalty. SOPs per action scale with spike_ts x rate, so 5 -> 3 or 2 steps cuts them unless the
# rates rise to make up for it; that is what this measures. QC_SANE and PopSAN on HalfCheetah-v5 at
# halfcheetah.yaml's schedule (50,000 steps), spike_ts in {2, 3} x seeds 0-1; off (spike_ts 5) is the
# unregularised run (halfcheetah-100k.yaml's trials at 50,000 steps). Reported with the penalty's scan:
# held-out return, every population's rate, SOPs per MLP MAC and both energy ratios (qcsane energy, 10
# episodes), one point per run on the Pareto figure. Exploratory: no choice is made from it.
#   qcsane sweep experiments/sparse-levers-halfcheetah.yaml --workers 2
extends: halfcheetah.yaml
out: ../runs/sparse-levers-halfcheetah
grid:
  seed: [0, 1]
  variant: [qc-sane, popsan]
  spike_ts: [2, 3]
smoke:
  out: ../runs/sparse-levers-halfcheetah-smoke
