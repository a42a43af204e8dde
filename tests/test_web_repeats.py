"""Why it asks again: a word asked once more names the earlier answer in doubt (by question
number and answer), says why in plain words and how many more times it may come; the lease
carries the same, read from the stored answers. Chromium and the fixtures as in test_web.py."""

from __future__ import annotations

import re
import time

import pytest
import test_web as web
from test_web import PARAMS

from client.api import AtigClient
from client.oracle import ScriptedOracle
from server.learning.dfa import load_task
from server.learning.votes import MAX_VOTES

pytestmark = pytest.mark.browser
browser, server, client, world_map, watched = web.browser, web.server, web.client, web.world_map, web.watched


def test_a_repeat_says_which_answer_is_in_doubt_why_and_how_many_more(client, watched, world_map):
    page, _ = watched
    task = load_task("task1")
    job = client.create_job(world_map["id"], params={**PARAMS, "demonstrations_per_word": 0})
    script = AtigClient(str(client.http.base_url), job["demonstrator_token"], demonstrator="script")
    oracle = ScriptedOracle(script, job["id"], task, seed=1)
    deadline = time.monotonic() + 180
    again = None
    while time.monotonic() < deadline and again is None:
        lease = script.lease(job["id"], wait=2.0)
        if lease is None:
            continue
        # (a demonstration's own confirmation has no earlier answer: the oracle gives it)
        if lease.kind == "confirm" and "demonstration went this way" not in (lease.reason or ""):
            again = lease
            assert script.http.post(f"/api/queries/{lease.id}/release").status_code == 204
        else:
            oracle.answer_lease(lease)
    assert again is not None, "the job never asked a word again"
    # the earlier answers to the word, as stored
    asked = [q for q in client.queries(job["id"])
             if q["word"] == list(again.word) and q["status"] == "answered"]
    assert asked

    raw = script.http.post(f"/api/jobs/{job['id']}/queries/lease", params={"demonstrator": "script"}).json()
    assert raw["id"] == again.id
    rep = raw["repeat"]
    assert [(e["seq"], e["accepted"]) for e in rep["earlier"]] == [(q["seq"], q["accepted"]) for q in asked]
    assert rep["vote"] == len(asked) + 1 and rep["max_votes"] == MAX_VOTES
    assert rep["at_most_left"] == MAX_VOTES - len(asked)
    assert script.http.post(f"/api/queries/{again.id}/release").status_code == 204

    page.goto(job["answer_url"])
    page.wait_for_selector(f"#question[data-query-id='{again.id}']:not([hidden])")
    assert page.inner_text("#q-kind") == "asked again"
    reason = page.inner_text("#q-reason")
    assert reason.startswith("Why it is asked again: ") and not re.search(r"\[\d|True|False", reason), reason
    repeat = page.inner_text("#q-repeat")
    print(reason, repeat, sep="\n")
    said = "completes the task" if asked[0]["accepted"] else "does not complete the task"
    assert f"question {asked[0]['seq']}: “{said}”" in repeat, repeat
    assert f"at most {MAX_VOTES - len(asked)} more times, this one included" in repeat, repeat
    if len({q["accepted"] for q in asked}) == 1:  # nothing disagreed: the page doesn't say so
        assert "disagree" not in page.inner_text("#q-why")
    client.cancel(job["id"])
