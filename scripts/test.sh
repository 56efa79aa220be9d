#!/usr/bin/env bash
# Set up, then lint and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check src tests experiments
.venv/bin/ruff format --check src tests experiments
.venv/bin/mypy
MUJOCO_GL=${MUJOCO_GL:-egl} .venv/bin/python -m pytest tests --durations=15 "$@"
