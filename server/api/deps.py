"""Shared request dependencies: the database, the settings, the executor, and the path and
id types (the caller and what it may reach: :mod:`server.api.auth`). ``XDep`` names are
``Annotated`` types a route parameter takes as is."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request

from ..db.session import Database
from ..jobs.executor import Executor
from ..settings import Settings

#: the largest integer a database column holds (ids, iterations); larger ones are refused
MAX_DB_INT = 2**63 - 1
ID_PATTERN = r"^[0-9A-Za-z_-]{1,64}$"
#: a job's, a map's or a query's id as it appears in a path
IdPath = Annotated[str, Path(min_length=1, max_length=64, pattern=ID_PATTERN)]


# plain reads of the app's state: async, so FastAPI calls them on the event loop instead of
# handing each to a worker thread
async def settings_of(request: Request) -> Settings:
    return request.app.state.settings


async def db_of(request: Request) -> Database:
    return request.app.state.db


async def executor_of(request: Request) -> Executor:
    return request.app.state.executor


SettingsDep = Annotated[Settings, Depends(settings_of)]
DbDep = Annotated[Database, Depends(db_of)]
ExecutorDep = Annotated[Executor, Depends(executor_of)]
