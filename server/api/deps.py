"""Shared request dependencies: the database, the settings, the runner, the caller, and the
path and id types. ``XDep`` names are ``Annotated`` types a route parameter takes as is."""

from __future__ import annotations

from typing import Annotated, Protocol

from fastapi import Depends, Path, Request

from ..db.session import Database
from ..jobs.wakeups import QueryWakeups
from ..settings import Settings
from .auth import Principal, principal

#: the largest integer a database column holds (ids, iterations); larger ones are refused
MAX_DB_INT = 2**63 - 1
ID_PATTERN = r"^[0-9A-Za-z_-]{1,64}$"
#: a job's, a map's or a query's id as it appears in a path
IdPath = Annotated[str, Path(min_length=1, max_length=64, pattern=ID_PATTERN)]


class Runner(Protocol):
    """What the routes ask of whatever runs job steps (``app.state.runner``): the in-process
    ``JobRunner``, or the dispatcher that queues steps for workers."""

    def submit(self, job_id: str) -> None: ...

    def notify_answer(self, job_id: str, answer_id: int | None = None) -> None:
        """The job has a new answer (``answer_id``, stored through this process)."""
        ...

    def notify_cancel(self, job_id: str) -> None: ...

    def submit_evaluation(self, evaluation_id: str) -> None:
        """Run a stored pending evaluation (in this process's runner, or on a worker)."""
        ...

    #: what long polls wait on
    wakeups: QueryWakeups


# plain reads of the app's state: async, so FastAPI calls them on the event loop instead of
# handing each to a worker thread
async def settings_of(request: Request) -> Settings:
    return request.app.state.settings


async def db_of(request: Request) -> Database:
    return request.app.state.db


async def runner_of(request: Request) -> Runner | None:
    return request.app.state.runner


SettingsDep = Annotated[Settings, Depends(settings_of)]
DbDep = Annotated[Database, Depends(db_of)]
#: None where this process runs no jobs
RunnerDep = Annotated[Runner | None, Depends(runner_of)]
#: who calls: the admin or a job's demonstrator token (401 without a known token)
CallerDep = Annotated[Principal, Depends(principal)]
