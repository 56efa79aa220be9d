# Table III of the paper: sensitivity of QC_SANE (c = 3, kappa = {0.1, 0.5, 0.9}) on
# Walker2d to the number n of agents, at Table I's budget. Same studies as Table II.
#   qcsane sweep experiments/table3.yaml && qcsane report runs/table3
extends: table2.yaml
out: ../runs/table3
base:
  quantiles: [0.1, 0.5, 0.9]
grid:
  quantiles: null                # removes Table II's grid field
  n_agents: [2, 3, 4]
smoke:
  out: ../runs/table3-smoke
