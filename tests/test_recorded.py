"""Demonstrations recorded elsewhere (with the job, or later in bulk) and IRL alone (method
"irl" with a known task): checked like any demonstration, stored with their source."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from service_helpers import BOTH_BACKENDS, FAST, ServeProcess, wait_finished
from sqlalchemy import select, text

from client.api import AtigClient
from server.db.models import DemonstrationRow, UploadRow
from server.learning.demonstrator import ScriptedDemonstrator
from server.learning.dfa import task1, task3
from server.learning.mapgen import generate_map

SIZE, MAP_SEED = 16, 0


def recorded(n: int, task=None, seed: int = 0) -> list[dict]:
    """``n`` demonstrations of ``task`` (task 3) on the test map, as sent."""
    world = generate_map(SIZE, SIZE, seed=MAP_SEED)
    demos = ScriptedDemonstrator(world, task or task3(), seed=seed).demonstrate(n)
    assert len(demos) == n
    names = world.world.actions
    return [{"start": list(d.start), "actions": [names[a] for a in d.actions]} for d in demos]


def admin_and_map(url: str, token: str) -> tuple[AtigClient, str]:
    admin = AtigClient(url, token)
    return admin, admin.generate_map(SIZE, SIZE, MAP_SEED)["id"]


def post_job(url: str, token: str, body: dict) -> httpx.Response:
    return httpx.post(f"{url}/api/jobs", json=body,
                      headers={"Authorization": f"Bearer {token}"}, timeout=30)


def stored_demonstrations(srv) -> list[DemonstrationRow]:
    with srv.app.state.db.session() as s:
        return list(s.scalars(select(DemonstrationRow)))


# -- IRL alone ---------------------------------------------------------------------------------
@pytest.mark.slow
@BOTH_BACKENDS
def test_an_irl_job_given_the_task_and_recorded_demonstrations_asks_nothing(
        database_url, admin_token):
    srv = ServeProcess(database_url, admin_token).start()  # `atig serve`, as deployed
    try:
        irl_job_asks_nothing(srv.url, admin_token)
    finally:
        srv.stop()


def irl_job_asks_nothing(url: str, admin_token: str) -> None:
    admin, map_id = admin_and_map(url, admin_token)
    job = admin.create_job(map_id, "irl", {"seed": 0}, task=task3().to_json(),
                           demonstrations=recorded(10))
    assert job["task"] == task3().to_json()
    done = wait_finished(admin, job["id"], timeout=600)
    assert done["status"] == "succeeded", done
    assert done["success_ratio"] > 0.95
    assert admin.queries(job["id"]) == []  # not one question, not even a demonstration
    assert done["questions_asked"] == 0
    # trained for the task given: its one hypothesis is the task
    hyps = admin._json("GET", f"/api/jobs/{job['id']}/hypotheses")
    assert [h["dfa"] for h in hyps] == [task3().to_json()]
    sources = {d["source"] for d in admin._json("GET", f"/api/jobs/{job['id']}/demonstrations")}
    assert sources == {"upload"}
    # its bundle carries the task it was trained for
    card = admin.model(job["id"])["card"]
    assert card["dfa"] == task3().to_json() and card["provenance"]["method"] == "irl"
    assert card["provenance"]["answers"] == 0


def test_an_irl_job_without_demonstrations_asks_for_them_and_checks_them_by_its_task(
        live_server, admin_token):
    admin, map_id = admin_and_map(live_server.url, admin_token)
    job = admin.create_job(map_id, "irl", FAST, task=task3().to_json())
    me = AtigClient(live_server.url, job["demonstrator_token"])
    q = me.lease(job["id"], wait=30)
    assert q is not None and q.kind == "demonstrate"
    wrong = recorded(1, task=task1())[0]  # task 1's way: 0,1,2,3 in any order task 3 rejects
    r = httpx.post(f"{live_server.url}/api/queries/{q.id}/answer",
                   json={"accepted": True, "demonstrations": [wrong]},
                   headers={"Authorization": f"Bearer {job['demonstrator_token']}"})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail["demonstration"] == 0 and "task rejects" in detail["message"]
    assert 0 <= detail["step"] < len(wrong["actions"])
    assert stored_demonstrations(live_server) == []
    me.answer(q.id, True, demonstrations=recorded(2))  # the task done: taken
    admin.cancel(job["id"])


@pytest.mark.parametrize("task, says", [
    (None, "give it as 'task'"),
    ({"states": ["a"], "initial": [], "accepting": [], "transitions": {}}, "initial state []"),
    ("task3", "a valid dictionary"),  # a task file, not a name
    ({"states": ["a"], "initial": "b", "accepting": [], "transitions": {"a": {}}},
     "initial state 'b'"),
    ({"states": ["a"], "initial": "a", "accepting": [],
      "transitions": {"a": {str(k): "a" for k in range(5)}}}, "unknown symbols"),
    ({"states": ["a"], "initial": "a", "accepting": ["a"],
      "transitions": {"a": {str(k): "a" for k in range(4)}}}, "complete before anything"),
])
def test_a_bad_task_is_a_422_naming_what_is_wrong(live_server, admin_token, task, says):
    _, map_id = admin_and_map(live_server.url, admin_token)
    body = {"map_id": map_id, "method": "irl"} | ({} if task is None else {"task": task})
    r = post_job(live_server.url, admin_token, body)
    assert r.status_code == 422, r.text
    assert says in r.text
    with live_server.app.state.db.session() as s:
        assert s.scalar(text("SELECT count(*) FROM jobs")) == 0


def test_a_task_goes_with_method_irl_only(live_server, admin_token):
    _, map_id = admin_and_map(live_server.url, admin_token)
    r = post_job(live_server.url, admin_token,
                 {"map_id": map_id, "method": "atig-dirl", "task": task3().to_json()})
    assert r.status_code == 422 and "only to method 'irl'" in r.text


def test_a_task_may_name_its_symbols_by_region(live_server, admin_token):
    admin, map_id = admin_and_map(live_server.url, admin_token)
    names = admin.get_map(map_id)["world"]["regions"]
    named = task3().to_json()
    named["transitions"] = {q: {names[int(k)]["name"]: r for k, r in moves.items()}
                            for q, moves in named["transitions"].items()}
    job = admin.create_job(map_id, "irl", FAST, task=named)
    assert job["task"] == task3().to_json()
    admin.cancel(job["id"])


# -- recorded demonstrations -------------------------------------------------------------------
@BOTH_BACKENDS
def test_a_batch_with_one_bad_demonstration_is_refused_whole(live_server, admin_token):
    admin, map_id = admin_and_map(live_server.url, admin_token)
    good = recorded(3)
    bad_at = 3  # a move the paper's world doesn't have (it has four)
    bad = {"start": good[1]["start"],
           "actions": [*good[1]["actions"][:bad_at], "up-left", *good[1]["actions"][bad_at:]]}
    r = post_job(live_server.url, admin_token,
                 {"map_id": map_id, "demonstrations": [good[0], bad, good[2]]})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail["demonstration"] == 1 and detail["step"] == bad_at
    assert "demonstration 1" in detail["message"]
    assert stored_demonstrations(live_server) == []
    job = admin.create_job(map_id, "atig-dirl", FAST)
    r = httpx.post(f"{live_server.url}/api/jobs/{job['id']}/demonstrations",
                   json={"demonstrations": [good[0], good[2], bad]},
                   headers={"Authorization": f"Bearer {admin_token}"})
    assert r.status_code == 422 and r.json()["detail"]["demonstration"] == 2, r.text
    with live_server.app.state.db.session() as s:
        assert s.scalars(select(UploadRow)).all() == []
        assert s.scalars(select(DemonstrationRow).where(
            DemonstrationRow.upload_id.is_not(None))).all() == []
    admin.cancel(job["id"])


def test_an_irl_job_refuses_a_recorded_demonstration_its_task_rejects(live_server, admin_token):
    _, map_id = admin_and_map(live_server.url, admin_token)
    demos = recorded(2) + recorded(1, task=task1())
    r = post_job(live_server.url, admin_token, {"map_id": map_id, "method": "irl",
                                                "task": task3().to_json(),
                                                "demonstrations": demos})
    assert r.status_code == 422, r.text
    assert r.json()["detail"]["demonstration"] == 2
    assert "task rejects" in r.json()["detail"]["message"]
    assert stored_demonstrations(live_server) == []


@pytest.mark.slow
def test_demonstrations_handed_in_later_are_stored_as_an_upload_and_taken(
        live_server, admin_token):
    admin, map_id = admin_and_map(live_server.url, admin_token)
    job = admin.create_job(map_id, "irl", FAST, task=task3().to_json())
    me = AtigClient(live_server.url, job["demonstrator_token"])
    assert me.lease(job["id"], wait=30).kind == "demonstrate"  # it has none: it asks
    # the job's own token may hand them in (so may the admin)
    assert me.hand_in(job["id"], recorded(5)) == {"upload_id": 1, "demonstrations": 5}
    done = wait_finished(admin, job["id"], timeout=600)
    assert done["status"] in ("succeeded", "failed"), done
    assert done["history"][0]["demonstrations_used"] == 5
    # the request it made is no longer needed: nothing was answered
    assert [q["status"] for q in admin.queries(job["id"])] == ["obsolete"]
    rows = stored_demonstrations(live_server)
    assert len(rows) == 5 and all(r.upload_id == 1 and r.answer_id is None for r in rows)
    with live_server.app.state.db.session() as s:
        assert s.get(UploadRow, 1).uploaded_by == f"job:{job['id']}"
    r = httpx.post(f"{live_server.url}/api/jobs/{job['id']}/demonstrations",
                   json={"demonstrations": recorded(1)},
                   headers={"Authorization": f"Bearer {admin_token}"})
    assert r.status_code == 409, r.text  # it has ended


def test_only_the_admin_and_the_jobs_token_hand_in(live_server, admin_token):
    admin, map_id = admin_and_map(live_server.url, admin_token)
    one = admin.create_job(map_id, "atig-dirl", FAST)
    other = admin.create_job(map_id, "atig-dirl", FAST)
    r = httpx.post(f"{live_server.url}/api/jobs/{one['id']}/demonstrations",
                   json={"demonstrations": recorded(1)},
                   headers={"Authorization": f"Bearer {other['demonstrator_token']}"})
    assert r.status_code == 403, r.text
    assert stored_demonstrations(live_server) == []
    for j in (one, other):
        admin.cancel(j["id"])


@pytest.mark.slow
def test_atig_run_with_method_irl_learns_the_reward_for_the_task_given(tmp_path):
    atig = str(Path(sys.executable).with_name("atig"))
    proc = subprocess.run([atig, "run", "--method", "irl", "--size", "10", "10",
                           "--max-steps", "40", "--out", str(tmp_path)], capture_output=True,
                          text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads(next(tmp_path.glob("*/report.json")).read_text())
    assert report["dfa"] == task3().to_json() and report["status"] == "succeeded"
    assert report["questions"] == 1  # the one request for a demonstration, no membership
