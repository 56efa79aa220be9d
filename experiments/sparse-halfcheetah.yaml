# Sparse firing (issue 48): QC_SANE and PopSAN on HalfCheetah-v5 at halfcheetah.yaml's schedule
# (50,000 steps, Table I's: 10,000 steps per epoch and test round, 10,000 random start steps, updates
# every 50 steps, 10 test episodes; fp32, compiled-update), trained with the firing penalty 'sops'
# (qcsane.losses.firing_penalty): lambda x (SOPs per action / the same-size MLP's MACs - 0.7)_+.
# The target 0.7 is the goal itself: with one 5 pJ weight read per synaptic event and per MAC
# (docs/deploy.md's constants), an actor at <= 0.74 SOPs per MLP MAC costs at least 2x less than the
# MLP on HalfCheetah (17 observations, 6 actions, 256 x 256); the trained actors make 1.96.
# The scan: lambda in {1, 10, 100} x seeds 0-1; "off" is the unregularised run at the same schedule,
# seeds 0-3 (halfcheetah-100k.yaml's trials at 50,000 steps: their epoch-5 snapshots for energy).
# Fixed before the runs: the chosen lambda is the smallest whose two-seed median SOPs per MLP MAC
# (qcsane energy, 10 episodes) is <= 0.74, else the one with the lowest median whose held-out return
# is >= 95% of off's; seeds 2-3 of it then run (grid.seed: [2, 3] with grid.firing_weight: [chosen]).
# Primary question (one test, no Holm needed): the chosen setting's median held-out return over 4
# seeds >= 95% of off's, with its interval; its energy ratio to the MLP both ways. The rest exploratory.
#   qcsane sweep experiments/sparse-halfcheetah.yaml --workers 2
#   qcsane energy runs/sparse-halfcheetah/HalfCheetah-v5/<variant>/firing_weight=<w>/seed<N>/model_last.pt --episodes 10
# Every model measured is the one at 50,000 steps (model_last.pt here; off's models/model_000050000.pt snapshots),
# so each energy pairs with the final held-out return the choice rule and the report compare:
#   qcsane plot pareto docs/results/sparse-halfcheetah docs/results/halfcheetah-100k --step 50000 --out pareto.png
extends: halfcheetah.yaml
out: ../runs/sparse-halfcheetah
base:
  firing_penalty: sops
  firing_target: 0.7
grid:
  seed: [0, 1]
  variant: [qc-sane, popsan]
  firing_weight: [1.0, 10.0, 100.0]
smoke:
  out: ../runs/sparse-halfcheetah-smoke
