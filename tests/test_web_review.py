"""The answer page checks with the person before it sends, and speaks in region names.

A free demonstration is shown back (the regions it visited, in order, by name) with "send" and
"redo": a redo sends nothing, a send stores it. A membership demonstration that stops short of
the word is named as such on the page, and nothing goes to the server. On a phone no message
names a key or speaks the API, and the message box leaves the arrows in view. Chromium and the
fixtures as in test_web.py.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import test_web as web
from test_web import (
    KEYS,
    PARAMS,
    PHONE,
    cell_centre,
    free_start,
    open_context,
    replay_word,
    wrong_first_region,
)

from server.learning.dfa import load_task
from server.learning.planner import plan
from server.learning.world import GridMap

pytestmark = pytest.mark.browser
browser, server, client, world_map, watched = web.browser, web.server, web.client, web.world_map, web.watched

#: what a person on a touch screen must not be told: keys, and the API's own words
KEY_NAMES = re.compile(r"\b(Enter|Space|Backspace|arrow keys|W A S D|press)\b|\([YNURKH]\)|\bY or N\b")
API_WORDS = re.compile(r"accepted=|completed_at|\[\d+(, \d+)*\]|\"confirmed\"")


def answers_sent(page) -> list[str]:
    sent: list[str] = []
    page.on("request", lambda r: sent.append(r.url) if re.search(r"/answer($|\?)", r.url) else None)
    return sent


def test_a_free_demonstration_is_shown_back_before_it_is_sent_and_can_be_redone(client, watched, world_map):
    page, _ = watched
    task = load_task("task1")
    job = client.create_job(world_map["id"], params=PARAMS)
    sent = answers_sent(page)
    page.goto(job["answer_url"])
    page.wait_for_selector("#question[data-kind='demonstrate']:not([hidden])")
    page.wait_for_selector("#answer-card:not(.arming)")
    world = GridMap(np.asarray(world_map["grid"]))
    regions = world_map["regions"]

    # the route of a slip: into a region the task fails on; "send" shows it back, by name
    wrong_start, wrong_move, wrong = wrong_first_region(world, task)
    x, y, _ = cell_centre(page, world, wrong_start)
    page.mouse.click(x, y)
    page.keyboard.press(KEYS[wrong_move])
    page.keyboard.press("y")
    page.wait_for_selector("#review:not([hidden])")
    assert page.locator("#review-list > li").get_attribute("data-word") == str(wrong)
    text = page.inner_text("#review")
    assert "Check before sending" in text and "visits 1 region, in this order" in text
    assert regions[wrong].split(" ", 1)[1] in text  # the region's name
    assert page.locator("#btn-send").is_visible() and page.locator("#btn-redo").is_visible()
    page.wait_for_selector("#answer-card:not(.arming)")
    page.click("#btn-redo")
    assert page.locator("#review").is_hidden() and page.locator("#map").get_attribute("data-start") == ""
    assert page.locator("#answer-buttons").is_visible()
    assert sent == [] and client.demonstrations(job["id"]) == []

    # a path that visits no region can't be sent at all
    start, actions = free_start(world, task)
    page.keyboard.press("Enter")
    page.keyboard.press("y")
    page.wait_for_selector("#review:not([hidden])")
    assert "visits no region" in page.inner_text("#review") and page.locator("#btn-send").is_disabled()
    page.wait_for_selector("#answer-card:not(.arming)")
    page.click("#btn-back")  # back to the map: the recording is kept
    assert page.locator("#review").is_hidden()

    # the right route: shown back in order, then sent
    page.keyboard.press("r")
    x, y, _ = cell_centre(page, world, start)
    page.mouse.click(x, y)
    for a in actions:
        page.keyboard.press(KEYS[a])
    page.keyboard.press("y")
    word = tuple(replay_word(world, start, actions))
    page.wait_for_selector("#review:not([hidden])")
    page.wait_for_selector("#answer-card:not(.arming)")
    web.screenshot(page, "screenshot-review.png", full_page=False)
    web.send_reviewed(page, [word], regions)
    page.wait_for_selector("#answer-status:has-text('Demonstration sent')")
    assert len(sent) == 1
    stored = client.demonstrations(job["id"])
    assert [(d["start"], d["actions"]) for d in stored] == [(list(start), actions)]
    assert "Check before sending" in page.inner_text("#log")
    client.cancel(job["id"])


def test_on_a_phone_a_short_membership_path_is_named_before_sending_plainly(client, browser, world_map):
    task = load_task("task1")
    job = client.create_job(world_map["id"], params=PARAMS)
    context, watch = open_context(browser, **PHONE)
    page = context.new_page()
    sent = answers_sent(page)
    try:
        page.goto(job["answer_url"])
        page.wait_for_selector("#question[data-kind='demonstrate']:not([hidden])")
        page.wait_for_selector("#answer-card:not(.arming)")
        world = GridMap(np.asarray(world_map["grid"]))
        start, actions = free_start(world, task)
        x, y, _ = cell_centre(page, world, start)
        page.touchscreen.tap(x, y)
        for a in actions:
            page.tap(f"[data-move='{a}']")
        body = page.inner_text("body")
        assert not KEY_NAMES.search(body), KEY_NAMES.search(body)
        first = page.locator("#question").get_attribute("data-query-id")
        page.tap("#btn-yes")
        web.send_reviewed(page, [tuple(replay_word(world, start, actions))], world_map["regions"], tap=True)
        page.wait_for_selector("#answer-status:has-text('Demonstration sent')")
        assert len(sent) == 1

        # the demonstration's word confirmed (a tap), then membership questions: a no for the
        # empty word, then a yes with a path cut short
        qid, word = web.next_question(page, first)
        assert page.inner_text("#q-kind") == "asked again"
        page.tap("#btn-yes")
        qid, word = web.next_question(page, qid)
        while not word:
            page.tap("#btn-no")
            qid, word = web.next_question(page, qid)
        assert page.locator("#pad").is_visible()  # a yes wants demonstrations here
        body = page.inner_text("body")
        assert not KEY_NAMES.search(body), KEY_NAMES.search(body)
        found = plan(world, word)
        assert found is not None
        wstart, wactions = found
        page.evaluate(  # as a person holds it: the map and its arrows above the answer bar
            "window.scrollBy(0, document.getElementById('pad').getBoundingClientRect().bottom"
            " - document.getElementById('answer-card').getBoundingClientRect().top + 8)"
        )
        x, y, _ = cell_centre(page, world, wstart)
        page.touchscreen.tap(x, y)
        for a in wactions[:-1]:
            page.tap(f"[data-move='{a}']")
        before = len(sent)
        page.tap("#btn-yes")
        err = page.wait_for_selector("#answer-error:not([hidden])")
        text = err.inner_text()
        assert text.startswith("Not sent yet") and f"of the word's {len(word)} subgoals" in text, text
        assert world_map["regions"][word[-1]] in text  # the next region, by name
        assert len(sent) == before  # nothing went to the server
        page.wait_for_timeout(100)
        # the message box in the fixed bar leaves the arrows in view
        pad = page.locator("#pad").bounding_box()
        bar = page.locator("#answer-card").bounding_box()
        assert pad["y"] + pad["height"] <= bar["y"] + 1, (pad, bar)
        body = page.inner_text("body")
        assert not KEY_NAMES.search(body), KEY_NAMES.search(body)
        assert not API_WORDS.search(body), API_WORDS.search(body)
        q = {q["id"]: q for q in client.queries(job["id"])}[qid]
        assert q["status"] == "open"
        # finished: sent and taken
        page.tap(f"[data-move='{wactions[-1]}']")
        page.tap("#btn-yes")
        page.wait_for_selector("#answer-status:has-text('completes the task')")
        assert len(sent) == before + 1
        watch.check()
    finally:
        context.close()
        client.cancel(job["id"])
