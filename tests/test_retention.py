"""Retention: the job list by pages with a status filter, and DELETE for finished jobs and for
maps no job uses (SQLite and PostgreSQL)."""

from __future__ import annotations

import threading
import time

from service_helpers import BOTH_BACKENDS
from sqlalchemy import func, select

from client.api import AtigClient
from client.oracle import ScriptedOracle
from server.db.models import AnswerRow, DemonstrationRow, Job, JobEvent, MapRow
from server.db.models import Query as QueryRow
from server.jobs.retention import JOB_ROWS
from server.learning.dfa import load_task


def _wait_status(admin: AtigClient, job_id: str, status: str, timeout: float = 60) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        j = admin.job(job_id)
        if j["status"] == status:
            return j
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} never became {status}: {admin.job(job_id)}")


@BOTH_BACKENDS
def test_the_job_list_comes_by_pages_newest_first_with_a_status_filter(live_server,
                                                                      admin_token):
    admin = AtigClient(live_server.url, admin_token)
    m = admin.generate_map(8, 8, 0)["id"]
    ids = [admin.create_job(m, "atig-dirl", {"seed": k})["id"] for k in range(5)]
    for job_id in ids[1:3]:
        admin.cancel(job_id)
    seen, cursor, pages = [], None, 0
    while True:
        page = admin.jobs_page(limit=2, cursor=cursor)
        assert len(page["jobs"]) <= 2 and all("history" not in j for j in page["jobs"])
        seen += [j["id"] for j in page["jobs"]]
        pages += 1
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == list(reversed(ids)) and pages == 3  # each once, newest first
    assert {j["id"] for j in admin.jobs("cancelled")} == set(ids[1:3])
    both = admin.jobs_page(["cancelled", "waiting"], limit=10)["jobs"]
    assert {j["status"] for j in both} <= {"cancelled", "waiting"} and len(both) == 5
    assert admin.jobs() == admin.jobs_page(limit=10)["jobs"]
    # a deleted job doesn't break a cursor that names it
    first = admin.jobs_page(limit=1)
    admin.cancel(ids[4])
    admin.delete_job(ids[4])
    assert [j["id"] for j in admin.jobs_page(limit=10, cursor=first["next_cursor"])["jobs"]] \
        == list(reversed(ids[:4]))
    for bad in ({"limit": 0}, {"limit": 501}, {"cursor": "not-a-cursor"},
                {"status": "sleeping"}):
        r = admin.http.get("/api/jobs", params=bad)
        assert r.status_code == 422, (bad, r.text)
    typo = admin.http.get("/api/jobs", params={"stauts": "cancelled"})
    assert typo.status_code == 422 and "'stauts'" in typo.json()["detail"], typo.text
    # the list is the admin's
    job = admin.create_job(m, "atig-dirl")
    mine = AtigClient(live_server.url, job["demonstrator_token"])
    assert mine.http.get("/api/jobs").status_code == 403
    assert mine.http.get("/api/jobs", params={"stauts": "x"}).status_code == 403


@BOTH_BACKENDS
def test_delete_takes_a_finished_job_and_everything_it_stored_and_refuses_others(
        live_server, admin_token):
    admin = AtigClient(live_server.url, admin_token)
    m = admin.generate_map(8, 8, 1)["id"]
    job = admin.create_job(m, "atig-dirl", {"seed": 0})
    other = admin.create_job(m, "atig-dirl", {"seed": 1})
    stop = threading.Event()
    oracle = ScriptedOracle(AtigClient(live_server.url, job["demonstrator_token"]), job["id"],
                            load_task("task1"), seed=0, stop=stop)
    t = threading.Thread(target=oracle.run, kwargs={"poll": 0.2}, daemon=True)
    t.start()
    deadline = time.monotonic() + 60
    while oracle.answered < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    stop.set()
    t.join(timeout=30)
    assert oracle.answered >= 2

    r = admin.http.delete(f"/api/jobs/{job['id']}")
    assert r.status_code == 409 and "cancel it first" in r.json()["detail"], r.text
    r = admin.http.delete(f"/api/maps/{m}")
    assert r.status_code == 409 and "used by 2 job(s)" in r.json()["detail"], r.text
    mine = AtigClient(live_server.url, job["demonstrator_token"])
    assert mine.http.delete(f"/api/jobs/{job['id']}").status_code == 403

    db = live_server.app.state.db
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(AnswerRow)
                        .where(AnswerRow.job_id == job["id"])) >= 2
        assert s.scalar(select(func.count()).select_from(DemonstrationRow)
                        .where(DemonstrationRow.job_id == job["id"])) >= 1
    admin.cancel(job["id"])
    _wait_status(admin, job["id"], "cancelled")
    time.sleep(0.5)  # the cancelled step winds down
    admin.delete_job(job["id"])
    assert admin.http.get(f"/api/jobs/{job['id']}").status_code == 404
    assert admin.http.delete(f"/api/jobs/{job['id']}").status_code == 404
    with db.session() as s:
        for row in JOB_ROWS:
            assert s.scalar(select(func.count()).select_from(row)
                            .where(row.job_id == job["id"])) == 0, row.__tablename__
        # the other job's rows are untouched
        assert s.scalar(select(func.count()).select_from(QueryRow)
                        .where(QueryRow.job_id == other["id"])) >= 1
        assert s.scalar(select(func.count()).select_from(JobEvent)
                        .where(JobEvent.job_id == other["id"])) >= 1
    # the map is still in use by the other job; once that one goes, the map may go
    assert admin.http.delete(f"/api/maps/{m}").status_code == 409
    admin.cancel(other["id"])
    admin.delete_job(other["id"])
    admin.delete_map(m)
    assert admin.http.get(f"/api/maps/{m}").status_code == 404
    with db.session() as s:
        assert s.get(MapRow, m) is None and s.get(Job, other["id"]) is None


def test_a_job_that_lends_its_demonstrations_is_not_deleted_before_the_borrower(
        live_server, admin_token):
    admin = AtigClient(live_server.url, admin_token)
    m = admin.generate_map(8, 8, 2)["id"]
    lender = admin.create_job(m, "atig-dirl")
    admin.cancel(lender["id"])
    borrower = admin.create_job(m, "memoryless", demonstrations_from=lender["id"])
    r = admin.http.delete(f"/api/jobs/{lender['id']}")
    assert r.status_code == 409 and borrower["id"] in r.json()["detail"], r.text
