"""Accessibility: axe-core (axe-playwright-python) on every page, on a desktop and a phone, finds
no serious or critical violation; each page has one level-one heading and landmarks; after
sign-in the focus is on the question; the phone's touch targets are 44 px or more; the map has
a text description of itself and of the agent's position. Chromium and the fixtures as in
test_web.py."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import test_web as web
from playwright.sync_api import TimeoutError as PlaywrightTimeout
from test_web import ADMIN, PARAMS, PHONE, open_context

from client.oracle import ScriptedOracle
from server.learning.dfa import load_task
from server.learning.world import GridMap

pytestmark = pytest.mark.browser
browser, server, client, world_map = web.browser, web.server, web.client, web.world_map
axe_sync = pytest.importorskip("axe_playwright_python.sync_playwright")

VIEWPORTS = {"desktop": {}, "phone": PHONE}


def serious(page) -> list[str]:
    """axe-core's serious and critical violations on the page, one line each."""
    results = axe_sync.Axe().run(page)
    out = []
    for v in results.response["violations"]:
        if v["impact"] in ("serious", "critical"):
            nodes = "; ".join(" ".join(n["target"]) if isinstance(n["target"], list) else str(n["target"])
                              for n in v["nodes"][:4])
            out.append(f"{v['impact']} {v['id']}: {v['help']} ({len(v['nodes'])}: {nodes})")
    return out


def landmarks(page) -> list[str]:
    """One level-one heading, one main landmark and a banner."""
    out = []
    if (n := page.locator("h1").count()) != 1:
        out.append(f"{n} h1 elements")
    if page.locator("main").count() != 1 or page.locator("header").count() < 1:
        out.append("no main or no header landmark")
    return out


@pytest.mark.parametrize("viewport", VIEWPORTS)
def test_every_page_passes_axe(client, browser, world_map, viewport):
    job = client.create_job(world_map["id"], params=PARAMS)
    context, watch = open_context(browser, **VIEWPORTS[viewport])
    found: dict[str, list[str]] = {}
    try:
        page = context.new_page()
        base = str(client.http.base_url)
        # the sign-in cards
        for path in ("/", f"/jobs/{job['id']}", f"/answer/{job['id']}"):
            page.goto(base + path)
            page.wait_for_selector("#auth-card:not([hidden])")
            found[f"{path} signed out"] = serious(page) + landmarks(page)
        # the jobs page and a job's page with the admin token
        page.goto(f"{base}/#token={ADMIN}")
        page.wait_for_selector("#jobs-body tr")
        found["jobs"] = serious(page) + landmarks(page)
        page.goto(f"{base}/jobs/{job['id']}#token={ADMIN}")
        page.wait_for_selector("#summary-card:not([hidden])")
        page.wait_for_timeout(300)
        found["job"] = serious(page) + landmarks(page)
        # the answer page: a question, its recording open
        page.goto(job["answer_url"])
        page.wait_for_selector("#question:not([hidden])")
        page.wait_for_selector("#answer-card:not(.arming)")
        found["answer"] = serious(page) + landmarks(page)
        # a membership question (its word's chips pending), the map's controls open
        qid = page.locator("#question").get_attribute("data-query-id")
        page.goto("about:blank")  # the page hands its question back as it goes
        assert ScriptedOracle(client, job["id"], load_task("task1"), seed=1).answer_one(wait=30)
        page.goto(job["answer_url"])
        web.next_question(page, qid)
        if page.locator("#btn-record").is_visible():
            page.click("#btn-record")
        found["membership"] = serious(page) + landmarks(page)
        watch.check()
    finally:
        context.close()
        client.cancel(job["id"])
    bad = {k: v for k, v in found.items() if v}
    for k, v in bad.items():
        print(viewport, k, v)
    assert not bad, bad


def test_focus_after_sign_in_touch_targets_and_the_map_in_words(client, browser, world_map):
    job = client.create_job(world_map["id"], params=PARAMS)
    context, watch = open_context(browser, **PHONE)
    watch.allow(r"HTTP 401|status of 401")
    try:
        page = context.new_page()
        page.goto(f"{client.http.base_url}/answer/{job['id']}")
        page.wait_for_selector("#auth-card:not([hidden])")
        page.fill("#auth-token", job["demonstrator_token"])
        page.press("#auth-token", "Enter")
        page.wait_for_selector("#question:not([hidden])")
        page.wait_for_function("document.activeElement && document.activeElement.id === 'q-title'")

        # every control a finger can reach is 44 px or more each way
        small = page.evaluate("""() => [...document.querySelectorAll(
            'button, a[href], summary, select, input:not([type=hidden]), textarea')]
            .filter(e => e.offsetParent !== null && getComputedStyle(e).visibility !== 'hidden')
            .map(e => [e.id || e.textContent.trim().slice(0, 20), e.getBoundingClientRect()])
            .filter(([, r]) => r.width < 44 || r.height < 44)
            .map(([n, r]) => `${n}: ${Math.round(r.width)}x${Math.round(r.height)}`)""")
        assert not small, small

        # the map in words, and where the agent is and what is near it
        desc = page.inner_text("#map-desc")
        assert f"{world_map['height']} rows and {world_map['width']} columns" in desc
        world = GridMap(np.asarray(world_map["grid"]))
        cells = [(r, c) for r in range(world.height) for c in range(world.width)]
        labels = [world.label(cell) for cell in cells]
        for k in sorted({k for k in labels if k is not None}):
            n = labels.count(k)
            assert f"{world_map['regions'][k]} ({n} cell{'s' if n > 1 else ''})" in desc, (k, desc)
        assert "map-desc" in page.locator("#map").get_attribute("aria-describedby")
        start = next(cell for cell, k in zip(cells, labels, strict=True) if k is None)
        # the tap places the agent (the position line changes from the suggested start); the
        # map may still move while the page settles after sign-in, so a tap that missed is
        # made again where the cell is now
        for _ in range(3):
            x, y, _ = web.cell_centre(page, world, start)
            page.touchscreen.tap(x, y)
            with contextlib.suppress(PlaywrightTimeout):
                page.wait_for_selector("#position:text-matches('^Agent at')", timeout=3000)
                break
        pos = page.inner_text("#position")
        assert pos.startswith(f"Agent at row {start[0]}, column {start[1]}, on no region; nearest: R"), pos
        watch.check()
    finally:
        context.close()
        client.cancel(job["id"])
