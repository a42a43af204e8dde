"""The stored job's rules on both databases: a finish whose reason is longer than a phase is
stored whole (the phase shortened), a restore cut short elsewhere doesn't leave the job
"running", and a cancel racing an answer neither deadlocks nor loses either."""

from __future__ import annotations

import threading
import time

import pytest
from service_helpers import BOTH_BACKENDS, stored_job
from sqlalchemy import event

from server.db.models import Job, JobEvent, Query
from server.jobs import events, queries, service, state
from server.jobs.budget import StepGuard
from server.jobs.runner import UNBOUNDED
from server.jobs.steps import JobSteps, Outcome
from server.learning.effort import Effort
from server.settings import Settings
from server.vocabulary import JobStatus


@BOTH_BACKENDS
def test_a_long_finish_reason_is_stored_whole_and_the_phase_shortened(db):
    job_id, _, _ = stored_job(db)
    reason = ("success ratio 0.412 is not above kappa 0.9 (no counterexample found in the "
              "conjecture check; the policy misses the task from most starts)")
    with db.session() as s:
        verdict = events.Verdict(None, reason, None, Effort(), None)
        assert state.end_job(s, job_id, events.Finished(JobStatus.FAILED, verdict=verdict))
    with db.session() as s:
        job = s.get(Job, job_id)
        finished = [e.data for e in s.query(JobEvent).filter_by(job_id=job_id, kind="finished")]
        assert job.status == "failed" and job.error == reason
        assert len(job.phase) <= state.PHASE_LENGTH and job.phase.startswith("finished: success")
        assert finished == [{"status": "failed", "success_ratio": None, "reason": reason,
                             "confirmed_by": None, "effort": Effort().to_dict(), "dfa": None}]


@BOTH_BACKENDS
def test_a_restore_cut_short_elsewhere_does_not_leave_the_job_running(db):
    """Another process restored the job (and said "running: resuming") and was killed before
    it stored anything; a process whose kept session is still current must store the job's
    state again rather than return at once, or the job would say "running" for good."""
    job_id, _, _ = stored_job(db)
    steps = JobSteps(db, StepGuard(UNBOUNDED))
    assert steps.advance(job_id) is Outcome.WAITING  # asks for a free demonstration
    with db.session() as s:
        assert s.get(Job, job_id).status == "waiting"
        assert state.transition(s, job_id, status="running", phase="resuming")
    assert steps.advance(job_id) is Outcome.WAITING
    with db.session() as s:
        job = s.get(Job, job_id)
        assert (job.status, job.phase) == ("waiting", "waiting for a demonstration")
    steps.guard.stop()


@pytest.mark.postgres
@pytest.mark.parametrize("backend", ["postgresql"])
def test_a_cancel_racing_an_answer_neither_deadlocks_nor_loses_either(db):
    """The answer takes its query, then (paused a second) counts it on the job; the cancel
    comes in between. Both must end cleanly: the cancel waits for the answer's rows."""
    job_id, _, _ = stored_job(db)
    with db.session() as s:
        q = Query(job_id=job_id, seq=1, kind="membership", key="m:0", word=[0], status="open")
        s.add(q)
        s.flush()
        query_id = q.id
    taken = threading.Event()

    @event.listens_for(db.engine, "after_cursor_execute")
    def _pause(conn, cursor, statement, params, context, executemany):
        if statement.startswith("UPDATE queries SET status") and not taken.is_set():
            taken.set()
            time.sleep(1.0)  # the query is the answer's; the job row not yet

    outcome: dict[str, object] = {}

    def cancel() -> None:
        taken.wait(10)
        try:
            service.cancel(db, job_id)
            outcome["cancel"] = "ok"
        except Exception as exc:  # a deadlock shows here (or in the answer)
            outcome["cancel"] = repr(exc)

    t = threading.Thread(target=cancel)
    t.start()
    try:
        queries.answer(db, query_id, queries.GivenAnswer(accepted=False),
                       service.Caller(admin=True), None, Settings())
        outcome["answer"] = "ok"
    except Exception as exc:
        outcome["answer"] = repr(exc)
    t.join(30)
    assert taken.is_set()
    assert outcome == {"answer": "ok", "cancel": "ok"}
    with db.session() as s:
        assert s.get(Job, job_id).status == "cancelled"
        assert s.get(Query, query_id).status == "answered"


@BOTH_BACKENDS
def test_a_step_of_an_ended_job_tells_the_long_polls_it_asks_nothing_more(db):
    # a worker's announcement is the web processes' only prompt news that a job cancelled
    # elsewhere is over: with none, their long polls would learn it at their next recheck
    heard: list[tuple[str, int | None]] = []
    steps = JobSteps(db, StepGuard(UNBOUNDED),
                     on_queries_changed=lambda job_id, acted_on: heard.append((job_id, acted_on)))
    job_id, _, _ = stored_job(db)
    assert service.cancel_job(db, job_id)
    assert steps.advance(job_id) is Outcome.ENDED
    assert heard == [(job_id, None)]
