"""SQLAlchemy 2 typed models: everything a job needs to resume lives here."""

from __future__ import annotations

import datetime as dt
import uuid
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from ..vocabulary import JobStatus, QueryStatus

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def new_id() -> str:
    return uuid.uuid4().hex[:16]


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC).replace(tzinfo=None)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class Secret(Base):
    __tablename__ = "secrets"
    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(String(256))


class MapRow(Base):
    __tablename__ = "maps"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    height: Mapped[int] = mapped_column(Integer)
    width: Mapped[int] = mapped_column(Integer)
    grid: Mapped[list[Any]] = mapped_column(JSON)
    slip: Mapped[float] = mapped_column(Float, default=0.0)
    seed: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    #: the map's world (its JSON); null: the paper's
    world: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    #: labels given outright (rows of symbol or null); null: by the world's rule
    labels: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)


class Job(Base):
    __tablename__ = "jobs"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    map_id: Mapped[str] = mapped_column(ForeignKey("maps.id"))
    method: Mapped[str] = mapped_column(String(32))
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    demonstrations_from: Mapped[str | None] = mapped_column(ForeignKey("jobs.id"), nullable=True)
    #: the task given outright (method "irl"; task-file JSON, symbols by index); null: none
    task: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    status: Mapped[str] = mapped_column(String(16), default=JobStatus.QUEUED, index=True)
    phase: Mapped[str] = mapped_column(String(64), default="queued")
    iteration: Mapped[int] = mapped_column(Integer, default=0)
    success_ratio: Mapped[float | None] = mapped_column(Float, nullable=True)
    history: Mapped[list[Any]] = mapped_column(JSON, default=list)
    hypothesis_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    questions_asked: Mapped[int] = mapped_column(Integer, default=0)
    questions_answered: Mapped[int] = mapped_column(Integer, default=0)
    #: the newest answer id the runner has acted on (queries updated to match); leases wait
    #: for it to catch up, so a demonstrator never gets a query the job no longer needs
    answers_seen: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    #: the learning session's own decisions (AtigSession.export_ledger); loaded only when read
    #: (it grows with every answer, and most reads of a job are a lease or a status)
    ledger: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True, deferred=True)
    #: counts the ledger's writes: a process's kept session is current while the stored
    #: revision is the one its last write made (no need to read the ledger to know)
    revision: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    #: the step allowed to write the job: each step takes the next number as it starts, and
    #: every write it makes is conditioned on it (a step that stalled while another took the
    #: job over writes nothing more: ``server/jobs/state.py``)
    claim: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    token_hash: Mapped[str] = mapped_column(String(128))
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    #: URLs told of the job's events (its own and the server's ``ATIG_WEBHOOKS``; null: none)
    webhooks: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)
    #: the creator's words to the job's demonstrators (shown on the answer page)
    instructions: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow, onupdate=utcnow)


class Query(Base):
    __tablename__ = "queries"
    __table_args__ = (
        UniqueConstraint("job_id", "key", name="uq_queries_job_key"),
        Index("ix_queries_job_status", "job_id", "status", "seq"),
    )
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"))
    seq: Mapped[int] = mapped_column(Integer)
    #: a ``QueryKind``
    kind: Mapped[str] = mapped_column(String(16))
    #: what makes the query unique within its job, e.g. "m:0,1,2" or "d:0" or "c:1:0,1"
    key: Mapped[str] = mapped_column(String(512))
    word: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    purpose: Mapped[str] = mapped_column(String(128), default="")
    reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    demonstrations_wanted: Mapped[int] = mapped_column(Integer, default=0)
    #: for a free demonstration: the [row, col] the learner would like it to start from
    start: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    #: for an alternative query: the hypothesis it asks about
    hypothesis_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    #: a ``QueryStatus``
    status: Mapped[str] = mapped_column(String(16), default=QueryStatus.OPEN)
    lease_holder: Mapped[str | None] = mapped_column(String(128), nullable=True)
    lease_expires_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    #: the last holder who handed it back as "not sure", and until when it isn't theirs to lease
    unsure_holder: Mapped[str | None] = mapped_column(String(128), nullable=True)
    unsure_until: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    #: the voters who can't answer it (a word asked again that needs another person's vote:
    #: ``min_demonstrators``), as a JSON list of strings; NULL: anyone
    not_for: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class AnswerRow(Base):
    __tablename__ = "answers"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    query_id: Mapped[str] = mapped_column(ForeignKey("queries.id"), unique=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    accepted: Mapped[bool] = mapped_column(Boolean)
    completed_at: Mapped[int | None] = mapped_column(Integer, nullable=True)
    #: digest of the canonical answer body, for idempotent retries
    digest: Mapped[str] = mapped_column(String(64))
    demonstrator: Mapped[str | None] = mapped_column(String(128), nullable=True)
    #: who answered, as a voter: the token (admin, the job's creator, or a named
    #: demonstrator), never a name the caller gives; NULL on answers from before it was kept
    voter: Mapped[str | None] = mapped_column(String(160), nullable=True)
    #: taken back by who gave it: when, and the newest answer id of its job then (where the
    #: withdrawal falls among the session's inputs)
    withdrawn_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    withdrawn_after: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class UploadRow(Base):
    """Demonstrations recorded elsewhere and handed in without a query: with the job
    (``POST /api/jobs``) or later in bulk (``POST /api/jobs/{id}/demonstrations``)."""

    __tablename__ = "uploads"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    #: who handed them in: the admin, or the job's token
    uploaded_by: Mapped[str] = mapped_column(String(128))
    #: the job's newest answer id when they were stored (0: none): their place among the
    #: job's inputs, which its session is given in one order on every restore
    after_answer: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class DemonstrationRow(Base):
    """A demonstration, from exactly one source: an answer, or an upload."""

    __tablename__ = "demonstrations"
    __table_args__ = (
        CheckConstraint("(answer_id IS NULL) <> (upload_id IS NULL)", name="one_source"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    answer_id: Mapped[int | None] = mapped_column(ForeignKey("answers.id"), nullable=True)
    upload_id: Mapped[int | None] = mapped_column(ForeignKey("uploads.id"), nullable=True,
                                                  index=True)
    start_row: Mapped[int] = mapped_column(Integer)
    start_col: Mapped[int] = mapped_column(Integer)
    actions: Mapped[list[Any]] = mapped_column(JSON)
    word: Mapped[list[Any]] = mapped_column(JSON)


class HypothesisRow(Base):
    __tablename__ = "hypotheses"
    __table_args__ = (UniqueConstraint("job_id", "iteration", name="uq_hypotheses_job_iteration"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    iteration: Mapped[int] = mapped_column(Integer)
    dfa: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class ModelRow(Base):
    """A training checkpoint per (job, iteration); ``done`` once training finished."""

    __tablename__ = "models"
    __table_args__ = (UniqueConstraint("job_id", "iteration", name="uq_models_job_iteration"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    iteration: Mapped[int] = mapped_column(Integer)
    step: Mapped[int] = mapped_column(Integer, default=0)
    done: Mapped[bool] = mapped_column(Boolean, default=False)
    state: Mapped[bytes] = mapped_column(LargeBinary)
    memory_kind: Mapped[str] = mapped_column(String(32))
    updated_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow, onupdate=utcnow)


class JobEvent(Base):
    __tablename__ = "job_events"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    kind: Mapped[str] = mapped_column(String(32))
    data: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class EvaluationRow(Base):
    """An evaluation of a job's trained policy on other maps: stored ``pending`` when asked,
    run as job work (the in-process runner or a worker), then ``done`` with its results,
    ``failed`` with why, or ``cancelled`` (by the admin, before it was done)."""

    __tablename__ = "evaluations"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    #: what was asked, as given: ``maps`` (ids), ``generate`` (spec or null), ``count``,
    #: ``rollouts``
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    #: "pending" | "done" | "failed" | "cancelled"
    status: Mapped[str] = mapped_column(String(16), default="pending", index=True)
    judged_by: Mapped[str | None] = mapped_column(String(128), nullable=True)
    #: one ``{"map", "success_ratio"}`` per map, in the order asked (null until done)
    results: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    mean: Mapped[float | None] = mapped_column(Float, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)


class WebhookDelivery(Base):
    """One job event for one webhook URL: stored with the event, POSTed by an executor
    (:mod:`server.jobs.webhooks`); the job's delivery log."""

    __tablename__ = "webhook_deliveries"
    __table_args__ = (Index("ix_webhook_deliveries_due", "status", "next_attempt_at"),)
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    url: Mapped[str] = mapped_column(Text)
    #: the event's kind (``query``, ``hypothesis``, ``finished``)
    event: Mapped[str] = mapped_column(String(32))
    #: the JSON body, exactly as it is signed and sent
    body: Mapped[str] = mapped_column(Text)
    #: "pending" | "delivered" | "failed"
    status: Mapped[str] = mapped_column(String(16), default="pending")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    #: when it is due (a claimed attempt pushes it past the attempt's timeout)
    next_attempt_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    last_status_code: Mapped[int | None] = mapped_column(Integer, nullable=True)
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
    #: one ``{"at", "status_code" or "error", "ms"}`` per attempt
    log: Mapped[list[Any]] = mapped_column(JSON, default=list)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    delivered_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)


class DemonstratorToken(Base):
    """A named demonstrator's token for one job (``POST /api/jobs/{id}/demonstrators``): only
    its digest; issuing the name again replaces it, so the old token stops working."""

    __tablename__ = "demonstrator_tokens"
    __table_args__ = (UniqueConstraint("job_id", "name", name="uq_demonstrator_tokens_job_name"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    name: Mapped[str] = mapped_column(String(100))
    token_hash: Mapped[str] = mapped_column(String(128), unique=True)
    issued_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
