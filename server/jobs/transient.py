"""Errors of the database rather than of a job: a dropped connection, a restart, a lock or
statement timeout, a deadlock, SQLite's "database is locked". A step that meets one is run
again (with :data:`BACKOFF`); it never fails its job, whose stored state is intact (every
write of a step is one transaction)."""

from __future__ import annotations

import sqlite3

from sqlalchemy import exc as sa_exc

#: seconds between a step's tries after a transient error (about a minute in all; then the
#: step is left to the next one: the worker's sweep, or the in-process runner's next round)
BACKOFF: tuple[float, ...] = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 8.0, 8.0, 8.0, 8.0, 8.0)


def _one(e: BaseException) -> bool:
    if isinstance(e, sa_exc.DBAPIError) and e.connection_invalidated:
        return True
    if isinstance(e, sa_exc.TimeoutError | sa_exc.DisconnectionError):
        return True  # the pool had no connection to give
    if isinstance(e, sqlite3.OperationalError):
        text = str(e).lower()
        return "locked" in text or "busy" in text
    try:
        import psycopg
    except ImportError:  # pragma: no cover - psycopg is a dependency
        return False
    # PostgreSQL's class 08 (connection), 40 (deadlock, serialization), 53 (resources),
    # 55P03 (lock timeout), 57 (shutdown, statement timeout) all arrive as OperationalError
    return isinstance(e, psycopg.OperationalError | psycopg.InterfaceError)


def is_transient(exc: BaseException) -> bool:
    """Whether ``exc`` (or what it was raised from) is the database's fault, not the job's."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, sa_exc.DBAPIError):
            if e.connection_invalidated or _one(e.orig):
                return True
        elif _one(e):
            return True
        e = e.__cause__ or e.__context__
    return False
