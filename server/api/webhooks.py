"""``GET /api/jobs/{job_id}/webhooks``: the job's webhook delivery log (admin only: a
webhook URL may carry its receiver's own secret)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from ..jobs import service, webhooks
from .auth import AdminDep
from .deps import DbDep, IdPath
from .schemas import ERRORS, UTCDatetime

router = APIRouter(prefix="/api/jobs", tags=["jobs"], responses=ERRORS)


class DeliveryOut(BaseModel):
    id: str
    url: str
    #: the event's kind: ``query``, ``hypothesis`` or ``finished``
    event: str
    #: ``pending`` (due at ``next_attempt_at``), ``delivered`` or ``failed``
    status: str
    attempts: int
    next_attempt_at: UTCDatetime | None
    last_status_code: int | None
    last_error: str | None
    #: one entry per attempt: ``attempt``, ``at``, ``ms``, ``status_code``, ``error``
    log: list[dict[str, Any]]
    created_at: UTCDatetime
    delivered_at: UTCDatetime | None


def _read(db, job_id: str) -> list[DeliveryOut]:
    with db.session() as s:
        service.get_job(s, job_id)  # 404 for a job that isn't there
    return [DeliveryOut(id=d.id, url=d.url, event=d.event, status=d.status,
                        attempts=d.attempts,
                        next_attempt_at=d.next_attempt_at if d.status == "pending" else None,
                        last_status_code=d.last_status_code, last_error=d.last_error,
                        log=d.log or [], created_at=d.created_at, delivered_at=d.delivered_at)
            for d in webhooks.delivery_log(db, job_id)]


@router.get("/{job_id}/webhooks", response_model=list[DeliveryOut],
            summary="The job's webhook deliveries, oldest first (admin)")
async def delivery_log(job_id: IdPath, who: AdminDep, db: DbDep) -> list[DeliveryOut]:
    return await run_in_threadpool(_read, db, job_id)

