#!/usr/bin/env bash
# Set up, then train QC_SANE on InvertedPendulum-v5 and evaluate it: about 6 minutes on this project's 2-core CPU.
# The quickstart's one deviation from the paper: hidden layers of 64 (Table I's 256 is qcsane train's default),
# so that a first run is minutes, not a quarter of an hour (docs/results.md: both sizes reach 1000 here); one torch
# thread: small layers gain little from a second, and a machine with other work loses much (README).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/qcsane train --env InvertedPendulum-v5 --variant qc-sane --seed 0 --out runs/quickstart --overwrite \
  --total-steps 10000 --steps-per-epoch 2000 --start-steps 1000 --update-after 1000 --hidden-sizes 64 64 --threads 1 "$@"
.venv/bin/qcsane evaluate runs/quickstart --episodes 5
