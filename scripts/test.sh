#!/usr/bin/env bash
# The whole test suite: set up if needed, then pytest on both cores (one test file per
# worker, so module fixtures are built once).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m pytest -n 2 --dist=loadfile "$@"
