#!/usr/bin/env bash
# The test command: lint, validate docker-compose.yml offline, run the suite. The suite runs
# inside a throwaway PostgreSQL 15 cluster (pg_virtualenv, from Debian's postgresql-common:
# it sets PGHOST, PGPORT, PGUSER, PGPASSWORD and PGDATABASE, and drops the cluster after),
# so the database tests run on SQLite and on PostgreSQL. Without pg_virtualenv the suite runs
# against whatever the PG* variables name, or skips the PostgreSQL tests when none is set
# (with ATIG_REQUIRE_POSTGRES=1, as CI sets it, they fail instead).
#
# --fast: the fast lane, the unit and service-level tests on SQLite only (about two minutes,
# in two processes when pytest-xdist is installed):
# the tests marked slow (whole learning jobs, `atig serve` processes, long exhaustive
# checks), browser or postgres are left out, and no cluster is started. Further arguments
# go to pytest.
set -euo pipefail
fast=0
inside=0  # --in-cluster: this script, run again inside the throwaway cluster
case "${1:-}" in
  --fast) fast=1; shift ;;
  --in-cluster) inside=1; shift ;;
esac
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
if [ "$inside" = 0 ]; then
  .venv/bin/ruff check .
  if [ -f docker-compose.yml ]; then
    .venv/bin/check-jsonschema --builtin-schema vendor.compose-spec docker-compose.yml
  fi
fi
pytest=(.venv/bin/python -m pytest -q)
#: the fast lane's tests: in-process, no server processes, no browser, no database server
unit="not slow and not browser and not postgres"
# they share no state (each makes its own files and ports), so they run in two processes
parallel=()
if .venv/bin/python -c "import xdist" 2>/dev/null; then
  parallel=(-n 2)
fi
if [ "$fast" = 1 ]; then
  # the two files it leaves out whole are not even collected: building the schema's cases
  # and importing the browser take ~10 s of the lane's CPU
  exec "${pytest[@]}" "${parallel[@]}" -m "$unit" --ignore=tests/test_schema.py \
    --ignore=tests/test_web.py "$@"
fi
if [ "$inside" = 0 ] && command -v pg_virtualenv >/dev/null 2>&1 \
   && [ -x /usr/lib/postgresql/15/bin/postgres ]; then
  # -t: the cluster's files in a temporary directory even as root (two runs side by side do
  # not share /etc/postgresql/15/regress). fsync off: nothing here must outlive the run.
  exec pg_virtualenv -t -v 15 -o fsync=off -o max_connections=200 -- \
    bash "$0" --in-cluster "$@"
fi
# The full suite in two parts: the fast lane's tests in two processes, then the rest in one
# (server processes, training jobs, the browser and PostgreSQL restarts would only slow
# each other down, and some of them time what they watch). Each prints its slowest tests.
first=0
"${pytest[@]}" "${parallel[@]}" -m "$unit" --durations=10 "$@" || first=$?
rest=0
"${pytest[@]}" -m "not ($unit)" --durations=20 "$@" || rest=$?
# 5 is pytest's "nothing selected": fine for one part when arguments narrow the run
if [ "$first" = 5 ] && [ "$rest" = 5 ]; then exit 5; fi
[ "$first" = 5 ] && first=0
[ "$rest" = 5 ] && rest=0
exit $(( first != 0 ? first : rest ))
