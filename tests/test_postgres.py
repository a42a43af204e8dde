"""The PostgreSQL test wiring: a fresh database per test, dropped after it even with sessions
still open; the URL built from the PG* variables; a missing server skips the PostgreSQL tests,
or fails them when ATIG_REQUIRE_POSTGRES=1 (CI), never passing them silently."""

from __future__ import annotations

import os
import subprocess
import sys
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


def _probe(require: str | None) -> subprocess.CompletedProcess:
    """Run one PostgreSQL test in a child pytest with no PG* variables at all."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PG")}
    env.pop("ATIG_REQUIRE_POSTGRES", None)
    if require is not None:
        env["ATIG_REQUIRE_POSTGRES"] = require
    test = f"{Path(__file__).name}::test_each_database_is_fresh_empty_and_its_own"
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rsf", "-p", "no:cacheprovider",
                           test], cwd=ROOT / "tests", env=env, capture_output=True, text=True,
                          timeout=120)


def test_without_postgresql_the_tests_skip_and_say_why():
    r = _probe(None)
    assert r.returncode == 0, r.stdout[-2000:]
    assert "1 skipped" in r.stdout and "PGHOST is not set" in r.stdout, r.stdout[-2000:]


def test_with_atig_require_postgres_a_missing_server_fails_them():
    r = _probe("1")
    assert r.returncode == 1, r.stdout[-2000:]
    assert "1 error" in r.stdout or "1 failed" in r.stdout, r.stdout[-2000:]
    assert "ATIG_REQUIRE_POSTGRES=1 but PGHOST is not set" in r.stdout, r.stdout[-2000:]
    assert "skipped" not in r.stdout
