#!/usr/bin/env bash
# On a GPU machine, from the repository with nothing installed beyond what this script installs:
# set up .venv with a CUDA build of torch, run the CUDA tests, time the update on the GPU in fp32,
# tf32 and bf16 (every backend, against the reference), train Walker2d-v5 briefly, print one table.
# About 5-8 minutes. Usage: bash scripts/gpu_check.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/gpu_check}
mkdir -p "$out"
# torch from the default index is a CUDA build on Linux x86-64; QCSANE_TORCH_INDEX picks another wheel index.
QCSANE_TORCH_INDEX=${QCSANE_TORCH_INDEX:-} bash scripts/setup.sh
.venv/bin/python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device visible to torch')"
export PYTHONUNBUFFERED=1 MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/python -m pytest tests/test_cuda.py tests/test_precision.py -q 2>&1 | tee "$out/tests.log"
.venv/bin/qcsane bench --device cuda --json --repeats 7 --inner 20 --precision fp32 tf32 bf16 > "$out/bench.json"
steps=4000
.venv/bin/qcsane train --env Walker2d-v5 --seed 0 --device cuda --precision bf16 --backend compiled-update \
  --total-steps "$steps" --steps-per-epoch 2000 --start-steps 1000 --update-after 1000 --num-test-episodes 2 \
  --no-progress --no-tensorboard --overwrite --out "$out/walker" > "$out/train.log" 2>&1
.venv/bin/python - "$out" <<'PY'
import csv, json, sys
out = sys.argv[1]
b = json.load(open(f"{out}/bench.json"))
print(f"\n{b['device']}, torch {b['torch']}; Walker2d sizes, n=3, c=3, batch 256")
print(f"{'variant':<26} {'ms/update':>10} {'updates/s':>10} {'x reference':>12}")
for name, ms in b["variants_ms_per_update"].items():
    print(f"{name:<26} {ms:>10.2f} {1e3 / ms:>10.0f} {b['speedup'][name]:>11.2f}x")
print(f"{'reference':<26} {b['reference_ms_per_update']:>10.2f} {1e3 / b['reference_ms_per_update']:>10.0f}")
rows = list(csv.DictReader(open(f"{out}/walker/metrics.csv")))
print(f"Walker2d-v5 training, bf16, compiled-update: {rows[-1]['fps']} steps/s in the last epoch, "
      f"test return {float(rows[-1]['eval_return_selected']):.1f} at step {rows[-1]['step']}")
PY
