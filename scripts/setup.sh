#!/usr/bin/env bash
# Create ./.venv with the `atig` command in it. `--dev` adds the test tools (and Chromium
# for the browser tests, through apt-get when it is missing).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# torch first, pinned: the CPU build (anything unpinned may pull a multi-GB CUDA build)
.venv/bin/python -m pip install --quiet torch==2.13.0
if [ "${1:-}" = "--dev" ]; then
  .venv/bin/python -m pip install --quiet -e '.[dev]'
  if [ ! -x /usr/bin/chromium ] && command -v apt-get >/dev/null 2>&1; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
      || echo "warning: could not install chromium; browser tests will be skipped" >&2
  fi
else
  .venv/bin/python -m pip install --quiet -e .
fi
echo "ready: $(pwd)/.venv/bin/atig"
