"""Bearer tokens (one admin token, and per-job demonstrator tokens "<job_id>.<secret>") and
what their callers may reach, as the dependencies a route takes in its signature: ``AdminDep``,
``JobCallerDep`` (the job of the path), ``MapReaderDep``; 403 before the handler runs.

Only SHA-256 digests are stored; comparisons are constant-time.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from ..db.models import DemonstratorToken, Job, Secret
from ..errors import Forbidden
from ..jobs.service import Caller, authorize, authorize_map
from .deps import DbDep, IdPath

ADMIN_SECRET = "admin_token_sha256"
bearer = HTTPBearer(auto_error=False, description="admin token, or a job's demonstrator token")


def digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    return secrets.token_urlsafe(24)


def ensure_admin_token(db, configured: str | None) -> str | None:
    """Store the admin token's digest; returns a newly generated token (None if not new)."""
    with db.session() as s:
        if not configured and s.get(Secret, ADMIN_SECRET) is not None:
            return None
        token = configured or new_token()
        s.merge(Secret(name=ADMIN_SECRET, value=digest(token)))
        return None if configured else token


#: where the request gate leaves the principal it found (so the token is looked up once)
PRINCIPAL_SCOPE_KEY = "atig.principal"


def authenticate(db, token: str) -> Caller | None:
    """The principal a bearer token stands for, or None for an unknown token."""
    given = digest(token)
    with db.session() as s:
        admin = s.get(Secret, ADMIN_SECRET)
        if admin is not None and hmac.compare_digest(admin.value, given):
            return Caller(admin=True)
        job_id, _, rest = token.partition(".")
        if rest and len(job_id) <= 64:
            job = s.get(Job, job_id)
            if job is not None and hmac.compare_digest(job.token_hash, given):
                return Caller(admin=False, job_id=job_id)
            # a named demonstrator's (looked up by digest: the digest is the secret's stand-in)
            name = s.scalar(select(DemonstratorToken.name).where(
                DemonstratorToken.job_id == job_id, DemonstratorToken.token_hash == given))
            if job is not None and name is not None:
                return Caller(admin=False, job_id=job_id, demonstrator=name)
    return None


def unauthorized(detail: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, detail, headers={"WWW-Authenticate": "Bearer"})


async def principal(request: Request,
                    cred: HTTPAuthorizationCredentials | None = Depends(bearer)) -> Caller:
    """The caller, from the request gate's lookup (or, without the gate, looked up here)."""
    found = request.scope.get(PRINCIPAL_SCOPE_KEY)
    if isinstance(found, Caller):
        return found
    if cred is None or not cred.credentials:
        raise unauthorized("missing bearer token")
    who = await run_in_threadpool(authenticate, request.app.state.db, cred.credentials)
    if who is None:
        raise unauthorized("unknown token")
    return who


async def header_or_body_caller(request: Request, db, body_token: str | None) -> Caller:
    """The caller of a route whose token may come in the body instead (the release, which a
    closing page sends with ``navigator.sendBeacon``): with both, they must be the same."""
    header = request.headers.get("authorization")
    if header is None:
        if body_token is None:
            raise unauthorized("missing token (an Authorization header, or `token` in the body)")
        who = await run_in_threadpool(authenticate, db, body_token)
    else:
        scheme, _, given = header.partition(" ")
        given = given.strip()
        if body_token is not None and body_token != given:
            raise unauthorized("the body's token is not the bearer token")
        found = request.scope.get(PRINCIPAL_SCOPE_KEY)
        who = found if isinstance(found, Caller) else None
        if who is None and scheme.lower() == "bearer" and given:
            who = await run_in_threadpool(authenticate, db, given)
    if who is None:
        raise unauthorized("unknown token")
    return who


#: who calls: the admin or a job's demonstrator token (401 without a known token)
CallerDep = Annotated[Caller, Depends(principal)]


async def admin(who: CallerDep) -> Caller:
    if not who.admin:
        raise Forbidden("this needs the admin token")
    return who


async def job_caller(job_id: IdPath, who: CallerDep) -> Caller:
    authorize(who, job_id)
    return who


def map_reader(map_id: IdPath, who: CallerDep, db: DbDep) -> Caller:
    authorize_map(db, who, map_id)
    return who


#: the admin
AdminDep = Annotated[Caller, Depends(admin)]
#: the admin, or the token of the job the path names
JobCallerDep = Annotated[Caller, Depends(job_caller)]
#: the admin, or the token of a job on the map the path names
MapReaderDep = Annotated[Caller, Depends(map_reader)]
