"""A job's events: one payload per kind (the ``data`` of what ``GET /api/jobs/{id}/events``
streams), and the one way they are stored (:func:`emit`, or :func:`row` for a Core insert)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

from sqlalchemy import event as sa_event
from sqlalchemy import select
from sqlalchemy.orm import Session

from ..db.models import Job, JobEvent
from ..learning.effort import Effort
from ..vocabulary import Doing, EventKind, JobStatus, Phase, QueryKind
from . import outbox


class Event:
    name: ClassVar[EventKind]  # its kind: the SSE event's name

    def data(self) -> dict[str, Any]:
        return asdict(self)  # type: ignore[call-overload]


@dataclass(frozen=True)
class Status(Event):
    """The job's status or phase changed; ``stage`` is the phase for programs."""

    name = EventKind.STATUS
    status: JobStatus
    phase: Phase

    def data(self) -> dict[str, Any]:
        return {"status": self.status, "phase": self.phase.text, "stage": asdict(self.phase)}


@dataclass(frozen=True)
class Asked(Event):
    name = EventKind.QUERY
    key: str
    kind: QueryKind
    word: list[int] | None
    purpose: str


@dataclass(frozen=True)
class Answered(Event):
    name = EventKind.ANSWER
    query_id: str
    kind: QueryKind
    word: list[int] | None
    accepted: bool
    demonstrations: int


@dataclass(frozen=True)
class Conflicted(Event):
    """Answers disagree on ``words``."""

    name = EventKind.CONFLICT
    reason: str
    words: list[list[int]]


@dataclass(frozen=True)
class EffortSpent(Event):
    name = EventKind.EFFORT
    effort: Effort

    def data(self) -> dict[str, Any]:
        return self.effort.to_dict()


@dataclass(frozen=True)
class Hypothesized(Event):
    name = EventKind.HYPOTHESIS
    iteration: int
    id: int
    states: int


@dataclass(frozen=True)
class Progress(Event):
    """A training run's success ratio at gradient step ``step``."""

    name = EventKind.PROGRESS
    iteration: int
    step: int
    success_ratio: float


@dataclass(frozen=True)
class Verdict:
    """How the learner's own rule ended a job."""

    success_ratio: float | None
    reason: str
    confirmed_by: str | None
    effort: Effort
    dfa: dict[str, Any] | None


@dataclass(frozen=True)
class Finished(Event):
    """The job ended: by the learner's ``verdict``, or cancelled, or failed with ``error``."""

    name = EventKind.FINISHED
    status: JobStatus
    error: str | None = None
    verdict: Verdict | None = None

    def data(self) -> dict[str, Any]:
        v = self.verdict
        return ({"status": self.status} | ({} if self.error is None else {"error": self.error})
                | ({} if v is None else {**asdict(v), "effort": v.effort.to_dict()}))

    @property
    def phase(self) -> Phase:
        if self.verdict is not None:
            return Phase(Doing.FINISHED, reason=self.verdict.reason)
        return Phase(Doing.CANCELLED if self.status is JobStatus.CANCELLED else Doing.FAILED)

    @property
    def job_error(self) -> str | None:
        """The job's ``error``: why it failed (None unless it did)."""
        failed = self.verdict is not None and self.status is JobStatus.FAILED
        return self.verdict.reason if failed else self.error  # type: ignore[union-attr]


def row(job_id: str, event: Event) -> dict[str, Any]:
    """The stored row of ``event`` (for an insert of the events table)."""
    return {"job_id": job_id, "kind": event.name.value, "data": event.data()}


#: ``Session.info`` key of the events a transaction will store as it commits
_PENDING = "atig_events"


def emit(s, job_id: str, event: Event) -> None:
    """Store ``event`` in the session's transaction (it streams once that commits), and
    the deliveries of it to the job's webhooks (:mod:`server.jobs.outbox`).

    It is inserted as the transaction commits, after its job's row is locked: the events of
    one job then take their ids in the order they commit. Streams read "the job's events
    after the last id sent", and PostgreSQL hands out ids as rows are inserted, not as they
    commit: an event inserted early in a long transaction and committed after another
    transaction's later one would never reach an open or resumed stream. (The job's row is
    the last lock a transaction takes, as in every writer: queries first, then the job.
    An answer's event, a Core insert, comes after its UPDATE of the job.)"""
    s.info.setdefault(_PENDING, []).append((job_id, event))


@sa_event.listens_for(Session, "before_commit")
def _store_pending(s: Session) -> None:
    pending = s.info.pop(_PENDING, None)
    if not pending:
        return
    for job_id in sorted({job_id for job_id, _ in pending}):
        s.execute(select(Job.id).where(Job.id == job_id).with_for_update())
    for job_id, e in pending:
        stored = row(job_id, e)
        s.add(JobEvent(**stored))
        outbox.record(s, job_id, stored["kind"], stored["data"])


@sa_event.listens_for(Session, "after_rollback")
def _drop_pending(s: Session) -> None:
    s.info.pop(_PENDING, None)
