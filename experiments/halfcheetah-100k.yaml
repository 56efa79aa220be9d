# The evidence study, round two (issue 45): HalfCheetah-v5 to 100,000 steps at Table I's schedule
# (halfcheetah.yaml's base: 10,000 steps per epoch and test round, 10,000 random start steps,
# updates every 50 steps, 10 test episodes; fp32, compiled-update; every epoch's model kept for
# the attack study at matched quality), seeds 0-3 of QC_SANE, PopSAN, SAC and qc-sane-tqc (QC_SANE
# with TQC's critic: the repair of eq. 2-3 that takes Hopper out of its plateau). The 50,000-step
# runs' checkpoints are gone, so these train from step 0 in their own directories: their first
# 50,000 steps are compared with halfcheetah.yaml's committed runs (docs/results/halfcheetah.md).
# Trials run seed-major. Each finished trial's best model goes into the zoo (sweep collect --zoo zoo).
# Primary comparisons, fixed here before the runs (Holm across the five; every other p exploratory):
# the final held-out return at 100,000 steps of QC_SANE against PopSAN, qc-sane-tqc against QC_SANE,
# against PopSAN and against SAC, and the share of the clean return kept under the strongest attack
# (field protocol, eps 0.15) of QC_SANE against PopSAN. At matched quality (exploratory): each QC_SANE model
# against the snapshot of PopSAN's same-seed run nearest its final held-out return (zoo add RUN --match R).
#   qcsane sweep experiments/halfcheetah-100k.yaml --workers 2
#   qcsane report runs/halfcheetah-100k --baseline popsan --primary qc-sane:popsan --primary qc-sane-tqc:qc-sane \
#     --primary qc-sane-tqc:popsan --primary qc-sane-tqc:sac --primary qc-sane:popsan:kept
extends: halfcheetah.yaml
out: ../runs/halfcheetah-100k
base: {total_steps: 100000}
grid:
  seed: [0, 1, 2, 3]
  variant: [qc-sane, qc-sane-tqc, popsan, sac]
smoke:
  out: ../runs/halfcheetah-100k-smoke
  base: {total_steps: 600}
