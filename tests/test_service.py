"""The service against a real server on loopback with a real database: a SQLite file, and
(the tests marked BOTH_BACKENDS) a PostgreSQL database as well."""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest
from service_helpers import BOTH_BACKENDS, run_oracles, start_job, wait_finished
from sqlalchemy import create_engine, func, select, text

from client.api import AtigClient
from client.oracle import ScriptedOracle, demo_json
from server.db.models import AnswerRow, Query
from server.learning.demonstrator import ScriptedDemonstrator
from server.learning.dfa import DFA, load_task
from server.learning.planner import plan
from server.learning.world import GridMap


@pytest.mark.slow
@BOTH_BACKENDS
def test_task1_job_answered_over_http_ends_with_the_right_dfa(live_server, admin_token):
    admin, job = start_job(live_server.url, admin_token)
    oracles, threads = run_oracles(live_server.url, job, "task1")
    final = wait_finished(admin, job["id"])
    for t in threads:
        t.join(timeout=10)
    assert final["status"] == "succeeded", final
    hyps = admin.hypotheses(job["id"])
    assert DFA.from_json(hyps[-1]["dfa"]).equivalent(load_task("task1"))
    assert final["success_ratio"] >= 0.9
    assert final["questions_answered"] == oracles[0].answered
    # the model and its svg are served
    assert admin.model(job["id"])["card"]["dfa"] == hyps[-1]["dfa"]
    r = admin.http.get(f"/api/jobs/{job['id']}/hypotheses/{hyps[-1]['iteration']}.svg")
    assert r.status_code == 200 and r.text.count('class="state') == 7
    ev = admin.evaluate(job["id"], generate={"height": 16, "width": 16, "seed": 100}, count=2)
    assert len(ev["results"]) == 2 and 0.0 <= ev["mean"] <= 1.0
    # events are resumable: everything after an id, nothing before
    events = list(admin.events(job["id"]))
    assert events and events[-1][1] == "finished"
    later = list(admin.events(job["id"], after=events[len(events) // 2][0]))
    assert [e[0] for e in later] == [e[0] for e in events[len(events) // 2 + 1:]]


@pytest.mark.slow
@BOTH_BACKENDS
def test_eight_racing_oracles_answer_every_query_exactly_once(live_server, admin_token):
    admin, job = start_job(live_server.url, admin_token, params={"max_steps": 20})
    oracles, threads = run_oracles(live_server.url, job, "task2", n=8)
    final = wait_finished(admin, job["id"])
    for t in threads:
        t.join(timeout=10)
    assert final["status"] == "succeeded", final
    db = create_engine(live_server.app.state.db.url)
    with db.connect() as c:
        per_query = c.execute(select(AnswerRow.query_id, func.count()).group_by(AnswerRow.query_id)).all()
        answered = c.execute(select(func.count()).select_from(Query)
                             .where(Query.status == "answered")).scalar()
    db.dispose()
    assert all(n == 1 for _, n in per_query)
    assert len(per_query) == answered == final["questions_answered"]
    assert sum(o.answered for o in oracles) == answered  # each answer taken once, by one oracle
    assert sum(1 for o in oracles if o.answered) >= 2  # they really raced


# -- bad input -------------------------------------------------------------------------------
TABLES = ("maps", "jobs", "queries", "answers", "demonstrations", "hypotheses", "models")


def _counts(url: str) -> dict[str, int]:
    eng = create_engine(url)
    try:
        with eng.connect() as c:
            return {t: c.execute(text(f"SELECT COUNT(*) FROM {t}")).scalar() for t in TABLES}
    finally:
        eng.dispose()


def _settle(url: str) -> None:
    """Wait until the background jobs stopped adding rows (both wait on a demonstrator)."""
    last, stable = None, 0
    for _ in range(200):
        now = _counts(url)
        stable = stable + 1 if now == last else 0
        if stable >= 5:
            return
        last = now
        time.sleep(0.1)
    raise AssertionError("the jobs never settled")


@pytest.fixture
def waiting_job(live_server, admin_token):
    """A task-1 job past its free demonstration, waiting on a membership query."""
    admin, job = start_job(live_server.url, admin_token)
    demo = AtigClient(live_server.url, job["demonstrator_token"], demonstrator="helper")
    oracle = ScriptedOracle(demo, job["id"], load_task("task1"))
    assert oracle.answer_one(wait=30)  # the free demonstration
    m = admin.get_map(job["map_id"])
    world = GridMap(np.asarray(m["grid"]))
    truth = ScriptedDemonstrator(world, load_task("task1"), demonstrations_per_word=5)
    for _ in range(30):
        lease = demo.lease(job["id"], wait=30)
        assert lease is not None and lease.kind in ("membership", "confirm")
        if lease.kind == "membership" and lease.word:
            return admin, job, demo, lease, world
        # the demonstration's confirmation, or the empty word: answer it and go on
        ans, demos = truth.answer(lease.word, lease.demonstrations_wanted)
        demo.answer(lease.id, ans.accepted, ans.completed_at, [demo_json(d) for d in demos])
    raise AssertionError("no non-empty membership query came")


@BOTH_BACKENDS
def test_bad_input_gets_a_clear_4xx_and_changes_nothing(live_server, admin_token, waiting_job):
    _admin, job, _demo, lease, world = waiting_job
    url = live_server.url
    base = httpx.Client(base_url=url, timeout=30)
    auth = {"Authorization": f"Bearer {job['demonstrator_token']}"}
    answer_url = f"/api/queries/{lease.id}/answer"
    word = lease.word
    free = [(r, c) for r in range(world.height) for c in range(world.width) if world.label((r, c)) is None]
    good_path = plan(world, word, start=free[0])  # from an unlabelled cell: at least one step
    assert good_path is not None and good_path[1]
    start, actions = good_path
    other_word = (*word[:-1], (word[-1] + 1) % 4) if word else (0,)
    wrong = plan(world, other_word)
    _, other_job = start_job(url, admin_token, map_seed=1)

    cases = [
        ("malformed JSON", "post", answer_url, {"content": b"{not json", "headers": {
            **auth, "Content-Type": "application/json"}}, 422),
        ("0 is not a boolean", "post", answer_url, {"json": {"accepted": 0}, "headers": auth}, 422),
        ("string for a list", "post", answer_url,
         {"json": {"accepted": True, "demonstrations": "up"}, "headers": auth}, 422),
        ("unknown action (teleport)", "post", answer_url, {"json": {"accepted": True, "demonstrations": [
            {"start": list(start), "actions": ["teleport"]}]}, "headers": auth}, 422),
        ("start off the map", "post", answer_url, {"json": {"accepted": True, "demonstrations": [
            {"start": [world.height + 3, 0], "actions": actions}]}, "headers": auth}, 422),
        ("negative start", "post", answer_url, {"json": {"accepted": True, "demonstrations": [
            {"start": [-1, 0], "actions": actions}]}, "headers": auth}, 422),
        ("wrong word", "post", answer_url, {"json": {"accepted": True, "demonstrations": [
            {"start": list(wrong[0]), "actions": wrong[1]}]}, "headers": auth}, 422),
        ("unfinished word", "post", answer_url, {"json": {"accepted": True, "demonstrations": [
            {"start": list(start), "actions": actions[:-1] if actions else []}]}, "headers": auth}, 422),
        ("accepted without a demonstration", "post", answer_url,
         {"json": {"accepted": True}, "headers": auth}, 422),
        ("completed_at past the word", "post", answer_url, {"json": {
            "accepted": True, "completed_at": len(word) + 1, "demonstrations": [
                {"start": list(start), "actions": actions}]}, "headers": auth}, 422),
        ("rejected with demonstrations", "post", answer_url, {"json": {"accepted": False, "demonstrations": [
            {"start": list(start), "actions": actions}]}, "headers": auth}, 422),
        ("extra field", "post", answer_url, {"json": {"accepted": False, "x": 1}, "headers": auth}, 422),
        ("unknown query", "post", "/api/queries/nope/answer", {"json": {"accepted": False},
                                                                "headers": auth}, 404),
        ("body over the cap", "post", answer_url, {"content": b'{"accepted": false, "pad": "' +
                                                   b"x" * (1 << 21) + b'"}', "headers": {
            **auth, "Content-Type": "application/json"}}, 413),
        ("no token", "post", answer_url, {"json": {"accepted": False}}, 401),
        ("garbage token", "post", answer_url, {"json": {"accepted": False},
                                               "headers": {"Authorization": "Bearer nope"}}, 401),
        ("foreign token", "post", answer_url, {"json": {"accepted": False}, "headers": {
            "Authorization": f"Bearer {other_job['demonstrator_token']}"}}, 403),
        ("demonstrator creating a map", "post", "/api/maps",
         {"json": {"generate": {"height": 8, "width": 8, "seed": 1}}, "headers": auth}, 403),
        ("demonstrator reading another job", "get", f"/api/jobs/{other_job['id']}",
         {"headers": auth}, 403),
        ("demonstrator reading another map", "get", f"/api/maps/{other_job['map_id']}",
         {"headers": auth}, 403),
        ("lease on another job", "post", f"/api/jobs/{other_job['id']}/queries/lease",
         {"headers": auth}, 403),
        ("map too small", "post", "/api/maps", {"json": {"generate": {"height": 4, "width": 8}},
                                                "headers": {"Authorization": f"Bearer {admin_token}"}}, 422),
        ("ragged grid", "post", "/api/maps", {"json": {"grid": [[0, 1], [1]]},
                                              "headers": {"Authorization": f"Bearer {admin_token}"}}, 422),
        ("job on an unknown map", "post", "/api/jobs",
         {"json": {"map_id": "nope"}, "headers": {"Authorization": f"Bearer {admin_token}"}}, 404),
        ("unknown method", "post", "/api/jobs", {"json": {"map_id": job["map_id"], "method": "magic"},
                                                 "headers": {"Authorization": f"Bearer {admin_token}"}}, 422),
        ("bad Last-Event-ID", "get", f"/api/jobs/{job['id']}/events",
         {"headers": {**auth, "Last-Event-ID": "abc"}}, 400),
    ]
    _settle(live_server.app.state.db.url)
    before = _counts(live_server.app.state.db.url)
    for name, method, path, kw, expected in cases:
        r = base.request(method.upper(), path, **kw)
        assert r.status_code == expected, (name, r.status_code, r.text[:300])
        assert r.headers.get("content-type", "").startswith("application/json"), (name, r.text[:200])
        body = r.json()
        assert body.get("detail"), (name, body)
        assert _counts(live_server.app.state.db.url) == before, name
    # the 422 for a wrong word names the step and the reason
    r = base.post(answer_url, json={"accepted": True, "demonstrations": [
        {"start": list(wrong[0]), "actions": wrong[1]}]}, headers=auth)
    d = r.json()["detail"]
    assert isinstance(d["step"], int) and "region" in d["reason"]

    # answers are idempotent; a different second answer is a 409
    truth = load_task("task1").first_acceptance(word)
    demos = [{"start": list(start), "actions": actions}]
    body = {"accepted": False, "demonstrations": []} if truth is None else {
        "accepted": True, "completed_at": truth, "demonstrations": demos}
    r1 = base.post(answer_url, json=body, headers=auth)
    assert r1.status_code == 200, r1.text
    after_first = _counts(live_server.app.state.db.url)
    r2 = base.post(answer_url, json=body, headers=auth)
    assert r2.status_code == 200 and r2.json() == r1.json()
    flipped = {"accepted": not body["accepted"], "demonstrations": [] if body["accepted"] else [
        {"start": list(start), "actions": actions}]}
    r3 = base.post(answer_url, json=flipped, headers=auth)
    assert r3.status_code == 409 and "differently" in r3.json()["detail"]
    assert _counts(live_server.app.state.db.url)["answers"] == after_first["answers"]


@BOTH_BACKENDS
def test_cancel_closes_open_queries(live_server, admin_token):
    admin, job = start_job(live_server.url, admin_token)
    demo = AtigClient(live_server.url, job["demonstrator_token"])
    lease = demo.lease(job["id"], wait=30)
    assert lease is not None
    assert admin.cancel(job["id"])["status"] == "cancelled"
    r = demo.http.post(f"/api/queries/{lease.id}/answer", json={"accepted": False})
    assert r.status_code == 409
    r = admin.http.post(f"/api/jobs/{job['id']}/cancel")
    assert r.status_code == 409


@BOTH_BACKENDS
def test_lease_expires_back_to_the_pool_and_own_lease_first(tmp_path, admin_token, database_url,
                                                           monkeypatch):
    from client.embedded import EmbeddedServer
    from server.settings import Settings

    monkeypatch.setenv("ATIG_DATABASE_URL", database_url)
    srv = EmbeddedServer(tmp_path / "d", admin_token)
    srv.app.state.settings = Settings(data_dir=tmp_path / "d", admin_token=admin_token,
                                      lease_ttl_seconds=0.5)
    assert srv.app.state.db.url == database_url
    with srv:
        _admin, job = start_job(srv.url, admin_token)
        a = AtigClient(srv.url, job["demonstrator_token"], demonstrator="a")
        b = AtigClient(srv.url, job["demonstrator_token"], demonstrator="b")
        la = a.lease(job["id"], wait=30)
        assert la is not None
        assert a.lease(job["id"]).id == la.id  # its own open lease first
        assert b.lease(job["id"]) is None  # the only query is leased
        lb = b.lease(job["id"], wait=5)  # long poll until a's lease expires
        assert lb is not None and lb.id == la.id
