"""A job's queries through the service functions, on a real database and without a server:
a lease goes to one holder at a time, is renewed by asking again and frees itself when it
runs out; an answer is taken once, the same answer again is taken as it was, a different one
is a conflict (HTTP 409); an ended job's queries take no answer and lease nothing."""

from __future__ import annotations

import time

import pytest
from service_helpers import BOTH_BACKENDS, stored_job

from server.api.errors import status_of
from server.db.models import Query
from server.db.session import Database
from server.errors import Conflict
from server.jobs import queries, service
from server.jobs.service import Caller
from server.settings import Settings

TTL = 60.0


def job_with_queries(db: Database, words: list[list[int]]) -> tuple[str, list[str]]:
    """A job on a small map with an open membership query for each of ``words``."""
    job_id, _, _ = stored_job(db)
    with db.session() as s:
        rows = [Query(job_id=job_id, seq=i + 1, kind="membership", word=w, status="open",
                      key="m:" + ",".join(map(str, w))) for i, w in enumerate(words)]
        s.add_all(rows)
        s.flush()
        return job_id, [q.id for q in rows]


def demonstrator(job_id: str) -> Caller:
    return Caller(admin=False, job_id=job_id)


def lease(db: Database, job_id: str, holder: str, ttl: float = TTL) -> queries.LeaseAttempt:
    return queries.lease_once(db, job_id, holder, ttl, gated=False)


def no(job_id: str, query_id: str, db: Database) -> queries.AnswerTaken:
    return queries.answer(db, query_id, queries.GivenAnswer(accepted=False),
                          demonstrator(job_id), "tab", Settings())


@BOTH_BACKENDS
def test_a_lease_is_one_holders_renewed_by_asking_again_and_free_once_it_runs_out(db):
    job_id, (first, second) = job_with_queries(db, [[0], [1]])
    a = lease(db, job_id, "a")
    assert a.query is not None and a.query.id == first and a.query.word == [0]
    b = lease(db, job_id, "b")
    assert b.query is not None and b.query.id == second  # the first is a's
    again = lease(db, job_id, "a")  # a's own lease first, renewed
    assert again.query is not None and again.query.id == first
    assert again.query.lease_expires_at >= a.query.lease_expires_at
    none = lease(db, job_id, "c")
    assert (none.query, none.over) == (None, False)
    assert none.next_free == min(again.query.lease_expires_at, b.query.lease_expires_at)

    # a short lease runs out: then anyone may take the query
    short = lease(db, job_id, "a", ttl=0.3)
    assert short.query is not None and short.query.id == first
    assert lease(db, job_id, "c").query is None
    time.sleep(0.4)
    taken = lease(db, job_id, "c")
    assert taken.query is not None and taken.query.id == first
    assert lease(db, job_id, "a").query is None  # a's lease is gone


@BOTH_BACKENDS
def test_an_answer_is_taken_once_and_the_same_answer_again_as_it_was(db):
    job_id, (query_id,) = job_with_queries(db, [[0]])
    taken = no(job_id, query_id, db)
    assert (taken.new, taken.accepted, taken.query_id) == (True, False, query_id)
    assert taken.answer_id is not None
    again = no(job_id, query_id, db)  # a retry after a lost response, say
    assert (again.new, again.accepted, again.answer_id) == (False, False, None)
    view = service.read_job(db, job_id)
    assert (view.questions_asked, view.questions_answered) == (1, 1)
    assert [(q.status, accepted) for q, accepted in service.queries_of(db, job_id)] == [
        ("answered", False)]
    assert lease(db, job_id, "a").query is None  # an answered query is leased to nobody


@BOTH_BACKENDS
def test_a_different_answer_to_an_answered_query_is_a_409_and_changes_nothing(db):
    job_id, (query_id,) = job_with_queries(db, [[0]])
    no(job_id, query_id, db)
    with pytest.raises(Conflict) as refused:
        queries.answer(db, query_id, queries.GivenAnswer(accepted=True), demonstrator(job_id),
                       "tab", Settings())
    assert status_of(refused.value) == 409
    assert [accepted for _, accepted in service.queries_of(db, job_id)] == [False]
    assert service.read_job(db, job_id).questions_answered == 1


@BOTH_BACKENDS
def test_an_ended_jobs_queries_take_no_answer_and_lease_nothing(db):
    job_id, (query_id,) = job_with_queries(db, [[0]])
    assert lease(db, job_id, "a").query is not None
    assert service.cancel_job(db, job_id)
    with pytest.raises(Conflict) as refused:
        no(job_id, query_id, db)
    assert status_of(refused.value) == 409
    ended = lease(db, job_id, "a")
    assert (ended.query, ended.over) == (None, True)
    assert service.read_job(db, job_id).questions_answered == 0
