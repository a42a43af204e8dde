"""Domain errors as HTTP responses: every kind's status code, in one place."""

from __future__ import annotations

import logging
import uuid

from fastapi import FastAPI, Request, status
from fastapi.responses import JSONResponse

from ..errors import Busy, Conflict, DomainError, Forbidden, Invalid, NotFound
from ..jobs.transient import is_transient

log = logging.getLogger("atig")
#: how soon a client may try again after the database failed a request (503)
RETRY_AFTER_SECONDS = 1

#: the status each kind of domain error answers with
STATUS: dict[type[DomainError], int] = {
    NotFound: status.HTTP_404_NOT_FOUND,
    Forbidden: status.HTTP_403_FORBIDDEN,
    Conflict: status.HTTP_409_CONFLICT,
    Invalid: status.HTTP_422_UNPROCESSABLE_CONTENT,
    Busy: status.HTTP_429_TOO_MANY_REQUESTS,
}


def status_of(exc: DomainError) -> int:
    """The status of the nearest kind ``exc`` is (an unmapped kind is a server bug: 500)."""
    for kind in type(exc).__mro__:
        if kind in STATUS:
            return STATUS[kind]
    return status.HTTP_500_INTERNAL_SERVER_ERROR


async def domain_error(request: Request, exc: Exception) -> JSONResponse:
    """``{"detail": ...}`` with the error's status, like every other error of the API, and
    the error's ``code`` where it has one (and a ``Retry-After`` with a 429)."""
    assert isinstance(exc, DomainError)
    body = {"detail": exc.detail} if exc.code is None else {"detail": exc.detail, "code": exc.code}
    headers = {"Retry-After": str(exc.retry_after)} if isinstance(exc, Busy) else None
    return JSONResponse(body, status_code=status_of(exc), headers=headers)


async def unexpected_error(request: Request, exc: Exception) -> JSONResponse:
    """An error no route expected, as JSON like every other: 503 with ``Retry-After`` when the
    database failed (a dropped connection, a lock timeout: trying again will do), else 500
    with an incident number that the server log has next to the traceback."""
    if is_transient(exc):
        log.warning("%s %s: the database failed (%s)", request.method, request.url.path, exc)
        return JSONResponse({"detail": "the database is unavailable for a moment; try again",
                             "code": "database_unavailable"},
                            status_code=status.HTTP_503_SERVICE_UNAVAILABLE,
                            headers={"Retry-After": str(RETRY_AFTER_SECONDS)})
    incident = uuid.uuid4().hex[:8]
    log.error("%s %s: internal error (incident %s)", request.method, request.url.path,
              incident, exc_info=exc)
    return JSONResponse({"detail": f"internal error (incident {incident})",
                         "code": "internal_error"},
                        status_code=status.HTTP_500_INTERNAL_SERVER_ERROR)


def install(app: FastAPI) -> None:
    """Answer every domain error an endpoint raises with its HTTP status, and any other
    error as JSON too."""
    app.add_exception_handler(DomainError, domain_error)
    app.add_exception_handler(Exception, unexpected_error)
