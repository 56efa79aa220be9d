#!/usr/bin/env bash
# The Hopper-v5 result of docs/results.md: the sweep of experiments/hopper.yaml (QC_SANE, PopSAN,
# SAC x 3 seeds, 30,000 steps, robustness grid of each best model), then its report, the
# side-by-side comparison of the seed-0 models, the acting-agent map of a QC_SANE run, and a
# copy of the small result files into docs/results/hopper/.
# About 75 minutes on this project's 2-core CPU (two trials at a time, one thread each).
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
q=.venv/bin/qcsane
$q sweep experiments/hopper.yaml --workers "${WORKERS:-2}"
$q report runs/hopper
$q compare runs/hopper/Hopper-v5/{qc-sane,popsan,sac}/seed0 --labels QC_SANE PopSAN SAC \
  --sigmas 1 0.8 0.6 0.4 0.2 --seeds 10 --episodes 2 --out runs/hopper/compare_seed0
$q plot agents runs/hopper/Hopper-v5/qc-sane/seed0 --method tsne --out runs/hopper/agents_qc-sane_seed0.png
dest=docs/results/hopper
mkdir -p "$dest"
cp runs/hopper/{report.md,returns.csv,curves.csv,curves.png,robustness_hopper_v5.png,agents_qc-sane_seed0.png} "$dest"/
cp runs/hopper/compare_seed0/{compare_heatmap.png,compare_table.md} "$dest"/
for run in runs/hopper/Hopper-v5/*/seed*; do
  name=$(echo "${run#runs/hopper/Hopper-v5/}" | tr / _)
  cp "$run/metrics.csv" "$dest/metrics_$name.csv"
  cp "$run/robustness_summary.csv" "$dest/robustness_$name.csv"
done
echo "copied the result files to $dest"
