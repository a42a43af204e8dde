"""Retention: the job list by pages, and deleting what is no longer wanted (a finished job
and everything it stored; a map no job uses).

Pages are keyset pages, newest first: a page ends with a ``next_cursor`` that names the last
job on it (its creation time and id), and the next page starts after that job, however many
jobs were created or deleted meanwhile (an offset would skip or repeat jobs then).
"""

from __future__ import annotations

import base64
import binascii
import datetime as dt
from collections.abc import Sequence

from sqlalchemy import and_, delete, func, or_, select
from sqlalchemy.orm import defer

from ..db.models import (
    AnswerRow,
    DemonstrationRow,
    DemonstratorToken,
    EvaluationRow,
    HypothesisRow,
    Job,
    JobEvent,
    MapRow,
    ModelRow,
    UploadRow,
    WebhookDelivery,
)
from ..db.models import Query as QueryRow
from ..db.session import Database
from ..errors import Conflict, Invalid
from ..vocabulary import JobStatus
from .service import JobView, get_job, get_map, views_of
from .state import FINISHED

#: rows of a job, children before parents (demonstrations name answers or uploads, answers
#: queries)
JOB_ROWS = (JobEvent, DemonstrationRow, UploadRow, AnswerRow, QueryRow, HypothesisRow,
            ModelRow, EvaluationRow, WebhookDelivery, DemonstratorToken)
#: a page's size when the caller names none, and the most it may ask for
DEFAULT_PAGE = 50
MAX_PAGE = 500


def encode_cursor(job: Job) -> str:
    raw = f"{job.created_at.isoformat()}|{job.id}".encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[dt.datetime, str]:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        at, job_id = raw.split("|", 1)
        return dt.datetime.fromisoformat(at), job_id
    except (binascii.Error, UnicodeDecodeError, ValueError):
        raise Invalid("cursor is not one this server handed out (use a page's next_cursor "
                      "as it came)") from None


def list_page(db: Database, statuses: Sequence[JobStatus] = (), limit: int = DEFAULT_PAGE,
              cursor: str | None = None) -> tuple[list[JobView], str | None]:
    """Up to ``limit`` jobs (of ``statuses``, if given), newest first, after ``cursor``; and
    the cursor of the next page (None: this is the last). A job's history and ledger are
    left out of the read: a listing shows neither."""
    if not 1 <= limit <= MAX_PAGE:
        raise Invalid(f"limit must be between 1 and {MAX_PAGE}")
    q = select(Job).options(defer(Job.history))
    if statuses:
        q = q.where(Job.status.in_([str(s) for s in statuses]))
    if cursor is not None:
        at, job_id = decode_cursor(cursor)
        q = q.where(or_(Job.created_at < at, and_(Job.created_at == at, Job.id < job_id)))
    with db.session() as s:
        jobs = list(s.scalars(q.order_by(Job.created_at.desc(), Job.id.desc()).limit(limit + 1)))
        more = len(jobs) > limit
        jobs = jobs[:limit]
        return views_of(s, jobs), encode_cursor(jobs[-1]) if more else None


def delete_job(db: Database, job_id: str) -> None:
    """Delete a finished or cancelled job and everything stored for it; Conflict for a job
    that still runs or waits (cancel it first) or one another job borrows demonstrations
    from."""
    with db.session() as s:
        job = get_job(s, job_id)
        if job.status not in FINISHED:
            raise Conflict(f"job {job_id} is {job.status}: only a finished or cancelled job "
                           f"can be deleted (cancel it first: POST /api/jobs/{job_id}/cancel)")
        borrowers = list(s.scalars(select(Job.id).where(Job.demonstrations_from == job_id)))
        if borrowers:
            raise Conflict(f"job {job_id} lends its demonstrations to job(s) "
                           f"{', '.join(sorted(borrowers)[:5])}: delete those first")
        for row in JOB_ROWS:
            s.execute(delete(row).where(row.job_id == job_id))
        # conditional: a finished job never runs again, but the check and the delete are one
        if s.execute(delete(Job).where(Job.id == job_id, Job.status.in_(FINISHED))).rowcount != 1:
            s.rollback()
            raise Conflict(f"job {job_id} changed while it was being deleted; try again")


def delete_map(db: Database, map_id: str) -> None:
    """Delete a map no job uses; Conflict naming the jobs that use it otherwise."""
    with db.session() as s:
        get_map(s, map_id)
        users = s.scalar(select(func.count()).select_from(Job).where(Job.map_id == map_id))
        if users:
            some = list(s.scalars(select(Job.id).where(Job.map_id == map_id).limit(3)))
            raise Conflict(f"map {map_id} is used by {users} job(s) ({', '.join(some)}"
                           f"{', ...' if users > len(some) else ''}): delete those jobs first")
        s.execute(delete(MapRow).where(MapRow.id == map_id))
