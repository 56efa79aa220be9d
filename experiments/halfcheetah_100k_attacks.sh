#!/usr/bin/env bash
# The attack grids of issue 45 on the HalfCheetah-v5 100,000-step models, by the field protocol of
# docs/results/attacks.md (`qcsane attack --protocol field --eps standard`: eps 0.15, 20 episodes per cell on
# distinct reset seeds, PGD 20 x 4, random search 80 candidates, the critic attack, robust Sarsa scanned over
# 2 x 2 settings with its convergence check), on the zoo entries, so no model is retrained:
#   - every variant's entry, seed-major (seed 0's four models first), into DEST/HalfCheetah-v5/<variant>/seed<N>/;
#     SPSA (the costliest, 80 evaluations per action like the others) only on seed 0, one model per variant;
#   - PopSAN's matched-quality entry (popsan/seed<N>-matched, the rule of docs/results/halfcheetah.md) into
#     DEST/.../popsan/seed<N>/matched/; QC_SANE's model at that quality is its final one, already attacked.
# An entry not in the zoo yet (its trial still training) is skipped. Each cell is saved when it is done and a
# rerun computes only the missing ones, so the script resumes where it was stopped; rerun it as trials finish.
# About 40 minutes per model on one core with a training on the other (docs/results/attacks.md, 100,000 steps).
#   bash experiments/halfcheetah_100k_attacks.sh [ZOO (default zoo)] [DEST (default docs/results/halfcheetah-100k)]
set -euo pipefail
zoo=${1:-zoo}
dest=${2:-docs/results/halfcheetah-100k}
q=${QCSANE:-$(dirname "$0")/../.venv/bin/qcsane}
export OMP_NUM_THREADS=1
[ -d "$zoo/HalfCheetah-v5" ] || { echo "halfcheetah_100k_attacks.sh: no $zoo/HalfCheetah-v5 (give the zoo folder)" >&2; exit 2; }
grid=(--protocol field --eps standard)
methods=(random mad critic rs sarsa)
for seed in 0 1 2 3; do
  for variant in qc-sane qc-sane-tqc popsan sac; do
    entry=$zoo/HalfCheetah-v5/$variant/seed$seed
    [ -f "$entry/entry.json" ] || continue
    spsa=(); [ "$seed" = 0 ] && spsa=(spsa)
    "$q" attack "$entry" "${grid[@]}" --method "${methods[@]}" "${spsa[@]}" --out "$dest/HalfCheetah-v5/$variant/seed$seed"
  done
  matched=$zoo/HalfCheetah-v5/popsan/seed$seed-matched
  [ -f "$matched/entry.json" ] || continue
  "$q" attack "$matched" "${grid[@]}" --method "${methods[@]}" --out "$dest/HalfCheetah-v5/popsan/seed$seed/matched"
done
