"""Shared fixtures: a real server on loopback with a real database, SQLite or PostgreSQL.

The PostgreSQL server is the one the PG* variables name (PGHOST, PGPORT, PGUSER,
PGPASSWORD, PGDATABASE, as libpq reads them); `bash scripts/test.sh` makes a throwaway one
with pg_virtualenv. Each test that asks for ``postgres_url`` gets a database of its own,
created for it and dropped after. Without PGHOST those tests skip, unless
ATIG_REQUIRE_POSTGRES=1 (CI sets it): then a missing PostgreSQL is an error.
"""

from __future__ import annotations

import os
import secrets

import pytest
import torch

torch.set_num_threads(1)  # 2 threads ran ~22x slower on 2 cores for this workload

REQUIRE_POSTGRES = os.environ.get("ATIG_REQUIRE_POSTGRES") == "1"


def pg_server_url(database: str | None = None) -> str:
    """A SQLAlchemy URL (``postgresql+psycopg://user:password@host:port/db``) for the server
    the PG* variables name, with ``database`` (default PGDATABASE, else ``postgres``)."""
    from sqlalchemy.engine import URL

    host = os.environ["PGHOST"]
    port = int(os.environ["PGPORT"]) if os.environ.get("PGPORT") else None
    user = os.environ.get("PGUSER") or None
    password = os.environ.get("PGPASSWORD") or None
    database = database or os.environ.get("PGDATABASE") or "postgres"
    if host.startswith("/"):  # a Unix socket directory: libpq takes it as a query parameter
        query = {"host": host, **({"port": str(port)} if port else {})}
        url = URL.create("postgresql+psycopg", user, password, None, None, database, query)
    else:
        url = URL.create("postgresql+psycopg", user, password, host, port, database)
    return url.render_as_string(hide_password=False)


def _no_postgres(reason: str) -> None:
    if REQUIRE_POSTGRES:
        pytest.fail(f"ATIG_REQUIRE_POSTGRES=1 but {reason}", pytrace=False)
    pytest.skip(f"PostgreSQL test: {reason} (run `bash scripts/test.sh`, which starts a "
                "throwaway cluster, or set the PG* variables)")


def _admin_connection():
    import psycopg

    # libpq reads PGHOST, PGPORT, PGUSER, PGPASSWORD and PGDATABASE itself
    return psycopg.connect(dbname=os.environ.get("PGDATABASE") or "postgres", autocommit=True,
                           connect_timeout=10)


def drop_database(name: str) -> None:
    from psycopg import sql

    with _admin_connection() as conn:
        # a server or worker killed mid-test may leave sessions behind: end them first
        conn.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                     "WHERE datname = %s AND pid <> pg_backend_pid()", (name,))
        conn.execute(sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name)))


@pytest.fixture
def postgres_databases():
    """Make fresh, empty PostgreSQL databases: each call creates one and returns its SQLAlchemy
    URL; all of them are dropped after the test."""
    if not os.environ.get("PGHOST"):
        _no_postgres("PGHOST is not set")
    import psycopg
    from psycopg import sql

    made: list[str] = []

    def make() -> str:
        name = f"atig_{secrets.token_hex(6)}"
        try:
            with _admin_connection() as conn:
                conn.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name)))
        except psycopg.OperationalError as exc:
            # PGHOST is set, so a server was meant to be there: an error, never a skip
            pytest.fail(f"cannot reach the PostgreSQL server the PG* variables name: {exc}",
                        pytrace=False)
        made.append(name)
        return pg_server_url(name)

    yield make
    for name in made:
        drop_database(name)


@pytest.fixture
def postgres_url(postgres_databases) -> str:
    """A fresh, empty PostgreSQL database for this test (dropped after it), as a SQLAlchemy URL."""
    return postgres_databases()


@pytest.fixture
def backend() -> str:
    """The database a test runs on; tests that run on both parametrize it (service_helpers.
    BOTH_BACKENDS): ``sqlite`` or ``postgresql``."""
    return "sqlite"


@pytest.fixture
def new_database(request, backend, tmp_path):
    """Make fresh databases on ``backend``: each call returns the URL of a new one (a SQLite
    file under tmp_path, or a PostgreSQL database dropped after the test)."""
    if backend == "postgresql":
        return request.getfixturevalue("postgres_databases")
    assert backend == "sqlite", backend
    made = iter(range(1_000_000))
    return lambda: f"sqlite:///{tmp_path / f'atig{next(made)}.db'}"


@pytest.fixture
def db(new_database):
    """A fresh, migrated database on ``backend`` (the service layer's ``Database``)."""
    from server.db.session import Database

    database = Database(new_database())
    database.migrate()
    yield database
    database.engine.dispose()


@pytest.fixture
def database_url(new_database) -> str:
    """A fresh database on ``backend``, as a SQLAlchemy URL."""
    return new_database()


@pytest.fixture
def admin_token() -> str:
    return secrets.token_urlsafe(16)


@pytest.fixture
def live_server(request, tmp_path, admin_token, backend, monkeypatch):
    """An in-process server on loopback: its SQLite file under tmp_path, or (backend
    ``postgresql``) a fresh PostgreSQL database, taken from ATIG_DATABASE_URL as a deployment
    takes it."""
    from client.embedded import EmbeddedServer

    if backend == "postgresql":
        monkeypatch.setenv("ATIG_DATABASE_URL", request.getfixturevalue("postgres_url"))
    else:
        monkeypatch.delenv("ATIG_DATABASE_URL", raising=False)
    with EmbeddedServer(tmp_path / "data", admin_token) as srv:
        assert srv.app.state.db.engine.dialect.name == backend  # the database meant, not a default
        yield srv
