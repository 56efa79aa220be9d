#!/usr/bin/env bash
# Build the documentation site (MkDocs, strict: any warning fails) into site/ or the folder given.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/mkdocs ] || bash scripts/setup.sh
.venv/bin/mkdocs build --strict --site-dir "${1:-site}"
