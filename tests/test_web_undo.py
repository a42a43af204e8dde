"""Taking an answer back from the answer page: the page lists the person's recent answers,
"Take back" withdraws one (the vote leaves the ballot: the word is asked again, and one yes
then settles it as if the slip had never been), and a taken-back answer says so. Chromium and
the fixtures as in test_web.py."""

from __future__ import annotations

import pytest
import test_web as web

from client.oracle import ScriptedOracle
from server.learning.dfa import load_task

pytestmark = pytest.mark.browser
browser, server, client, world_map, watched = web.browser, web.server, web.client, web.world_map, web.watched


def test_a_wrong_click_taken_back_leaves_the_ballot(client, watched, world_map):
    page, watch = watched
    task = load_task("task1")
    job = client.create_job(world_map["id"], params=web.PARAMS)
    oracle = ScriptedOracle(client, job["id"], task, seed=1)
    assert oracle.answer_one(wait=30)  # the free demonstration
    try:
        page.goto(job["answer_url"])
        qid, word = web.next_question(page, None)
        assert page.locator("#q-kind").inner_text() == "asked again"  # its confirmation
        assert task.first_acceptance(word) is not None
        page.keyboard.press("n")  # the wrong click
        page.wait_for_selector(f"#mine li[data-query-id='{qid}'] button")
        assert "does not complete" in page.inner_text(f"#mine li[data-query-id='{qid}']")
        # the slip shows in the ballot: the word is asked again (a disagreement)
        again, same = web.next_question(page, qid)
        assert same == word
        page.click(f"#mine li[data-query-id='{qid}'] button")
        page.wait_for_selector(f"#mine li[data-query-id='{qid}']:has-text('taken back')")
        assert page.locator(f"#mine li[data-query-id='{qid}'] button").count() == 0
        # the question on the page no longer names the taken-back answer as the one in doubt
        page.wait_for_selector("#q-repeat:has-text('No earlier answer to this word')")
        page.wait_for_selector("#q-reason:has-text('a demonstration went this way')")
        page.locator("#mine-card").scroll_into_view_if_needed()
        web.screenshot(page, "screenshot-undo.png", full_page=False)
        status = {q["id"]: q["status"] for q in client.queries(job["id"])}
        assert status[qid] == "withdrawn"
        # without the no, one yes settles the word: the next question is L*'s, not this word
        # once more (with the no still counted it would be asked until a lead of two)
        page.wait_for_selector(f"#question[data-query-id='{again}']")
        page.keyboard.press("y")
        web.next_question(page, again)
        assert page.locator("#q-kind").inner_text() == "membership"
        watch.check()
    finally:
        client.cancel(job["id"])
