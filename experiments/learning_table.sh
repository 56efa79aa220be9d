#!/usr/bin/env bash
# The learning tables of docs/results.md: QC_SANE, PopSAN and SAC, 2 seeds each, one run per core.
# Usage: [VARIANTS="qc-sane popsan sac"] [PRECISION=fp32|bf16] bash experiments/learning_table.sh [inverted_pendulum|reacher] [OUT]
# Writes OUT/ENV/report.md (qcsane report: the table, curves.png) beside the runs.
set -euo pipefail
cd "$(dirname "$0")/.."
which=${1:-inverted_pendulum}
out=${2:-runs/learning}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
case "$which" in
  inverted_pendulum)
    env=InvertedPendulum-v5 target=1000
    budget=(--total-steps 20000 --steps-per-epoch 2000 --start-steps 1000 --update-after 1000) ;;
  reacher)
    env=Reacher-v5 target=
    budget=(--total-steps "${REACHER_STEPS:-15000}" --steps-per-epoch 2500 --start-steps 2500 --update-after 1000) ;;
  *) echo "unknown table $which" >&2; exit 2 ;;
esac
jobs=()
for variant in ${VARIANTS:-qc-sane popsan sac}; do
  for seed in 0 1; do
    jobs+=("$variant $seed")
  done
done
printf '%s\n' "${jobs[@]}" | xargs -P 2 -L 1 bash -c '
  .venv/bin/qcsane train --env '"$env"' --variant "$0" --seed "$1" --out '"$out"'/'"$env"'/"$0"-seed"$1" \
    --overwrite --no-progress --precision '"${PRECISION:-fp32}"' '"${budget[*]}"' > '"$out"'/'"$env"'-"$0"-seed"$1".log 2>&1'
# the table (held-out test return, the published one beside it, first step reaching the target) and the curves
.venv/bin/qcsane report "$out/$env" ${target:+--target "$target"}
