"""The browser UI against a real server on loopback, driven by Debian's Chromium (Playwright).

The answer page: a negative membership query answered with a key, a positive one teleoperated
with key presses along a planned path (first cut short: the server's 422 reason is shown in
place), and the demonstration stored by the server. The job page: the hypothesis DFA and the
success curve arrive over Server-Sent Events while a scripted oracle drives the job. The jobs
page: token entry, a generated map previewed, a job started and its demonstrator link shown.
Each test saves a screenshot under docs/.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from client.api import AtigClient
from client.embedded import EmbeddedServer
from client.oracle import ScriptedOracle
from server.learning.demonstrator import shortest_completion
from server.learning.dfa import load_task
from server.learning.planner import plan
from server.learning.world import GridMap

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
ADMIN = "web-test-admin-token"
DOCS = Path(__file__).resolve().parents[1] / "docs"
# small and quick: a 12x12 map, short training
PARAMS = {"demonstrations_per_word": 2, "max_steps": 20, "min_steps": 5, "eval_every": 5,
          "rollouts": 50, "seed": 0}
KEYS = {"up": "ArrowUp", "down": "ArrowDown", "left": "ArrowLeft", "right": "ArrowRight"}
WASD = {"up": "w", "down": "s", "left": "a", "right": "d"}


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory, browser):
    with EmbeddedServer(tmp_path_factory.mktemp("web"), ADMIN) as srv:
        yield srv


@pytest.fixture(scope="module")
def client(server):
    c = AtigClient(server.url, ADMIN, demonstrator="scripted-test")
    yield c
    c.close()


@pytest.fixture(scope="module")
def world_map(client):
    return client.generate_map(12, 12, seed=3)


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    p = context.new_page()
    errors: list[str] = []
    p.on("pageerror", lambda exc: errors.append(str(exc)))
    p.set_default_timeout(20_000)
    yield p
    context.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


def screenshot(p, name: str, full_page: bool = True) -> None:
    DOCS.mkdir(exist_ok=True)
    path = DOCS / name
    p.screenshot(path=str(path), full_page=full_page)
    assert path.stat().st_size < 400_000, f"{name} is {path.stat().st_size} bytes"


def next_question(p, after: str | None) -> tuple[str, tuple[int, ...]]:
    """Wait for a question other than ``after``; its id and word."""
    sel = "#question:not([hidden])" + (f":not([data-query-id='{after}'])" if after else "")
    q = p.wait_for_selector(sel)
    return q.get_attribute("data-query-id"), tuple(
        int(x) for x in (q.get_attribute("data-word") or "").split(",") if x)


def test_answer_page_negative_positive_and_a_rejected_path(client, page, world_map):
    task = load_task("task1")
    job = client.create_job(world_map["id"], params=PARAMS)
    kinds: list[str] = []
    oracle = ScriptedOracle(client, job["id"], task, seed=1, on_answer=lambda k, w, a: kinds.append(k))
    assert oracle.answer_one(wait=30) and kinds == ["demonstrate"]

    page.goto(job["answer_url"])
    assert "#token=" not in page.url  # the token leaves the address bar
    expect_word = page.wait_for_selector("#q-word .subgoal, #q-word .empty-word")
    assert expect_word is not None

    # negative questions, answered with N, until the truthful answer is yes
    qid, word = next_question(page, None)
    negatives = 0
    while task.first_acceptance(word) is None:
        assert page.locator("#q-kind").inner_text() == "membership"
        page.keyboard.press("n")
        page.wait_for_selector("#answer-status:has-text('does not complete')")
        negatives += 1
        qid, word = next_question(page, qid)
        assert negatives < 20
    assert negatives >= 1
    rejected = [q for q in client.queries(job["id"]) if q["accepted"] is False]
    assert len(rejected) >= negatives

    # the positive question: the suggested start with Enter, then the planned key presses
    assert page.locator("#q-word .subgoal").count() == len(word)
    assert "2 demonstrations wanted" in page.locator("#q-meta").inner_text()
    page.keyboard.press("Enter")
    start = tuple(int(x) for x in page.locator("#map").get_attribute("data-start").split(","))
    grid = GridMap(np.asarray(world_map["grid"]))
    found = plan(grid, word, start=start)
    assert found is not None
    _, actions = found
    assert len(actions) >= 2
    for i, a in enumerate(actions[:-1]):  # all but the last step: the word is left unfinished
        page.keyboard.press(KEYS[a] if i % 2 else WASD[a])
    assert page.locator("#map").get_attribute("data-steps") == str(len(actions) - 1)
    assert "On track" in page.locator("#track").inner_text()
    assert page.locator("#q-word .chip.done").count() == len(word) - 1
    assert page.locator("#q-word .chip.next").count() == 1
    screenshot(page, "screenshot-answer.png", full_page=False)

    # an extra step undone, then the short path sent: the server's reason is shown in place
    page.keyboard.press(KEYS[actions[-1]])
    page.keyboard.press("Backspace")
    assert page.locator("#map").get_attribute("data-steps") == str(len(actions) - 1)
    page.keyboard.press("y")
    err = page.wait_for_selector("#answer-error:not([hidden])")
    assert "ends after" in err.inner_text() and f"of the word's {len(word)} subgoals" in err.inner_text()
    assert page.locator("#question").get_attribute("data-query-id") == qid

    # finish the path and answer yes: the next question follows, the server has the demonstration
    page.keyboard.press(KEYS[actions[-1]])
    assert "realises the whole word" in page.locator("#track").inner_text()
    page.keyboard.press("y")
    page.wait_for_selector("#answer-status:has-text('completes the task')")
    stored = client.demonstrations(job["id"])
    assert {"start": list(start), "actions": actions, "word": list(word)} in [
        {k: d[k] for k in ("start", "actions", "word")} for d in stored]
    answered = {q["id"]: q for q in client.queries(job["id"])}
    assert answered[qid]["status"] == "answered" and answered[qid]["accepted"] is True

    # the next question on a phone-width screen: nothing overflows sideways
    next_question(page, qid)
    page.set_viewport_size({"width": 390, "height": 844})
    page.wait_for_timeout(200)
    assert page.evaluate("document.documentElement.scrollWidth") <= 390
    client.cancel(job["id"])


def test_job_page_draws_the_dfa_and_the_curve_live(client, page, world_map):
    task = load_task("task1")
    job = client.create_job(world_map["id"], params=PARAMS)
    page.goto(f"{client.http.base_url}/jobs/{job['id']}#token={ADMIN}")
    page.wait_for_selector("#summary-card:not([hidden])")
    assert page.locator("#curve svg").get_attribute("data-points") == "0"
    assert page.locator("#dfa svg").count() == 0

    # a demonstrator link from a pasted token
    page.fill("#link-token", job["demonstrator_token"])
    page.click("#link-form button")
    assert page.locator("#link-url").input_value() == job["answer_url"]

    stop = threading.Event()
    oracle = ScriptedOracle(AtigClient(client.http.base_url.__str__(), job["demonstrator_token"],
                                       demonstrator="scripted-test"), job["id"], task, seed=1, stop=stop)
    runner = threading.Thread(target=oracle.run, kwargs={"poll": 1.0}, daemon=True)
    runner.start()
    try:
        # the first points and the first hypothesis arrive without a reload
        # (selectors, not wait_for_function: the pages' CSP forbids the eval it relies on)
        page.wait_for_selector("#curve svg[data-points]:not([data-points='0'])", timeout=45_000)
        page.wait_for_selector("#dfa svg g.state", timeout=45_000)
        page.wait_for_selector("#summary-card[data-status='succeeded']", timeout=60_000)
        page.wait_for_selector("#stream-state.ended")
    finally:
        stop.set()
        runner.join(timeout=15)
    final = client.job(job["id"])
    hyps = client.hypotheses(job["id"])
    latest = hyps[-1]
    page.wait_for_selector(f"#dfa[data-iteration='{latest['iteration']}']", state="attached")
    assert page.locator("#dfa svg g.state").count() == len(latest["dfa"]["states"])
    assert page.locator("#dfa svg g.state.accepting").count() == len(latest["dfa"]["accepting"]) >= 1
    assert page.locator("#dfa svg g.state.initial").count() == 1
    points = sum(len(h["success_curve"]) for h in final["history"])
    page.wait_for_selector(f"#curve svg[data-points='{points}']", state="attached")
    assert page.locator("#curve svg polyline.series").count() == len(
        [h for h in final["history"] if h["success_curve"]])
    assert page.locator("#demo-select option").count() == len(client.demonstrations(job["id"]))
    assert page.locator("#events li").count() > 5

    # an earlier hypothesis from the selector
    if len(hyps) > 1:
        first = hyps[0]
        page.select_option("#dfa-select", str(first["iteration"]))
        page.wait_for_selector(f"#dfa[data-iteration='{first['iteration']}']", state="attached")
        assert page.locator("#dfa svg g.state").count() == len(first["dfa"]["states"])
        page.select_option("#dfa-select", str(latest["iteration"]))
        page.wait_for_selector(f"#dfa[data-iteration='{latest['iteration']}']", state="attached")
    page.click("#demo-play")
    page.wait_for_timeout(600)
    screenshot(page, "screenshot-job.png")


def test_jobs_page_lists_jobs_and_starts_one(client, page):
    page.goto(f"{client.http.base_url}/")
    page.wait_for_selector("#auth-card:not([hidden])")
    page.fill("#auth-token", "not-the-token")
    page.press("#auth-token", "Enter")
    page.wait_for_selector("#auth-error:not([hidden])")
    page.fill("#auth-token", ADMIN)
    page.press("#auth-token", "Enter")
    page.wait_for_selector("#jobs-body tr")
    jobs = client.jobs()
    assert page.locator("#jobs-body tr").count() == len(jobs)
    assert page.locator("#jobs-body .badge.status-succeeded").count() >= 1

    page.fill("#gen-h", "14")
    page.fill("#gen-w", "14")
    page.fill("#gen-seed", "5")
    page.click("#gen-btn")
    page.wait_for_selector("#preview-info:has-text('14×14')")
    page.select_option("#method", "irl-ib")
    page.fill("#p-demos", "3")
    page.fill("#p-steps", "40")
    page.fill("#p-seed", "7")
    page.click("#start-btn")
    page.wait_for_selector("#created:not([hidden])")
    url = page.locator("#created-url").input_value()
    assert "/answer/" in url and "#token=" in url
    created = client.jobs()[0]
    assert created["method"] == "irl-ib" and url.split("/answer/")[1].startswith(created["id"] + "#")
    assert created["params"]["demonstrations_per_word"] == 3
    assert created["params"]["max_steps"] == 40 and created["params"]["seed"] == 7
    page.wait_for_selector(f"#jobs-body tr[data-job-id='{created['id']}']")
    time.sleep(0.2)
    screenshot(page, "screenshot-jobs.png")

    # the job page remembers the link from this tab, and the token from the jobs page
    page.click(f"#jobs-body tr[data-job-id='{created['id']}'] a")
    page.wait_for_selector("#summary-card:not([hidden])")
    assert page.locator("#link-url").input_value() == url

    # the link opens the answer page on the job's free demonstration: click a start, fly, send
    page.goto(url)
    page.wait_for_selector("#question[data-kind='demonstrate']:not([hidden])")
    assert page.locator("#btn-no").is_hidden()
    world = GridMap(np.asarray(client.get_map(created["map_id"])["grid"]))
    task = load_task("task1")
    start, actions = next((c, a) for c in ((r, c) for r in range(world.height) for c in range(world.width))
                          if world.label(c) is None and (a := shortest_completion(world, task, c)))
    box = page.locator("#map").bounding_box()
    cell = box["width"] / world.width
    page.mouse.click(box["x"] + (start[1] + 0.5) * cell, box["y"] + (start[0] + 0.5) * cell)
    assert page.locator("#map").get_attribute("data-start") == f"{start[0]},{start[1]}"
    page.keyboard.press(KEYS[actions[0]])
    page.keyboard.press("r")  # restart: the start cell stays marked, Enter takes it again
    assert page.locator("#map").get_attribute("data-start") == ""
    page.keyboard.press("Enter")
    assert page.locator("#map").get_attribute("data-start") == f"{start[0]},{start[1]}"
    for a in actions:
        page.keyboard.press(KEYS[a])
    page.keyboard.press("y")
    page.wait_for_selector("#answer-status:has-text('Demonstration sent')")
    stored = client.demonstrations(created["id"])
    assert len(stored) == 1 and stored[0]["start"] == list(start) and stored[0]["actions"] == actions
    assert task.first_acceptance(stored[0]["word"]) is not None
    client.cancel(created["id"])


def test_job_page_asks_for_a_token_and_takes_the_jobs_own(client, page, world_map):
    """Without a token in the link the job page asks for one: a wrong token is refused in
    place, the job's own demonstrator token opens the page."""
    job = client.create_job(world_map["id"], params=PARAMS)
    try:
        page.goto(f"{client.http.base_url}/jobs/{job['id']}")
        page.wait_for_selector("#auth-card:not([hidden])")
        page.fill("#auth-token", "not-the-token")
        page.press("#auth-token", "Enter")
        page.wait_for_selector("#auth-error:not([hidden])")
        page.fill("#auth-token", job["demonstrator_token"])
        page.press("#auth-token", "Enter")
        page.wait_for_selector("#summary-card:not([hidden])")
        assert page.locator("#job-id").inner_text() == job["id"]
    finally:
        client.cancel(job["id"])
