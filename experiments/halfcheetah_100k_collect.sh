#!/usr/bin/env bash
# What each finished trial of experiments/halfcheetah-100k.yaml leaves in the repository, run from the main
# checkout while the study's directory still exists (its models/ snapshots go with the machine):
#   1. `qcsane sweep collect`: the done trials' small files into DEST, their best models into the zoo;
#   2. QC_SANE and PopSAN: `qcsane energy` of the 50,000-step snapshot (DEST/.../seed<N>/step050000, the
#      sparse study's off baseline, issue 48) and of every variant's zoo entry but SAC's (DEST/.../seed<N>);
#   3. PopSAN: the matched-quality snapshot (the rule of docs/results/halfcheetah.md: nearest the final
#      held-out return of QC_SANE's run of the same seed) as the zoo entry popsan/seed<N>-matched.
# Every step is skipped where its output exists, so the script is rerun after each trial; a PopSAN trial
# whose QC_SANE seed has not finished waits for it (named). Commit what it wrote.
#   bash experiments/halfcheetah_100k_collect.sh [STUDY_CHECKOUT (default ../study)] [DEST] [ZOO]
set -euo pipefail
study=${1:-../study}
dest=${2:-docs/results/halfcheetah-100k}
zoo=${3:-zoo}
q=${QCSANE:-.venv/bin/qcsane}
export OMP_NUM_THREADS=1
spec=$study/experiments/halfcheetah-100k.yaml
runs=$study/runs/halfcheetah-100k/HalfCheetah-v5
rc=0; "$q" sweep collect "$spec" "$dest" --zoo "$zoo" || rc=$?
[ "$rc" = 0 ] || [ "$rc" = 3 ] || exit "$rc"  # 3: trials not done yet (or one the zoo refused, named above): go on
final_return() {  # the last test round's held-out return in a metrics.csv
  .venv/bin/python -c 'import csv, sys; print(list(csv.DictReader(open(sys.argv[1])))[-1]["eval_return_heldout"])' "$1"
}
for run in "$runs"/*/seed*; do
  grep -qs '"status": "done"' "$run/trial.json" || continue
  variant=$(basename "$(dirname "$run")") seed=$(basename "$run")
  out=$dest/HalfCheetah-v5/$variant/$seed
  case $variant in qc-sane | popsan)
    [ -f "$out/step050000/energy.json" ] || "$q" energy "$run/models/model_000050000.pt" --episodes 10 --out "$out/step050000" ;;
  esac
  [ "$variant" = sac ] || [ -f "$out/energy.json" ] || "$q" energy "$zoo/HalfCheetah-v5/$variant/$seed" --episodes 10 --out "$out"
  if [ "$variant" = popsan ] && [ ! -d "$zoo/HalfCheetah-v5/popsan/$seed-matched" ]; then
    target=$dest/HalfCheetah-v5/qc-sane/$seed/metrics.csv
    if [ ! -d "$run/models" ]; then
      echo "popsan/$seed: no snapshots in $run (its models/ stayed on the machine it trained on): no matched entry"
    elif grep -qs '"status": "done"' "$dest/HalfCheetah-v5/qc-sane/$seed/trial.json"; then
      "$q" zoo add "$run" --zoo "$zoo" --match "$(final_return "$target")"
    else
      echo "popsan/$seed: its matched snapshot waits for qc-sane/$seed to finish (keep $run/models until then)"
    fi
  fi
done
