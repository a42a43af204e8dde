"""Domain errors as HTTP responses: every kind's status code, in one place."""

from __future__ import annotations

from fastapi import FastAPI, Request, status
from fastapi.responses import JSONResponse

from ..errors import Conflict, DomainError, Forbidden, Invalid, NotFound

#: the status each kind of domain error answers with
STATUS: dict[type[DomainError], int] = {
    NotFound: status.HTTP_404_NOT_FOUND,
    Forbidden: status.HTTP_403_FORBIDDEN,
    Conflict: status.HTTP_409_CONFLICT,
    Invalid: status.HTTP_422_UNPROCESSABLE_CONTENT,
}


def status_of(exc: DomainError) -> int:
    """The status of the nearest kind ``exc`` is (an unmapped kind is a server bug: 500)."""
    for kind in type(exc).__mro__:
        if kind in STATUS:
            return STATUS[kind]
    return status.HTTP_500_INTERNAL_SERVER_ERROR


async def domain_error(request: Request, exc: Exception) -> JSONResponse:
    """``{"detail": ...}`` with the error's status, like every other error of the API, and
    the error's ``code`` where it has one."""
    assert isinstance(exc, DomainError)
    body = {"detail": exc.detail} if exc.code is None else {"detail": exc.detail, "code": exc.code}
    return JSONResponse(body, status_code=status_of(exc))


def install(app: FastAPI) -> None:
    """Answer every domain error an endpoint raises with its HTTP status."""
    app.add_exception_handler(DomainError, domain_error)
