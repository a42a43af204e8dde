#!/usr/bin/env bash
# The test command: lint, validate docker-compose.yml offline, run the suite. The suite runs
# inside a throwaway PostgreSQL 15 cluster (pg_virtualenv, from Debian's postgresql-common:
# it sets PGHOST, PGPORT, PGUSER, PGPASSWORD and PGDATABASE, and drops the cluster after),
# so the database tests run on SQLite and on PostgreSQL. Without pg_virtualenv the suite runs
# against whatever the PG* variables name, or skips the PostgreSQL tests when none is set
# (with ATIG_REQUIRE_POSTGRES=1, as CI sets it, they fail instead).
#
# --fast: the fast lane, the unit and service-level tests on SQLite only (about a minute):
# the tests marked slow (whole learning jobs, `atig serve` processes, long exhaustive
# checks), browser or postgres are left out, and no cluster is started. Further arguments
# go to pytest.
set -euo pipefail
fast=0
if [ "${1:-}" = "--fast" ]; then
  fast=1
  shift
fi
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
.venv/bin/ruff check .
if [ -f docker-compose.yml ]; then
  .venv/bin/check-jsonschema --builtin-schema vendor.compose-spec docker-compose.yml
fi
pytest=(.venv/bin/python -m pytest -q)
if [ "$fast" = 1 ]; then
  # the two files it leaves out whole are not even collected: building the schema's cases
  # and importing the browser take ~10 s of the lane's CPU
  exec "${pytest[@]}" -m "not slow and not browser and not postgres" \
    --ignore=tests/test_schema.py --ignore=tests/test_web.py "$@"
fi
pytest+=(--durations=20 "$@")
if command -v pg_virtualenv >/dev/null 2>&1 && [ -x /usr/lib/postgresql/15/bin/postgres ]; then
  # -t: the cluster's files in a temporary directory even as root (two runs side by side do
  # not share /etc/postgresql/15/regress). fsync off: nothing here must outlive the run.
  exec pg_virtualenv -t -v 15 -o fsync=off -o max_connections=200 -- "${pytest[@]}"
fi
exec "${pytest[@]}"
