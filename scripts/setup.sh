#!/usr/bin/env bash
# Create ./.venv with the `atig` command in it. `--dev` adds the test tools and the optional
# MiniGrid and Gymnasium (`gym`: the reward bundle's environment, stable-baselines3) extras (and, through apt-get when they are missing, Chromium for the browser tests
# and PostgreSQL 15 for the database tests); `--bench` adds the comparators the benchmarks run against (AALpy,
# imitation). They combine: `--dev --bench`; on an existing .venv, `--bench` alone adds the
# comparators to what is there.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
extras=()
dev=0
for arg in "$@"; do
  case "$arg" in
    --dev) extras+=(dev minigrid gym); dev=1 ;;
    --bench) extras+=(bench) ;;
    *) echo "usage: bash scripts/setup.sh [--dev] [--bench]" >&2; exit 2 ;;
  esac
done
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# torch first, pinned: the CPU build (anything unpinned may pull a multi-GB CUDA build)
.venv/bin/python -m pip install --quiet torch==2.13.0
if [ ${#extras[@]} -gt 0 ]; then
  .venv/bin/python -m pip install --quiet -e ".[$(IFS=,; echo "${extras[*]}")]"
else
  .venv/bin/python -m pip install --quiet -e .
fi
if [ "$dev" = 1 ] && [ ! -x /usr/bin/chromium ] && command -v apt-get >/dev/null 2>&1; then
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
    || echo "warning: could not install chromium; browser tests will be skipped" >&2
fi
# PostgreSQL 15 for the tests: scripts/test.sh runs the suite inside a throwaway cluster
# (pg_virtualenv, from postgresql-common); Debian 12's postgresql-15 is the server
if [ "$dev" = 1 ] && command -v apt-get >/dev/null 2>&1 \
   && { ! command -v pg_virtualenv >/dev/null 2>&1 || [ ! -x /usr/lib/postgresql/15/bin/postgres ]; }; then
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql-15 \
     postgresql-common >/dev/null) \
    || echo "warning: could not install PostgreSQL 15; the PostgreSQL tests will be skipped" \
            "(or fail, with ATIG_REQUIRE_POSTGRES=1)" >&2
fi
# Graphviz lays out the DFA drawings (`dot -Tsvg`); without it the server draws them itself
if ! command -v dot >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq graphviz >/dev/null) \
    || echo "warning: could not install graphviz; DFA drawings use the built-in layout" >&2
fi
echo "ready: $(pwd)/.venv/bin/atig"
