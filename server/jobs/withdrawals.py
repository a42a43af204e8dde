"""Taking an answer back (DESIGN.md, "Taking an answer back"): only the token that gave it, only
while its job runs. The answer stays stored, marked withdrawn, and its query is too; the
query's key is set aside so what it asked can be asked again, and the job's next step gives
its session the withdrawal (:class:`~server.learning.protocol.Withdrawal`)."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import func, select, update

from ..db.models import AnswerRow, Job, utcnow
from ..db.models import Query as QueryRow
from ..db.session import Database
from ..errors import Conflict, Forbidden, NotFound
from ..vocabulary import UNFINISHED, QueryStatus
from .service import Caller, authorize

#: what follows a withdrawn query's key (then the answer's id): the key is free to ask again
SET_ASIDE = "~withdrawn:"


def set_aside(key: str, answer_id: int) -> str:
    """A withdrawn query's key (its own cut to fit the column, for a long word)."""
    return f"{key[:480]}{SET_ASIDE}{answer_id}"


def asked_key(key: str) -> str:
    """The key a query was asked with, withdrawn or not (a long word's cut short)."""
    return key.split(SET_ASIDE, 1)[0]


@dataclass(frozen=True)
class Withdrawn:
    query_id: str
    job_id: str
    #: False: it had been withdrawn before (the same request again)
    new: bool


def withdraw(db: Database, query_id: str, who: Caller) -> Withdrawn:
    """Take back the answer to ``query_id``: Forbidden for any token but the one that gave it,
    Conflict for a query with no answer or a job that has ended."""
    with db.session() as s:
        q = s.get(QueryRow, query_id)
        if q is None:
            raise NotFound(f"no query {query_id!r}")
        authorize(who, q.job_id)
        ans = s.scalar(select(AnswerRow).where(AnswerRow.query_id == q.id))
        if ans is None:
            raise Conflict(f"this query is {q.status}: it has no answer to take back")
        if (ans.voter or "") != who.name:
            raise Forbidden("only the token that gave an answer can take it back")
        if q.status == QueryStatus.WITHDRAWN:
            return Withdrawn(q.id, q.job_id, new=False)
        # only while the job runs (the job's row, locked by this UPDATE, orders the
        # withdrawal against a step that ends it)
        if s.execute(update(Job).where(Job.id == q.job_id, Job.status.in_(UNFINISHED))
                     .values(updated_at=utcnow())
                     .execution_options(synchronize_session=False)).rowcount != 1:
            s.rollback()
            raise Conflict("the job has ended: its answers stay as they are")
        newest = s.scalar(select(func.max(AnswerRow.id)).where(AnswerRow.job_id == q.job_id))
        moved = s.execute(update(QueryRow).where(
            QueryRow.id == q.id, QueryRow.status == QueryStatus.ANSWERED).values(
                status=QueryStatus.WITHDRAWN, key=set_aside(q.key, ans.id))
            .execution_options(synchronize_session=False))
        if moved.rowcount != 1:
            s.rollback()
            raise Conflict("the query changed meanwhile: try again")
        ans.withdrawn_at, ans.withdrawn_after = utcnow(), newest
        return Withdrawn(q.id, q.job_id, new=True)
