"""The PostgreSQL test wiring: a fresh database per test, dropped after it even with sessions
still open; the URL built from the PG* variables; a missing server skips the PostgreSQL tests,
or fails them when ATIG_REQUIRE_POSTGRES=1 (CI), never passing them silently."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import drop_database, pg_server_url
from sqlalchemy import create_engine, inspect, make_url, text

ROOT = Path(__file__).resolve().parents[1]


def _exists(name: str) -> bool:
    import psycopg

    with psycopg.connect(dbname=os.environ.get("PGDATABASE") or "postgres") as c:
        return c.execute("SELECT 1 FROM pg_database WHERE datname = %s", (name,)).fetchone() is not None


@pytest.mark.postgres
def test_each_database_is_fresh_empty_and_its_own(postgres_databases):
    a, b = postgres_databases(), postgres_databases()
    assert a != b
    assert make_url(a).get_backend_name() == "postgresql" and make_url(a).get_driver_name() == "psycopg"
    ea, eb = create_engine(a), create_engine(b)
    try:
        with ea.begin() as c:
            assert inspect(c).get_table_names() == []
            c.execute(text("CREATE TABLE t (x int)"))
        with eb.connect() as c:
            assert inspect(c).get_table_names() == []  # nothing leaks from a to b
            assert c.execute(text("SELECT current_database()")).scalar() == make_url(b).database
    finally:
        ea.dispose()
        eb.dispose()


@pytest.mark.postgres
def test_a_database_is_dropped_even_with_a_session_left_open(postgres_databases):
    url = postgres_databases()
    name = make_url(url).database
    left_open = create_engine(url).connect()  # as a killed server or worker leaves one
    left_open.execute(text("SELECT 1"))
    assert _exists(name)
    drop_database(name)
    assert not _exists(name)


def test_the_url_comes_from_the_pg_variables(monkeypatch):
    for k, v in {"PGHOST": "db.example.org", "PGPORT": "6543", "PGUSER": "at ig",
                 "PGPASSWORD": "p@ss/w:rd%", "PGDATABASE": "ignored"}.items():
        monkeypatch.setenv(k, v)
    url = make_url(pg_server_url("atig_x"))
    assert (url.drivername, url.host, url.port, url.username, url.password, url.database) == (
        "postgresql+psycopg", "db.example.org", 6543, "at ig", "p@ss/w:rd%", "atig_x")
    # a Unix socket directory goes in the query, as libpq takes it
    monkeypatch.setenv("PGHOST", "/var/run/postgresql")
    monkeypatch.delenv("PGPASSWORD")
    url = make_url(pg_server_url("atig_y"))
    assert url.host is None and url.password is None
    assert url.query == {"host": "/var/run/postgresql", "port": "6543"}


@pytest.fixture(scope="module")
def probes() -> dict[str | None, subprocess.CompletedProcess]:
    """One PostgreSQL test run in child pytests with no PG* variables at all, without and
    with ATIG_REQUIRE_POSTGRES=1 (side by side: each pays pytest's start-up)."""
    test = f"{Path(__file__).name}::test_each_database_is_fresh_empty_and_its_own"
    running = {}
    for require in (None, "1"):
        env = {k: v for k, v in os.environ.items()
               if not k.startswith("PG") and k != "ATIG_REQUIRE_POSTGRES"}
        if require is not None:
            env["ATIG_REQUIRE_POSTGRES"] = require
        running[require] = subprocess.Popen(
            [sys.executable, "-m", "pytest", "-q", "-rsf", "-p", "no:cacheprovider", test],
            cwd=ROOT / "tests", env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    done = {}
    for require, proc in running.items():
        out, _ = proc.communicate(timeout=120)
        done[require] = subprocess.CompletedProcess(proc.args, proc.returncode, out)
    return done


@pytest.mark.slow
def test_without_postgresql_the_tests_skip_and_say_why(probes):
    r = probes[None]
    assert r.returncode == 0, r.stdout[-2000:]
    assert "1 skipped" in r.stdout and "PGHOST is not set" in r.stdout, r.stdout[-2000:]


@pytest.mark.slow
def test_with_atig_require_postgres_a_missing_server_fails_them(probes):
    r = probes["1"]
    assert r.returncode == 1, r.stdout[-2000:]
    assert "1 error" in r.stdout or "1 failed" in r.stdout, r.stdout[-2000:]
    assert "ATIG_REQUIRE_POSTGRES=1 but PGHOST is not set" in r.stdout, r.stdout[-2000:]
    assert "skipped" not in r.stdout


# -- docker-compose.yml: the team install (scripts/test.sh validates it against the spec) -------
def _compose() -> dict:
    import yaml

    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_compose_runs_postgres_a_serving_web_process_and_two_workers_on_one_database():
    services = _compose()["services"]
    db, server = services["db"], services["server"]
    assert db["image"] == "postgres:15" and "pg_isready" in " ".join(db["healthcheck"]["test"])
    workers = {n: s for n, s in services.items() if s.get("command", [])[:2] == ["atig", "worker"]}
    assert sum(s.get("deploy", {}).get("replicas", 1) for s in workers.values()) >= 2, workers
    url = server["environment"]["ATIG_DATABASE_URL"]
    assert url.startswith("postgresql+psycopg://") and "@db:5432/" in url
    assert server["environment"]["ATIG_EXECUTOR"] == "procrastinate"
    assert server["command"][:2] == ["atig", "serve"]
    for name, s in [("server", server), *workers.items()]:
        assert s["environment"]["ATIG_DATABASE_URL"] == url, name
        assert s["depends_on"]["db"]["condition"] == "service_healthy", name
        assert s["healthcheck"]["test"][0] in ("CMD", "CMD-SHELL"), name
        assert s["image"] == server["image"], name  # one image, built once


def _worker_healthcheck(url: str) -> int:
    worker = next(s for s in _compose()["services"].values()
                  if s.get("command", [])[:2] == ["atig", "worker"])
    cmd = worker["healthcheck"]["test"]
    assert cmd[:2] == ["CMD", "python"]
    env = {**os.environ, "ATIG_DATABASE_URL": url}
    return subprocess.run([sys.executable, *cmd[2:]], env=env, capture_output=True,
                          timeout=60).returncode


@pytest.mark.postgres
def test_the_worker_healthcheck_passes_on_its_database_and_fails_without_it(postgres_url):
    assert _worker_healthcheck(postgres_url) == 0
    gone = make_url(postgres_url).set(database="atig_no_such_database")
    assert _worker_healthcheck(gone.render_as_string(hide_password=False)) != 0


#: a process that upgrades the schema once told to go (so that several go at the same moment)
_MIGRATE_ON_GO = """
import sys
import time
from server.db.session import Database
db = Database(sys.argv[1])
sys.stdin.readline()
db.migrate()
"""


@pytest.mark.postgres
def test_processes_starting_together_on_a_fresh_database_upgrade_it_once(postgres_databases):
    # web processes and workers all upgrade the schema as they start (docker compose starts
    # them together); without the upgrade lock two of them would both create the tables and
    # one would fail on a duplicate type (three fresh databases, six processes each: one
    # round alone does not always race)
    for url in [postgres_databases() for _ in range(3)]:
        procs = [subprocess.Popen([sys.executable, "-c", _MIGRATE_ON_GO, url], cwd=ROOT,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True) for _ in range(6)]
        time.sleep(4.0)  # all have imported everything and wait on stdin
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        outs = [p.communicate(timeout=120)[0] for p in procs]
        assert [p.returncode for p in procs] == [0] * 6, "\n".join(o[-1500:] for o in outs)
        eng = create_engine(url)
        try:
            with eng.connect() as c:
                assert c.scalar(text("SELECT COUNT(*) FROM alembic_version")) == 1
                assert "jobs" in inspect(c).get_table_names()
        finally:
            eng.dispose()
