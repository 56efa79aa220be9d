#!/usr/bin/env bash
# The attack study of docs/results/halfcheetah.md by the field protocol (`qcsane attack --protocol field`:
# 20 episodes per cell, PGD 20 steps x 4 restarts, random search 80 candidates, SPSA, robust Sarsa scanned
# over 2 x 2 settings) on every finished trial of qc-sane, qc-sane-mse, popsan and sac in RUNS: first each
# model at HalfCheetah's standard eps (0.15), then at 0.5x and 1.5x; with MATCH, each run's snapshot whose
# held-out return is nearest MATCH too (in RUN/matched/). Each cell is saved when it is done and a rerun
# computes only the missing ones, so the script resumes where it was stopped. SPSA, the costliest, goes last.
# About 1.7 hours per model and eps on one core of this project's 2-core CPU (docs/speed.md).
#   bash experiments/halfcheetah_attacks.sh runs/halfcheetah [MATCH]
set -euo pipefail
runs=${1:?usage: bash experiments/halfcheetah_attacks.sh RUNS [MATCH]}
match=${2:-}
q=${QCSANE:-$(dirname "$0")/../.venv/bin/qcsane}
export OMP_NUM_THREADS=1
methods=(--method random mad critic rs sarsa spsa)
for eps in standard all; do  # all: the protocol's 0.5x, standard and 1.5x (the standard cells are kept)
  radii=(); [ "$eps" = standard ] && radii=(--eps standard)
  for variant in qc-sane qc-sane-mse popsan sac; do
    for run in "$runs"/HalfCheetah-v5/"$variant"/seed*; do
      grep -qs '"status": "done"' "$run/trial.json" || continue  # trained to the end and evaluated
      "$q" attack "$run" --protocol field "${radii[@]}" "${methods[@]}"
      if [ -n "$match" ]; then "$q" attack "$run" --protocol field "${radii[@]}" "${methods[@]}" --match "$match"; fi
    done
  done
done
