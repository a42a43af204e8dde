"""Bearer tokens: one admin token, and per-job demonstrator tokens "<job_id>.<secret>".

Only SHA-256 digests are stored; comparisons are constant-time.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.concurrency import run_in_threadpool

from ..db.models import Job, Secret

ADMIN_SECRET = "admin_token_sha256"
bearer = HTTPBearer(auto_error=False, description="admin token, or a job's demonstrator token")


def digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    return secrets.token_urlsafe(24)


def ensure_admin_token(db, configured: str | None) -> str | None:
    """Store the admin token's digest; returns a newly generated token (None if not new)."""
    with db.session() as s:
        row = s.get(Secret, ADMIN_SECRET)
        if configured:
            if row is None:
                s.add(Secret(name=ADMIN_SECRET, value=digest(configured)))
            else:
                row.value = digest(configured)
            return None
        if row is not None:
            return None
        token = new_token()
        s.add(Secret(name=ADMIN_SECRET, value=digest(token)))
        return token


@dataclass(frozen=True)
class Principal:
    admin: bool
    job_id: str | None = None

    @property
    def name(self) -> str:
        return "admin" if self.admin else f"job:{self.job_id}"

    def require_admin(self) -> None:
        if not self.admin:
            raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs the admin token")

    def require_job(self, job_id: str) -> None:
        if not self.admin and self.job_id != job_id:
            raise HTTPException(status.HTTP_403_FORBIDDEN, "this token is for another job")


#: where the request gate leaves the principal it found (so the token is looked up once)
PRINCIPAL_SCOPE_KEY = "atig.principal"


def authenticate(db, token: str) -> Principal | None:
    """The principal a bearer token stands for, or None for an unknown token."""
    given = digest(token)
    with db.session() as s:
        admin = s.get(Secret, ADMIN_SECRET)
        if admin is not None and hmac.compare_digest(admin.value, given):
            return Principal(admin=True)
        job_id, _, rest = token.partition(".")
        if rest and len(job_id) <= 64:
            job = s.get(Job, job_id)
            if job is not None and hmac.compare_digest(job.token_hash, given):
                return Principal(admin=False, job_id=job_id)
    return None


async def principal(request: Request,
                    cred: HTTPAuthorizationCredentials | None = Depends(bearer)) -> Principal:
    """The caller, from the request gate's lookup (or, without the gate, looked up here)."""
    found = request.scope.get(PRINCIPAL_SCOPE_KEY)
    if isinstance(found, Principal):
        return found
    if cred is None or not cred.credentials:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing bearer token",
                            headers={"WWW-Authenticate": "Bearer"})
    who = await run_in_threadpool(authenticate, request.app.state.db, cred.credentials)
    if who is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "unknown token",
                            headers={"WWW-Authenticate": "Bearer"})
    return who
