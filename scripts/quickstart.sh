#!/usr/bin/env bash
# Set up, then train QC_SANE on InvertedPendulum-v5 (about 13 minutes on a quiet 2-core CPU) and evaluate it.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/qcsane train --env InvertedPendulum-v5 --variant qc-sane --seed 0 --out runs/quickstart --overwrite \
  --total-steps 10000 --steps-per-epoch 2000 --start-steps 1000 --update-after 1000 "$@"
.venv/bin/qcsane evaluate runs/quickstart --episodes 5
