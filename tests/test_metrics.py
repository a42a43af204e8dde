"""``GET /metrics``: the Prometheus text format, for the admin token or ATIG_METRICS_TOKEN only
(SQLite and PostgreSQL)."""

from __future__ import annotations

import datetime as dt
import re
import secrets
import time

import pytest
from service_helpers import BOTH_BACKENDS

from client.api import AtigClient
from client.embedded import EmbeddedServer
from server.db.models import Job, JobEvent, MapRow, ModelRow, utcnow
from server.jobs.metrics import training_runs

SAMPLE = re.compile(r'^([a-z_]+)(?:\{([^}]*)\})? (\S+)$')


def parse(body: str) -> dict[tuple[str, str], float]:
    """Every sample line as (name, labels) -> value; every family declares HELP and TYPE."""
    out, typed = {}, set()
    for line in body.splitlines():
        if line.startswith("# TYPE "):
            typed.add(line.split()[2])
            continue
        if line.startswith("#") or not line:
            continue
        m = SAMPLE.match(line)
        assert m, line
        name = m[1]
        assert name in typed or re.sub(r"_(sum|count)$", "", name) in typed, line
        out[(name, m[2] or "")] = float(m[3])
    return out


def _until(fn, timeout: float = 30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = fn()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError("timed out")


@BOTH_BACKENDS
def test_metrics_count_jobs_queries_leases_and_the_queue(live_server, admin_token):
    admin = AtigClient(live_server.url, admin_token)
    m = admin.generate_map(8, 8, 0)["id"]
    waiting = admin.create_job(m, "atig-dirl")
    cancelled = admin.create_job(m, "atig-dirl")
    admin.cancel(cancelled["id"])
    _until(lambda: admin.job(waiting["id"])["status"] == "waiting")
    person = AtigClient(live_server.url, waiting["demonstrator_token"])
    assert person.lease(waiting["id"], wait=10) is not None

    assert admin.http.get("/metrics", headers={"Authorization": ""}).status_code == 401
    r = person.http.get("/metrics")
    assert r.status_code == 401, r.text  # a demonstrator's token reads no metrics
    r = admin.http.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    got = parse(r.text)
    assert got[("atig_jobs", 'status="waiting"')] == 1
    assert got[("atig_jobs", 'status="cancelled"')] == 1
    assert got[("atig_jobs", 'status="succeeded"')] == 0
    open_now = len([q for q in admin.http.get(f"/api/jobs/{waiting['id']}/queries",
                                              params={"status": "open"}).json()])
    assert got[("atig_open_queries", "")] == open_now >= 1
    assert got[("atig_leased_queries", "")] == 1
    assert ("atig_queue_depth", 'state="waiting"') in got
    assert got[("atig_training_run_seconds_count", "")] == 0


def test_a_separate_metrics_token_reads_the_metrics_and_nothing_else(tmp_path, monkeypatch):
    admin_token, scrape = secrets.token_urlsafe(16), secrets.token_urlsafe(24)
    monkeypatch.setenv("ATIG_METRICS_TOKEN", scrape)
    monkeypatch.delenv("ATIG_DATABASE_URL", raising=False)
    with EmbeddedServer(tmp_path / "data", admin_token) as srv:
        scraper = AtigClient(srv.url, scrape)
        assert scraper.http.get("/metrics").status_code == 200
        assert scraper.http.get("/api/jobs").status_code == 401
        assert AtigClient(srv.url, admin_token).http.get("/metrics").status_code == 200
        assert AtigClient(srv.url, "x" * 24).http.get("/metrics").status_code == 401


def test_training_runs_are_timed_from_the_stored_rows(db):
    t0 = utcnow() - dt.timedelta(minutes=5)
    with db.session() as s:
        s.add(MapRow(id="m", height=8, width=8, grid=[[1] * 8] * 8))
        s.flush()
        s.add(Job(id="j", map_id="m", method="atig-dirl", params={}, token_hash="", history=[]))
        s.flush()
        for k, seconds in ((0, 4.0), (1, 10.0)):
            start = t0 + dt.timedelta(seconds=60 * k)
            s.add(JobEvent(job_id="j", kind="status", created_at=start,
                           data={"stage": {"doing": "training", "iteration": k}}))
            s.add(ModelRow(job_id="j", iteration=k, step=5, done=True, state=b"",
                           memory_kind="dfa", updated_at=start + dt.timedelta(seconds=seconds)))
        # a run still going counts once it ends
        s.add(JobEvent(job_id="j", kind="status", created_at=t0 + dt.timedelta(seconds=200),
                       data={"stage": {"doing": "training", "iteration": 2}}))
        s.add(ModelRow(job_id="j", iteration=2, step=1, done=False, state=b"", memory_kind="dfa"))
    with db.session() as s:
        assert training_runs(s, t0 - dt.timedelta(minutes=1)) == [4.0, 10.0]


@pytest.mark.postgres
def test_the_queue_depth_is_the_job_queues_on_postgresql(postgres_url, admin_token, tmp_path):
    from service_helpers import ServeProcess

    srv = ServeProcess(postgres_url, admin_token, env={"ATIG_EXECUTOR": "procrastinate"},
                       log=tmp_path / "serve.log").start()
    try:
        admin = AtigClient(srv.url, admin_token)
        m = admin.generate_map(8, 8, 0)["id"]
        for _ in range(3):  # no worker runs: each job's first step waits in the queue
            admin.create_job(m, "atig-dirl")
        got = parse(admin.http.get("/metrics").text)
    finally:
        srv.stop()
    assert got[("atig_queue_depth", 'state="waiting"')] == 3
    assert got[("atig_queue_depth", 'state="running"')] == 0
    assert got[("atig_jobs", 'status="queued"')] == 3
