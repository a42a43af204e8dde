#!/usr/bin/env bash
# The test command: lint, validate docker-compose.yml offline, run the suite.
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
.venv/bin/ruff check .
if [ -f docker-compose.yml ]; then
  .venv/bin/check-jsonschema --builtin-schema vendor.compose-spec docker-compose.yml
fi
.venv/bin/python -m pytest -q "$@"
