"""A step's claim and the database's own errors, at the service level on both databases: a
step whose job another step has claimed since writes nothing more (and doesn't fail the
job); a step that meets "database is locked" or a dropped connection runs again instead of
failing the job."""

from __future__ import annotations

import sqlite3

import pytest
from service_helpers import BOTH_BACKENDS, stored_job
from sqlalchemy import func, select, update
from sqlalchemy.exc import OperationalError

from server.db.models import Job, JobEvent, Query
from server.jobs import service
from server.jobs.budget import StepGuard
from server.jobs.runner import UNBOUNDED
from server.jobs.sessions import JobSessions
from server.jobs.steps import JobSteps, Outcome


@pytest.fixture
def steps(db):
    runner = JobSteps(db, StepGuard(UNBOUNDED))
    yield runner
    runner.guard.stop()


def _counts(db, job_id: str) -> tuple[int, int, int]:
    with db.session() as s:
        return (s.scalar(select(func.count()).select_from(Query).where(Query.job_id == job_id)),
                s.scalar(select(func.count()).select_from(JobEvent)
                         .where(JobEvent.job_id == job_id)),
                s.scalar(select(Job.revision).where(Job.id == job_id)))


@BOTH_BACKENDS
def test_a_step_whose_claim_was_taken_writes_nothing_and_fails_nothing(db, steps, monkeypatch):
    job_id, _, _ = stored_job(db)
    store = JobSteps._store

    def taken_over_first(self, ctx, step):  # another worker claims the job mid-step
        with db.session() as s:
            s.execute(update(Job).where(Job.id == job_id).values(claim=Job.claim + 1))
        return store(self, ctx, step)

    before = _counts(db, job_id)
    monkeypatch.setattr(JobSteps, "_store", taken_over_first)
    assert steps.advance(job_id) is Outcome.SUPERSEDED
    after = _counts(db, job_id)
    # the restore's own writes were made under its claim (status, events); the step's first
    # stored outcome (queries, the ledger's revision) was not
    assert after[0] == before[0] == 0 and after[2] == before[2]
    assert service.read_job(db, job_id).job.status not in ("failed", "succeeded")
    monkeypatch.setattr(JobSteps, "_store", store)
    assert steps.advance(job_id) is Outcome.WAITING  # the next step goes on from the store
    assert _counts(db, job_id)[0] == 1


@BOTH_BACKENDS
def test_a_locked_database_or_a_dropped_connection_retries_the_step(db, steps, monkeypatch):
    job_id, _, _ = stored_job(db)
    resume = JobSessions.resume
    errors = [OperationalError("UPDATE jobs", {}, sqlite3.OperationalError("database is locked")),
              OperationalError("SELECT 1", {}, Exception("server closed the connection"),
                               connection_invalidated=True)]

    def flaky(self, job_id):
        if errors:
            raise errors.pop(0)
        return resume(self, job_id)

    monkeypatch.setattr(JobSessions, "resume", flaky)
    assert steps.advance(job_id) is Outcome.WAITING
    assert errors == []
    view = service.read_job(db, job_id)
    assert view.job.status == "waiting" and view.job.error is None


def test_a_bug_still_fails_the_job(db, steps, monkeypatch):
    job_id, _, _ = stored_job(db)

    def broken(self, job_id):
        raise ValueError("a bug")

    monkeypatch.setattr(JobSteps, "_store", lambda self, ctx, step: broken(self, job_id))
    assert steps.advance(job_id) is Outcome.ENDED
    view = service.read_job(db, job_id)
    assert view.job.status == "failed" and "internal error" in view.job.error
