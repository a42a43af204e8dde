"""A job's stored state: its statuses, and the few writes every part of the service shares.

Every status change is one conditional UPDATE (:func:`transition`), so a job that has ended
(cancelled, most likely) is never written back to life by a step that was still running.

Steps are fenced by the job's ``claim``: a step takes the next number as it starts
(:func:`take_claim`) and each of its transactions ends with an UPDATE of the job conditioned
on that number (``transition(..., claim=n)``), rolled back if it matched nothing. A step that
stalled (a paused machine, a partition) while the queue gave the job to another worker finds
its claim gone at its next write and writes nothing more; on PostgreSQL the row lock that
UPDATE takes orders it against the other step's claim, so no write slips in between.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import func, select, update

from ..db.models import AnswerRow, DemonstrationRow, Job, Query, utcnow
from ..learning.effort import Effort
from ..learning.params import AtigParams
from ..vocabulary import FINISHED, UNFINISHED, Phase, QueryStatus
from .events import Finished, emit

#: the phase column's width
PHASE_LENGTH: int = Job.__table__.c.phase.type.length


def _fit(text: str, width: int) -> str:
    return text if len(text) <= width else text[:width - 1] + "…"


class ClaimLost(Exception):
    """Another step took the job over since this one started: this one writes nothing more."""


def take_claim(s, job_id: str) -> Any:
    """Claim an unfinished job for the step that starts now (any older step's writes stop
    matching): its status, revision and new claim, or None if it has ended."""
    return s.execute(update(Job).where(Job.id == job_id, Job.status.in_(UNFINISHED))
                     .values(claim=Job.claim + 1)
                     .returning(Job.status, Job.revision, Job.claim)
                     .execution_options(synchronize_session=False)).one_or_none()


def transition(s, job_id: str, *, returning: Any = None, claim: int | None = None,
               **values: Any) -> Any:
    """Update the job only while it is unfinished (one conditional UPDATE, so a cancel is
    never overwritten) and, given ``claim``, while that step still holds it; False if not.
    With ``returning`` (a column), the column's value after the update instead, None if
    not."""
    if (phase := values.get("phase")) is not None:  # a short line; reasons go elsewhere
        values["phase"] = _fit(phase.text if isinstance(phase, Phase) else phase, PHASE_LENGTH)
    # jobs loaded in the session keep the values they were read with (no in-place refresh)
    stmt = update(Job).where(Job.id == job_id, Job.status.in_(UNFINISHED))
    if claim is not None:
        stmt = stmt.where(Job.claim == claim)
    stmt = (stmt.values(updated_at=utcnow(), **values)
            .execution_options(synchronize_session=False))
    if returning is not None:
        return s.execute(stmt.returning(returning)).scalar_one_or_none()
    return s.execute(stmt).rowcount == 1


def hold(s, job_id: str, claim: int) -> bool:
    """End a step's transaction with its fence: an UPDATE of the job that matches only while
    the step's ``claim`` holds. True if it does; otherwise the transaction is rolled back and
    :class:`ClaimLost` raised, or False returned if the job has ended (cancelled, say)."""
    if transition(s, job_id, claim=claim):
        return True
    lost(s, job_id)
    return False


def lost(s, job_id: str) -> None:
    """After a step's conditional write matched nothing: roll its transaction back, and raise
    :class:`ClaimLost` if that was because another step holds the (unfinished) job."""
    s.rollback()
    if s.scalar(select(Job.status).where(Job.id == job_id)) in UNFINISHED:
        raise ClaimLost(job_id)


def close_open_queries(s, job_id: str) -> None:
    """A job that ended asks nothing more: its open queries become obsolete."""
    s.execute(update(Query).where(Query.job_id == job_id, Query.status == QueryStatus.OPEN)
              .values(status=QueryStatus.OBSOLETE))


def end_job(s, job_id: str, finished: Finished, claim: int | None = None, **values: Any) -> bool:
    """End an unfinished job as ``finished`` says in one transaction: the conditional update
    (its status, phase and error; given ``claim``, only while that step holds the job), its
    open queries closed, and the event. False if it had already ended (or the claim is gone)."""
    assert finished.status in FINISHED
    # rows in the order every other writer takes them (a step or an answer: queries, then
    # the job), or a cancel racing one of them deadlocks on PostgreSQL
    s.execute(select(Query.id).where(Query.job_id == job_id, Query.status == QueryStatus.OPEN)
              .order_by(Query.id).with_for_update())
    if (error := finished.job_error) is not None:
        values["error"] = error
    if not transition(s, job_id, status=finished.status, phase=finished.phase, claim=claim,
                      **values):
        return False
    close_open_queries(s, job_id)
    emit(s, job_id, finished)
    return True


def job_efforts(s, job_ids: Sequence[str]) -> dict[str, Effort]:
    """What each job has cost its demonstrator, counted by the database from the stored
    answers and demonstrations (two aggregate queries, however many jobs)."""
    answers = dict(s.execute(select(AnswerRow.job_id, func.count())
                             .where(AnswerRow.job_id.in_(job_ids)).group_by(AnswerRow.job_id)).all())
    demos = {j: (n, int(a or 0)) for j, n, a in s.execute(
        select(DemonstrationRow.job_id, func.count(),
               func.sum(func.json_array_length(DemonstrationRow.actions)))
        .where(DemonstrationRow.job_id.in_(job_ids)).group_by(DemonstrationRow.job_id))}
    return {j: Effort(answers=answers.get(j, 0), demonstrations=demos.get(j, (0, 0))[0],
                      actions=demos.get(j, (0, 0))[1]) for j in job_ids}


def job_effort(s, job_id: str) -> Effort:
    """What the job has cost its demonstrator, from the stored answers and demonstrations."""
    return job_efforts(s, [job_id])[job_id]


def word_key(word) -> str:
    return ",".join(str(int(a)) for a in word)


def params_from_job(job: Job) -> AtigParams:
    return AtigParams.from_flat(job.method, dict(job.params))
