"""Evaluations as job work, over a real `atig serve` (a child process on a SQLite file): the
request stores and submits, the server's runner computes; the numbers are those of planning
and scoring directly; ``wait=0`` answers 202 with a ``Location`` to poll; an evaluation left
pending by a server that was SIGKILLed is finished after the restart. (The PostgreSQL side,
a worker computing while the web process only enqueues, is in test_workers.py.)"""

from __future__ import annotations

import base64
import secrets
import time
from dataclasses import dataclass

import numpy as np
import pytest
from safetensors.torch import load as safetensors_load
from service_helpers import ServeProcess, run_oracles, start_job, wait_finished
from sqlalchemy import create_engine, text, update

from client.api import AtigClient
from server.db.models import EvaluationRow
from server.db.session import Database
from server.jobs.evaluations import run_evaluation
from server.learning.dfa import DFA
from server.learning.evaluate import policy_on, score, task_judge
from server.learning.mapgen import generate_map
from server.learning.params import AtigParams
from server.learning.product import dfa_memory
from server.learning.world import GridMap

pytestmark = pytest.mark.slow  # every test reads a job trained to its end

#: small training; a seed of its own, so that the rollouts' seed is seen to be the job's
PARAMS = {"max_steps": 60, "min_steps": 30, "seed": 7}


@dataclass
class Trained:
    srv: ServeProcess
    admin: AtigClient
    job: dict
    #: the job's demonstrator token
    token: str
    #: a map the job never saw, with slip: success ratios strictly between 0 and 1
    other_map: dict


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One server and one finished task-1 job with a trained model, for the whole module."""
    tmp = tmp_path_factory.mktemp("evaluations")
    token = secrets.token_urlsafe(16)
    srv = ServeProcess(tmp / "atig.db", token, log=tmp / "serve.log").start()
    try:
        admin, job = start_job(srv.url, token, params=PARAMS)
        _, threads = run_oracles(srv.url, job, "task1")
        final = wait_finished(admin, job["id"])
        for t in threads:
            t.join(timeout=10)
        assert final["status"] in ("succeeded", "failed") and admin.model(job["id"]), final
        yield Trained(srv, admin, final, job["demonstrator_token"], admin.generate_map(12, 12, 5, slip=0.3))
    finally:
        srv.stop()


def expected(t: Trained, worlds: list[GridMap], rollouts: int,
             seed: int | None = None) -> list[float]:
    """The success ratios computed here, from the exported model, as the service promises
    to: the job's DFA judges, each map's rollouts from ``default_rng(job seed)`` (or
    ``seed``)."""
    export = t.admin.model(t.job["id"])
    state = safetensors_load(base64.b64decode(export["weights_safetensors_base64"]))
    card = export["card"]
    dfa = DFA.from_json(card["dfa"])
    if seed is None:
        seed = AtigParams.from_flat("atig-dirl", t.job["params"]).seed
    out = []
    for world in worlds:
        mdp, pol = policy_on(world, dfa_memory(dfa), state, card["gamma"])
        out.append(score(mdp, pol, task_judge(dfa), rollouts, np.random.default_rng(seed))
                   .success_ratio)
    return out


def world_of(t: Trained, map_id: str) -> GridMap:
    m = t.admin.get_map(map_id)
    return GridMap(np.asarray(m["grid"]), slip=m["slip"])


def post(t: Trained, body: dict, wait: float | None = None, token: str | None = None):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    params = {} if wait is None else {"wait": wait}
    return t.admin.http.post(f"/api/jobs/{t.job['id']}/evaluations", json=body, params=params,
                             headers=headers, timeout=120)


def poll(t: Trained, location: str, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ev = t.admin.http.get(location).json()
        if ev["status"] != "pending":
            return ev
        time.sleep(0.2)
    raise TimeoutError(f"{location} still pending after {timeout:g} s")


def test_a_post_answers_with_the_numbers_planning_and_scoring_give(trained):
    t = trained
    slippery = t.admin.generate_map(14, 14, 6, slip=0.5)
    body = {"maps": [t.job["map_id"], t.other_map["id"], slippery["id"]],
            "generate": {"height": 10, "width": 10, "seed": 3}, "count": 2, "rollouts": 150}
    r = post(t, body)
    assert r.status_code == 200, r.text
    ev = r.json()
    assert ev["status"] == "done" and ev["error"] is None, ev
    assert ev["judged_by"] == "the job's learned DFA"
    assert ev["request"] == body and ev["job_id"] == t.job["id"]
    assert ev["finished_at"] >= ev["created_at"]
    names = [t.job["map_id"], t.other_map["id"], slippery["id"], "generated:10x10:seed=3",
             "generated:10x10:seed=4"]
    assert [x["map"] for x in ev["results"]] == names
    worlds = [world_of(t, t.job["map_id"]), world_of(t, t.other_map["id"]),
              world_of(t, slippery["id"]), generate_map(10, 10, 3), generate_map(10, 10, 4)]
    want = expected(t, worlds, 150)
    # the slip makes the figures depend on the draws, so the comparison sees the rngs
    assert sum(0 < x < 1 for x in want) >= 2, want
    assert expected(t, worlds, 150, seed=0) != want
    assert [x["success_ratio"] for x in ev["results"]] == want
    assert ev["mean"] == float(np.mean(want))
    # the same request again: a new evaluation, the same numbers
    again = post(t, body).json()
    assert again["id"] != ev["id"] and again["results"] == ev["results"]
    # the client's evaluate returns the finished body
    assert t.admin.evaluate(t.job["id"], **body)["results"] == ev["results"]


def test_wait_zero_answers_202_with_a_location_that_shows_it_done_later(trained):
    t = trained
    body = {"generate": {"height": 24, "width": 24, "seed": 11}, "count": 3, "rollouts": 300}
    r = post(t, body, wait=0)
    assert r.status_code == 202, r.text
    ev = r.json()
    location = f"/api/jobs/{t.job['id']}/evaluations/{ev['id']}"
    assert r.headers["location"] == location
    assert ev["status"] == "pending"
    assert ev["results"] is None and ev["mean"] is None and ev["finished_at"] is None
    done = poll(t, location)
    assert done["status"] == "done" and done["id"] == ev["id"], done
    assert [x["success_ratio"] for x in done["results"]] == expected(
        t, [generate_map(24, 24, s) for s in (11, 12, 13)], 300)
    # the client follows a 202 to the end by itself
    followed = t.admin.evaluate(t.job["id"], wait=0, poll=0.2, **body)
    assert followed["status"] == "done" and followed["results"] == done["results"]


def test_list_newest_first_and_what_is_refused(trained):
    t = trained
    job_id = t.job["id"]
    body = {"maps": [t.other_map["id"]], "rollouts": 20}
    first = post(t, body).json()
    second = post(t, body).json()
    listed = t.admin.evaluations(job_id)
    ids = [e["id"] for e in listed]
    assert ids.index(second["id"]) < ids.index(first["id"])
    assert [e["created_at"] for e in listed] == sorted((e["created_at"] for e in listed),
                                                       reverse=True)
    assert t.admin.evaluation(job_id, first["id"]) == first
    # another job (not trained) on the same map: nothing to evaluate, and not its evaluations
    other = t.admin.create_job(t.job["map_id"], "atig-dirl", {"max_steps": 1})
    t.admin.cancel(other["id"])
    http = t.admin.http
    assert http.get(f"/api/jobs/{other['id']}/evaluations/{first['id']}").status_code == 404
    assert http.get(f"/api/jobs/{other['id']}/evaluations").json() == []
    assert http.get(f"/api/jobs/{job_id}/evaluations/nosuchid").status_code == 404
    assert http.get("/api/jobs/nosuchjob/evaluations").status_code == 404
    r = http.post(f"/api/jobs/{other['id']}/evaluations", json=body)
    assert r.status_code == 409 and "no trained model" in r.json()["detail"]
    r = http.post("/api/jobs/nosuchjob/evaluations", json=body)
    assert r.status_code == 404
    before = len(t.admin.evaluations(job_id))
    r = post(t, {"maps": [t.other_map["id"], "nosuchmap"]})
    assert r.status_code == 404 and "nosuchmap" in r.json()["detail"]
    for bad in ({}, {"generate": {"height": 10, "width": 10, "seed": 1}},
                {"maps": [t.other_map["id"]], "rollouts": 1}):
        assert post(t, bad).status_code == 422, bad
    for wait in (-1, 301, "soon"):
        assert post(t, body, wait=wait).status_code == 422, wait
    assert len(t.admin.evaluations(job_id)) == before  # nothing refused was stored
    # admin only: the job's demonstrator token reads the job, but not its evaluations
    as_demo = {"Authorization": f"Bearer {t.token}"}
    assert http.get(f"/api/jobs/{job_id}", headers=as_demo).status_code == 200
    assert post(t, body, token=t.token).status_code == 403
    assert http.get(f"/api/jobs/{job_id}/evaluations", headers=as_demo).status_code == 403
    assert http.get(f"/api/jobs/{job_id}/evaluations/{first['id']}",
                    headers=as_demo).status_code == 403


def _pending_rows(db_url: str) -> list[str]:
    eng = create_engine(db_url)
    try:
        with eng.connect() as c:
            return list(c.execute(text("SELECT id FROM evaluations WHERE status = 'pending'"))
                        .scalars())
    finally:
        eng.dispose()


def test_a_failure_is_stored_and_a_finished_evaluation_is_left_alone(trained):
    """A pending evaluation that can no longer run (its map is not there: stored behind the
    request's checks) ends ``failed`` with the reason; running it again changes nothing."""
    t = trained
    db = Database(t.srv.db_url)
    try:
        with db.session() as s:
            row = EvaluationRow(job_id=t.job["id"], status="pending",
                                request={"maps": ["gone"], "generate": None, "count": 0,
                                         "rollouts": 20})
            s.add(row)
            s.flush()
            broken = row.id
        assert run_evaluation(db, broken) == "failed"
        ev = t.admin.evaluation(t.job["id"], broken)
        assert ev["status"] == "failed" and ev["error"] == "no map 'gone'", ev
        assert ev["results"] is None and ev["finished_at"] is not None
        assert run_evaluation(db, broken) == "failed"
        assert t.admin.evaluation(t.job["id"], broken) == ev
        assert run_evaluation(db, "nosuchevaluation") is None
    finally:
        db.engine.dispose()


def test_an_evaluation_left_pending_by_a_killed_server_is_finished_after_restart(trained):
    t = trained
    body = {"generate": {"height": 32, "width": 32, "seed": 21}, "count": 8, "rollouts": 200}
    r = post(t, body, wait=0)
    assert r.status_code == 202, r.text
    ev = r.json()
    t.srv.kill()
    assert ev["id"] in _pending_rows(t.srv.db_url)  # the kill cut it short
    t.srv.start()
    done = poll(t, f"/api/jobs/{t.job['id']}/evaluations/{ev['id']}", timeout=180)
    assert done["status"] == "done", done
    assert len(done["results"]) == 8
    # the same numbers a run that was never interrupted gives (the first two maps, here)
    assert [x["success_ratio"] for x in done["results"][:2]] == expected(
        t, [generate_map(32, 32, 21), generate_map(32, 32, 22)], 200)
    assert _pending_rows(t.srv.db_url) == []


def test_without_a_runner_the_web_process_runs_it_itself(trained, tmp_path):
    """``ATIG_RUN_JOBS=false``: nothing runs job work, so the request's own server does."""
    t = trained
    body = {"maps": [t.other_map["id"]], "rollouts": 50}
    want = expected(t, [world_of(t, t.other_map["id"])], 50)
    t.srv.stop()
    bare = ServeProcess(t.srv.db_url, t.srv.token, env={"ATIG_RUN_JOBS": "false"},
                        log=tmp_path / "bare.log").start()
    try:
        r = bare.client().http.post(f"/api/jobs/{t.job['id']}/evaluations", json=body,
                                    timeout=120)
        assert r.status_code == 200 and r.json()["status"] == "done", r.text
        assert [x["success_ratio"] for x in r.json()["results"]] == want
    finally:
        bare.stop()
        t.srv.start()


def test_evaluations_waiting_at_once_are_capped_per_job(trained):
    """ATIG_MAX_PENDING_EVALUATIONS (4) of a job pending: one more is refused 429 at once, not
    queued behind them; once they are done, it is taken again."""
    t = trained
    db = Database(t.srv.db_url)
    try:
        with db.session() as s:
            waiting = [EvaluationRow(job_id=t.job["id"], status="pending", request={
                "maps": [t.job["map_id"]], "generate": None, "count": 0, "rollouts": 20})
                for _ in range(4)]
            s.add_all(waiting)
            s.flush()
            ids = [w.id for w in waiting]
        r = post(t, {"maps": [t.job["map_id"]], "rollouts": 20}, wait=0)
        assert r.status_code == 429 and "still pending" in r.json()["detail"], r.text
        assert r.headers["retry-after"] == "5"
        with db.session() as s:
            s.execute(update(EvaluationRow).where(EvaluationRow.id.in_(ids))
                      .values(status="failed", error="cleared by the test"))
        r = post(t, {"maps": [t.job["map_id"]], "rollouts": 20}, wait=0)
        assert r.status_code in (200, 202), r.text
    finally:
        db.engine.dispose()


#: the largest evaluation a request may ask for on generated maps: tens of seconds of CPU
LONG = {"generate": {"height": 128, "width": 128, "seed": 31}, "count": 20, "rollouts": 5000}


def _short(t: Trained) -> dict:
    return {"maps": [t.job["map_id"]], "rollouts": 20}


def test_a_running_evaluation_is_cancelled_within_a_second_and_a_finished_one_is_409(trained):
    """The runner computes evaluations one at a time: one queued behind a long one finishes
    seconds after the long one is cancelled, not minutes; a queued one cancelled never runs;
    a finished or cancelled one is 409, another job's 404, a demonstrator's token 403."""
    t = trained
    job_id, http = t.job["id"], t.admin.http
    long = post(t, LONG, wait=0).json()
    queued = post(t, _short(t), wait=0).json()
    behind = post(t, _short(t), wait=0).json()
    time.sleep(2.0)  # the long one is planning its first maps by now
    assert t.admin.evaluation(job_id, long["id"])["status"] == "pending"
    # the one queued first is cancelled before it runs: it never does
    gone = t.admin.cancel_evaluation(job_id, queued["id"])
    assert gone["status"] == "cancelled" and gone["results"] is None, gone
    assert gone["finished_at"] is not None and gone["error"]
    r = http.post(f"/api/jobs/{job_id}/evaluations/{long['id']}/cancel",
                  headers={"Authorization": f"Bearer {t.token}"})
    assert r.status_code == 403, r.text
    cancelled_at = time.monotonic()
    r = http.post(f"/api/jobs/{job_id}/evaluations/{long['id']}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text
    done = poll(t, f"/api/jobs/{job_id}/evaluations/{behind['id']}", timeout=60)
    took = time.monotonic() - cancelled_at
    assert done["status"] == "done", done
    # (the short one's own compute, a tick and the polls; the long one would have held the
    # runner for a further 15 s or more)
    assert took < 5.0, took
    for ev_id in (long["id"], queued["id"]):
        ev = t.admin.evaluation(job_id, ev_id)
        assert ev["status"] == "cancelled" and ev["results"] is None and ev["mean"] is None, ev
    for ev_id, was in ((long["id"], "cancelled"), (behind["id"], "done")):
        r = http.post(f"/api/jobs/{job_id}/evaluations/{ev_id}/cancel")
        assert r.status_code == 409 and f"is {was} already" in r.json()["detail"], r.text
    assert t.admin.evaluation(job_id, behind["id"]) == done  # a refused cancel changes nothing
    assert http.post(f"/api/jobs/{job_id}/evaluations/nosuchid/cancel").status_code == 404
    other = t.admin.create_job(t.job["map_id"], "atig-dirl", {"max_steps": 1})
    t.admin.cancel(other["id"])
    assert http.post(f"/api/jobs/{other['id']}/evaluations/{behind['id']}/cancel"
                     ).status_code == 404


def test_a_cancel_stops_a_run_between_maps_without_a_flag(trained, monkeypatch):
    """Whatever runs an evaluation looks at its row between two maps: a run with no cancel
    flag (a process that never heard of the cancel) stops at the next map. (The row is
    stored here, never submitted: the server's runner doesn't take it.)"""
    from server.jobs import evaluations

    t = trained
    db = Database(t.srv.db_url)
    try:
        with db.session() as s:
            row = EvaluationRow(job_id=t.job["id"], status="pending", request={
                "maps": [], "generate": {"height": 48, "width": 48, "seed": 5}, "count": 20,
                "rollouts": 2000})
            s.add(row)
            s.flush()
            ev_id = row.id
        calls = []
        real = evaluations._status

        def status_then_cancel(db_, eid):  # the first look between maps: cancelled meanwhile
            calls.append(eid)
            if len(calls) == 1:
                evaluations.cancel_evaluation(db, t.job["id"], ev_id)
            return real(db_, eid)

        monkeypatch.setattr(evaluations, "_status", status_then_cancel)
        assert run_evaluation(db, ev_id) == "cancelled"
        assert len(calls) == 2  # one look after the first map, one to say what it stays
        with db.session() as s:
            row = s.get(EvaluationRow, ev_id)
            assert row.status == "cancelled" and row.results is None
    finally:
        db.engine.dispose()


def test_a_job_trains_while_a_long_evaluation_runs(trained):
    """Evaluations have a slot of their own: a job that reaches training while the runner
    evaluates reports training progress at once, not once the evaluation is done (which
    took the training lock for its whole run)."""
    t = trained
    job_id = t.job["id"]
    long = [post(t, {**LONG, "generate": {**LONG["generate"], "seed": seed}}, wait=0).json()
            for seed in (41, 61, 81)]  # about a minute of evaluating, one after another
    _, job = start_job(t.srv.url, t.srv.token, map_seed=3, params=PARAMS)
    _, threads = run_oracles(t.srv.url, job, "task1")
    training_at = progress_at = None
    deadline = time.monotonic() + 120
    try:
        while progress_at is None and time.monotonic() < deadline:
            now = t.admin.job(job["id"])
            if training_at is None and now["stage"]["doing"] == "training":
                training_at = time.monotonic()
            if training_at is not None and now["success_ratio"] is not None:
                progress_at = time.monotonic()
                running = [e["id"] for e in t.admin.evaluations(job_id)
                           if e["id"] in {x["id"] for x in long} and e["status"] == "pending"]
            time.sleep(0.1)
        assert progress_at is not None, "the job never reported training progress"
        assert running, "the evaluations were over before the job trained: nothing was shown"
        # (seconds: its first gradient steps; behind the evaluation it waited 20 s or more)
        assert progress_at - training_at < 6.0, progress_at - training_at
    finally:
        for e in long:
            if t.admin.evaluation(job_id, e["id"])["status"] == "pending":
                t.admin.cancel_evaluation(job_id, e["id"])
        t.admin.cancel(job["id"])
        for th in threads:
            th.join(timeout=10)


def test_evaluations_waiting_at_once_are_capped_server_wide(trained, tmp_path):
    """ATIG_MAX_PENDING_EVALUATIONS_TOTAL of all jobs' pending: one more of any job is 429
    with Retry-After, though that job has none pending; one fewer and it is taken."""
    t = trained
    other = t.admin.create_job(t.job["map_id"], "atig-dirl", {"max_steps": 1})
    t.admin.cancel(other["id"])
    t.srv.stop()
    capped = ServeProcess(t.srv.db_url, t.srv.token, log=tmp_path / "capped.log",
                          env={"ATIG_MAX_PENDING_EVALUATIONS_TOTAL": "3"}).start()
    db = Database(t.srv.db_url)
    ids: list[str] = []
    try:
        with db.session() as s:  # (stored after the runner started: it doesn't take them)
            waiting = [EvaluationRow(job_id=other["id"], status="pending", request={
                "maps": [t.job["map_id"]], "generate": None, "count": 0, "rollouts": 20})
                for _ in range(3)]
            s.add_all(waiting)
            s.flush()
            ids = [w.id for w in waiting]
        http = capped.client().http
        url = f"/api/jobs/{t.job['id']}/evaluations"
        body = {"maps": [t.job["map_id"]], "rollouts": 20}
        r = http.post(url, json=body, params={"wait": 0})
        assert r.status_code == 429 and "on this server" in r.json()["detail"], r.text
        assert r.headers["retry-after"] == "5"
        # (not the job's own cap: it has none pending)
        assert "pending" not in {e["status"] for e in capped.client().evaluations(t.job["id"])}
        with db.session() as s:
            s.execute(update(EvaluationRow).where(EvaluationRow.id == ids[0])
                      .values(status="failed", error="cleared by the test"))
        r = http.post(url, json=body, params={"wait": 30})
        assert r.status_code == 200 and r.json()["status"] == "done", r.text
    finally:
        with db.session() as s:
            s.execute(update(EvaluationRow).where(EvaluationRow.id.in_(ids))
                      .values(status="failed", error="cleared by the test"))
        db.engine.dispose()
        capped.stop()
        t.srv.start()
