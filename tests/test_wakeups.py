"""What a long poll knows without asking the database: a job's answer stored through this
process is pending until a step announces it acted on it, in whichever order the two reach
the event loop; and the lease a demonstrator takes right after answering asks the database
once, when the step has acted on the answer (not once before, to find the gate shut)."""

from __future__ import annotations

import asyncio
import time

from service_helpers import BOTH_BACKENDS
from sqlalchemy import event

from client.api import AtigClient
from client.oracle import ScriptedOracle
from server.jobs.queue import notice, parse_notice
from server.jobs.wakeups import QueryWakeups
from server.learning.dfa import load_task


def test_an_answer_is_pending_until_a_step_says_it_acted_on_it():
    w = QueryWakeups()

    async def run() -> None:
        ev = w.event("j")
        w.answered("j", 5)
        assert w.unacted("j") and not w.unacted("k")
        w.changed("j", 4)  # a step that had not seen answer 5 yet
        assert ev.is_set() and w.unacted("j")
        w.changed("j", 5)
        assert not w.unacted("j")
        # the announcement reached the loop before the route said it stored the answer
        w.changed("j", 9)
        w.answered("j", 8)
        assert not w.unacted("j")
        w.answered("j", 10)
        w.changed("j")  # a change that doesn't say (a restart of the listener, a cancel)
        assert not w.unacted("j")
        w.answered("j", 11)
        w.all_changed()
        assert not w.unacted("j")

    asyncio.run(run())


def test_a_notice_carries_the_job_and_what_its_step_acted_on():
    assert parse_notice(notice("a1_B-c", 42)) == ("a1_B-c", 42)
    assert parse_notice("a1_B-c") == ("a1_B-c", None)  # a worker from before it said


@BOTH_BACKENDS
def test_the_lease_after_an_answer_asks_the_database_once(live_server, admin_token):
    admin = AtigClient(live_server.url, admin_token)
    map_id = admin.generate_map(10, 10, 3)["id"]
    job = admin.create_job(map_id, "atig-dirl", {"seed": 0})
    client = AtigClient(live_server.url, job["demonstrator_token"])
    oracle = ScriptedOracle(client, job["id"], load_task("task1"))
    claims: list[str] = []

    def count(conn, cursor, statement, parameters, context, executemany) -> None:
        if statement.lstrip().startswith("UPDATE queries SET lease_holder"):
            claims.append(statement)

    engine = live_server.app.state.db.engine
    event.listen(engine, "before_cursor_execute", count)
    try:
        lease = client.lease(job["id"], wait=30)
        for _ in range(6):  # a free demonstration, then L*'s first questions one by one
            assert lease is not None
            oracle.answer_lease(lease)
            claims.clear()
            lease = client.lease(job["id"], wait=30)
            assert len(claims) == 1, len(claims)
    finally:
        event.remove(engine, "before_cursor_execute", count)


def test_an_answer_counts_as_unacted_only_for_a_while(monkeypatch):
    # an announcement may be lost (the database restarted as the step sent it)
    monkeypatch.setattr("server.jobs.wakeups.UNACTED_SECONDS", 0.05)
    w = QueryWakeups()
    w.answered("j", 1)
    assert 0 < w.unacted("j") <= 0.05
    time.sleep(0.1)
    assert w.unacted("j") == 0


def test_a_lease_that_cannot_wait_asks_the_database_even_after_an_answer(live_server,
                                                                         admin_token):
    admin = AtigClient(live_server.url, admin_token)
    job = admin.create_job(admin.generate_map(10, 10, 3)["id"], "atig-dirl", {"seed": 0})
    client = AtigClient(live_server.url, job["demonstrator_token"])
    first = client.lease(job["id"], wait=30)
    assert first is not None
    assert client.request("POST", f"/api/queries/{first.id}/release").status_code == 204
    runner = live_server.app.state.executor
    # as if this process had stored an answer whose announcement never came
    runner.loop.call_soon_threadsafe(runner.wakeups.answered, job["id"], 10**9)
    again = client.lease(job["id"], wait=0)
    assert again is not None and again.id == first.id
