#!/usr/bin/env bash
# Create .venv at the repository root and install qcsane with its test extras.
# torch is pinned here (a CPU build on this project's machines); the package itself accepts torch>=2.1.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# QCSANE_TORCH_INDEX: another wheel index for torch (e.g. a CUDA build's), used by scripts/gpu_check.sh.
.venv/bin/python -m pip install -q "torch==${QCSANE_TORCH:-2.13.0}" ${QCSANE_TORCH_INDEX:+--index-url "$QCSANE_TORCH_INDEX"}
.venv/bin/python -m pip install -q -e ".[test]"
