"""The browser UI against a real server on loopback, driven by Debian's Chromium (Playwright).

The answer page: a negative membership query answered with a key, a positive one teleoperated
with key presses along a planned path (first cut short: the server's 422 reason is shown in
place), and the demonstration stored by the server; on a phone, a free demonstration given by
taps and swipes; a closed tab's question handed back and taken again; the double-tap guard;
answer buttons that stay put; what a question is worth. The job page: the hypothesis DFA (laid
out by Graphviz where installed, with the task in words), the questions and the success curve
arrive over Server-Sent Events while a scripted oracle drives the job; a failed job says why
and what next. The jobs page: token entry, a generated map previewed, a job started and its
demonstrator link shown. Every page runs with no console error, no failed request and no
Content-Security-Policy violation. Tests save screenshots under docs/.
"""

from __future__ import annotations

import dataclasses
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from service_helpers import wait_finished
from sqlalchemy import update

from client.api import AtigClient
from client.embedded import EmbeddedServer
from client.oracle import ScriptedOracle
from server.db.models import Query
from server.learning.demonstrator import shortest_completion
from server.learning.dfa import DFA, load_task
from server.learning.planner import plan
from server.learning.world import GridMap, check_demonstration
from testkit.paper import ACTIONS

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
ADMIN = "web-test-admin-token"
DOCS = Path(__file__).resolve().parents[1] / "docs"
# small and quick: a 12x12 map, short training
PARAMS = {
    "demonstrations_per_word": 2,
    "max_steps": 20,
    "min_steps": 5,
    "eval_every": 5,
    "rollouts": 50,
    "seed": 0,
}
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


#: requests a page ends itself: a long poll for the next question (aborted when the page hides
#: or closes), the event stream (closed with the page), the waiting page's look at the
#: questions other devices hold, and the job page's reads of a running job that each event
#: sets off (the job, its hypotheses, demonstrations and people), cut off when the page goes
OWN_ABORTS = re.compile(r"/queries/lease|/events|/queries\?status=open|"
                        r"/api/jobs/[0-9a-f]+(/hypotheses|/demonstrations|/demonstrators)?$")
CSP_WATCH = (
    "window.__csp = []; document.addEventListener('securitypolicyviolation', "
    "e => window.__csp.push(e.violatedDirective + ' ' + e.blockedURI));"
)


class Watch:
    """Everything that went wrong on a context's pages: script errors, console errors,
    failed requests, HTTP errors and policy violations; a test names the HTTP errors it
    provokes on purpose with :meth:`allow`."""

    def __init__(self, context) -> None:
        self.problems: list[str] = []
        self.allowed: list[re.Pattern] = []
        self.pages: list = []
        context.add_init_script(CSP_WATCH)
        context.on("page", self.watch)

    def allow(self, pattern: str) -> None:
        self.allowed.append(re.compile(pattern))

    def watch(self, p) -> None:
        self.pages.append(p)
        p.set_default_timeout(20_000)
        p.on("pageerror", lambda exc: self.problems.append(f"page error: {exc}"))
        p.on(
            "console",
            lambda m: (
                self.problems.append(f"console {m.type}: {m.text}")
                if m.type == "error" or "Content Security Policy" in m.text
                else None
            ),
        )
        p.on(
            "requestfailed",
            lambda r: (
                None
                if (OWN_ABORTS.search(r.url) and r.failure and "ABORTED" in r.failure)
                else self.problems.append(f"request failed: {r.method} {r.url} {r.failure}")
            ),
        )
        p.on(
            "response",
            lambda r: (
                self.problems.append(f"HTTP {r.status}: {r.request.method} {r.url}")
                if r.status >= 400
                else None
            ),
        )

    def check(self) -> None:
        for p in self.pages:
            if not p.is_closed():
                self.problems += [f"CSP violation: {v}" for v in p.evaluate("window.__csp || []")]
        bad = [m for m in self.problems if not any(a.search(m) for a in self.allowed)]
        assert not bad, f"problems on the page: {bad}"


def open_context(browser, **kw):
    context = browser.new_context(**({"viewport": {"width": 1280, "height": 800}} | kw))
    return context, Watch(context)


@pytest.fixture
def watched(browser):
    context, watch = open_context(browser)
    p = context.new_page()
    yield p, watch
    watch.check()
    context.close()


@pytest.fixture
def page(watched):
    return watched[0]


def screenshot(p, name: str, full_page: bool = True) -> None:
    DOCS.mkdir(exist_ok=True)
    path = DOCS / name
    p.screenshot(path=str(path), full_page=full_page)
    assert path.stat().st_size < 600_000, f"{name} is {path.stat().st_size} bytes"


def marks(p, selector: str) -> str:
    """What a person sees in ``selector``: its text and the content CSS adds before and after
    every element in it (a region chip's check mark is drawn by ``::after``)."""
    return p.evaluate(
        "sel => [...document.querySelectorAll(sel + ', ' + sel + ' *')].map(e => {"
        "const b = getComputedStyle(e, '::before').content, "
        "a = getComputedStyle(e, '::after').content; "
        "return [b, e.childElementCount ? '' : e.textContent, a].join(' '); }).join(' ')",
        selector,
    )


def next_question(p, after: str | None) -> tuple[str, tuple[int, ...]]:
    """Wait for a question other than ``after``; its id and word."""
    sel = "#question:not([hidden])" + (f":not([data-query-id='{after}'])" if after else "")
    q = p.wait_for_selector(sel)
    p.wait_for_selector("#answer-card:not(.arming)")  # input counts again (the double-tap guard)
    return q.get_attribute("data-query-id"), tuple(
        int(x) for x in (q.get_attribute("data-word") or "").split(",") if x
    )


def send_reviewed(page, words: list[tuple[int, ...]], regions: list[str], tap: bool = False) -> None:
    """A free or `alternative` demonstration is shown back before it goes: the regions each
    visited, in order and by name (``regions``: the map's "R<k> name"s); then sent."""
    page.wait_for_selector("#review:not([hidden])")
    assert page.locator("#answer-buttons").is_hidden()
    items = page.locator("#review-list > li").all()
    got = [tuple(int(x) for x in (li.get_attribute("data-word") or "").split(",") if x) for li in items]
    assert got == words
    shown = [" ".join(c.inner_text().split()) for c in page.locator("#review-list .chip").all()]
    assert shown == [regions[k] for w in words for k in w]
    page.wait_for_selector("#answer-card:not(.arming)")
    if tap:
        page.tap("#btn-send")
    else:
        page.keyboard.press("y")


def test_answer_page_negative_positive_and_a_rejected_path(client, watched, world_map):
    page, watch = watched
    watch.allow(r"HTTP 422|status of 422")  # the path cut short, refused on purpose
    task = load_task("task1")
    job = client.create_job(world_map["id"], params=PARAMS)
    kinds: list[str] = []
    oracle = ScriptedOracle(client, job["id"], task, seed=1, on_answer=lambda k, w, a: kinds.append(k))
    assert oracle.answer_one(wait=30) and kinds == ["demonstrate"]
    # the demonstration is evidence: its word is confirmed before anything rests on it; the
    # oracle goes on until a question the truth says no to is next, and leaves it to the page
    assert oracle.answer_one(wait=30) and kinds == ["demonstrate", "confirm"]
    while (lease := client.lease(job["id"], wait=30)) is not None and (
            lease.kind != "membership" or task.first_acceptance(lease.word) is not None):
        oracle.answer_lease(lease)
    assert lease is not None
    client.request("POST", f"/api/queries/{lease.id}/release")
    given = wait_until(lambda: (e := client.job(job["id"])["effort"])["answers"] == oracle.answered
                       and e, timeout=10)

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
    assert "2 demonstrations" in page.locator("#q-need").inner_text()
    # what fewer costs, how many more, and the effort so far
    fewer = page.locator("#q-fewer").inner_text()
    assert "One is enough to answer" in fewer and "with fewer than 2" in fewer and "fewer examples" in fewer
    assert page.locator("#record-card").is_visible() and page.locator("#pad").is_visible()
    assert page.inner_text("#rec-count") == "0 of 2 wanted: at least one needed"
    effort = client.job(job["id"])["effort"]
    assert effort["answers"] == given["answers"] + negatives
    demos = given["demonstrations"]
    assert page.inner_text("#effort") == (
        f"Your effort so far: {given['answers'] + negatives} answers, {demos} demonstration"
        f"{'s' if demos > 1 else ''}, {effort['actions']} moves "
        f"(key presses or taps) · about {effort['minutes_estimate']} min of a person's time."
    )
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
    assert page.inner_text("#rec-count") == "1 of 2 wanted: 1 more would help"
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
        {k: d[k] for k in ("start", "actions", "word")} for d in stored
    ]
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
    oracle = ScriptedOracle(
        AtigClient(client.http.base_url.__str__(), job["demonstrator_token"], demonstrator="scripted-test"),
        job["id"],
        task,
        seed=1,
        stop=stop,
    )
    # the free demonstration and its confirmation only: then L* asks and waits, and the page
    # says so while it waits
    assert oracle.answer_one(wait=30) and oracle.answer_one(wait=30)
    page.wait_for_selector('#st-phase:has-text("Waiting for answers: working out the task\'s rules")')
    page.wait_for_selector("#q-chart svg[data-answered='2']")
    chart = page.locator("#q-chart svg")
    assert int(chart.get_attribute("data-answered")) == 2 < int(chart.get_attribute("data-asked"))
    assert page.locator("#q-chart svg polyline.asked").count() == 1
    assert page.locator("#q-chart svg polyline.answered").count() == 1
    assert page.inner_text("#guess-text").startswith("No guess yet")
    assert page.inner_text("#verdict-title") == "Waiting for the demonstrator"
    assert "2 answers, 1 demonstration" in page.inner_text("#st-effort")
    runner = threading.Thread(target=oracle.run, kwargs={"poll": 1.0}, daemon=True)
    runner.start()
    try:
        # during task inference: the questions count up live, the phase says what the learner
        # does, and the first hypothesis shows (in words too) as soon as L* has one
        # (selectors, not wait_for_function: the pages' CSP forbids the eval it relies on)
        page.wait_for_selector("#q-chart svg[data-answered]:not([data-answered='0'])", timeout=45_000)
        page.wait_for_selector("#guess[data-iteration]", timeout=45_000)
        # a hypothesis while the job still runs (not once it is over); on a loaded machine
        # the first counterexample may already have moved it past iteration 0
        assert page.get_attribute("#guess", "data-iteration").isdigit()
        assert page.get_attribute("#summary-card", "data-status") in ("running", "waiting")
        assert page.inner_text("#guess-text").startswith(("To complete", "Nothing completes", "There are"))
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
    # what the finished job's DFA rests on, next to it
    page.wait_for_selector("#dfa-rests:has-text('rests on')")
    assert "no other way" in page.inner_text("#dfa-rests")
    points = sum(len(h["success_curve"]) for h in final["history"])
    page.wait_for_selector(f"#curve svg[data-points='{points}']", state="attached")
    assert page.locator("#curve svg polyline.series").count() == len(
        [h for h in final["history"] if h["success_curve"]]
    )
    # the page reloads the demonstrations 0.4 s after the job's last events: wait for the last one
    n_demos = len(client.demonstrations(job["id"]))
    page.wait_for_selector(f"#demo-select option:nth-child({n_demos})", state="attached")
    assert page.locator("#demo-select option").count() == n_demos
    assert page.locator("#events li").count() > 5
    # the questions over the job: every question put and answered, each hypothesis marked
    queries = client.queries(job["id"])
    # the chart counts the answer events as the stream brings them: the last ones may still be
    # on their way when the DFA and the curve are drawn
    page.wait_for_selector(f"#q-chart svg[data-answered='{final['questions_answered']}']",
                           state="attached")
    chart = page.locator("#q-chart svg")
    assert int(chart.get_attribute("data-answered")) == final["questions_answered"]
    assert int(chart.get_attribute("data-asked")) >= len(queries)
    assert chart.get_attribute("data-hypotheses") == str(len(hyps))
    assert page.inner_text("#qs-answered") == str(final["questions_answered"])
    put, done = int(chart.get_attribute("data-asked")), final["questions_answered"]
    note = f"{put} put, {done} answered" + (
        f", {put - done} withdrawn unanswered (no longer needed)" if put > done else ""
    )
    # the note learns that the job has ended from the job's refresh after its last events
    page.wait_for_selector(f"#qs-note:text-is('{note}')")
    assert page.inner_text("#qs-note") == note
    assert put - done == len([q for q in queries if q["status"] != "answered"])
    e = final["effort"]
    assert page.inner_text("#st-effort").startswith(
        f"{e['answers']} answers, {e['demonstrations']} demonstration"
    )
    assert f"about {e['minutes_estimate']} min" in page.inner_text("#st-effort")
    # succeeded: in green, in words, with what next
    assert page.locator("#verdict.tone-ok").count() == 1
    assert "completes the task in" in page.inner_text("#verdict-text")
    assert "ratio-ok" in page.locator("#st-ratio").get_attribute("class")
    # the DFA: laid out readably (by Graphviz where installed), the task in words beside it
    words = latest["description"]["text"]
    assert page.inner_text("#dfa-words-text").startswith(words)
    assert DFA.from_json(latest["dfa"]).equivalent(task)
    assert "either visit R0 (building), then R2 (barrel), then R1 (tree)" in words
    check_dfa_labels(page)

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

    # on a phone the drawing flows top to bottom and its labels stay readable (it scrolls)
    page.set_viewport_size({"width": 390, "height": 844})
    page.wait_for_selector("#dfa svg[data-direction='TB'], #dfa[data-direction='TB']", state="attached")
    check_dfa_labels(page)
    assert page.evaluate("document.documentElement.scrollWidth") <= 390


def check_dfa_labels(page, where: str = "#dfa") -> None:
    """Edge labels at 12 px or more on screen and, with Graphviz's layout, none overlapping."""
    box = page.locator(where)
    font = float(page.locator(f"{where} svg").get_attribute("data-font"))
    assert float(box.get_attribute("data-scale")) * font >= 11.99
    rects = page.evaluate(
        "where => [...document.querySelectorAll(where + ' svg g.edge text')].map(t => {"
        "const r = t.getBoundingClientRect(); "
        "return [r.left, r.top, r.right, r.bottom]; })",
        where,
    )
    assert rects and min(b - t for _, t, _, b in rects) >= 11
    if box.get_attribute("data-layout") == "dot":
        for i, a in enumerate(rects):
            for b in rects[i + 1 :]:
                assert a[2] <= b[0] + 1 or b[2] <= a[0] + 1 or a[3] <= b[1] + 1 or b[3] <= a[1] + 1, (a, b)


def test_a_failed_job_says_why_and_what_next(client, watched, world_map):
    """A job whose success ratio is not above kappa ends failed; every page says so in red,
    in words, with the reason and what to do next."""
    page, _ = watched
    job = client.create_job(world_map["id"], method="memoryless", params={**PARAMS, "kappa": 1.0})
    oracle = ScriptedOracle(client, job["id"], load_task("task1"), seed=1)
    assert oracle.run(poll=1.0) == "failed"
    final = client.job(job["id"])
    assert "not above kappa 1" in final["error"]

    page.goto(f"{client.http.base_url}/jobs/{job['id']}#token={ADMIN}")
    page.wait_for_selector("#verdict.tone-bad")
    assert page.inner_text("#verdict-title") == "Failed"
    assert "is not above kappa 1" in page.inner_text("#verdict-text")
    nxt = page.inner_text("#verdict-next")
    assert nxt.startswith("What next:") and "κ below 1" in nxt and "ATIG-DIRL" in nxt
    assert page.locator("#st-status .badge.status-failed").count() == 1
    assert "ratio-low" in page.locator("#st-ratio").get_attribute("class")

    page.goto(f"{client.http.base_url}/#token={ADMIN}")
    row = page.wait_for_selector(f"#jobs-body tr[data-job-id='{job['id']}']")
    assert row.query_selector(".badge.status-failed") is not None
    assert "not above kappa" in row.query_selector(".why-failed").inner_text()
    assert row.query_selector(".ratio.ratio-low") is not None
    assert "What next" in row.query_selector(".badge").get_attribute("title")

    page.goto(job["answer_url"])
    page.wait_for_selector("#waiting-card[data-status='failed']")
    assert "not above kappa" in page.inner_text("#waiting-text")
    assert page.inner_text("#waiting-next").startswith("What next:")
    assert page.locator("#answer-card").is_hidden()


def test_jobs_page_lists_jobs_and_starts_one(client, watched):
    page, watch = watched
    watch.allow(r"HTTP 401|status of 401")  # the wrong token, refused on purpose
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
    page.fill("#instructions", "Visit the regions in the order the task asks; never touch water.")
    assert page.input_value("#p-people") == "1"  # the service's default, from GET /api/params
    page.fill("#p-people", "2")
    page.click("#start-btn")
    page.wait_for_selector("#created:not([hidden])")
    url = page.locator("#created-url").input_value()
    assert "/answer/" in url and "#token=" in url
    created = client.jobs()[0]
    assert created["method"] == "irl-ib" and url.split("/answer/")[1].startswith(created["id"] + "#")
    assert created["params"]["demonstrations_per_word"] == 3
    assert created["params"]["max_steps"] == 40 and created["params"]["seed"] == 7
    assert created["params"]["min_demonstrators"] == 2
    assert client.job(created["id"])["instructions"] == (
        "Visit the regions in the order the task asks; never touch water.")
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
    page.wait_for_selector("#answer-card:not(.arming)")
    assert page.inner_text("#instructions-text") == (  # the creator's words, on the answer page
        "Visit the regions in the order the task asks; never touch water.")
    assert not page.locator("#btn-no").is_visible()  # its place is kept, so "send" stays put
    world = GridMap(np.asarray(client.get_map(created["map_id"])["grid"]))
    task = load_task("task1")
    start, actions = next(
        (c, a)
        for c in ((r, c) for r in range(world.height) for c in range(world.width))
        if world.label(c) is None and (a := shortest_completion(world, task, c))
    )
    box = page.locator("#map").bounding_box()
    cell = box["width"] / world.width
    # a wrong first region (the task fails on entering it): shown as entered, no check mark
    wrong_start, wrong_move, wrong = wrong_first_region(world, task)
    page.mouse.click(box["x"] + (wrong_start[1] + 0.5) * cell, box["y"] + (wrong_start[0] + 0.5) * cell)
    page.keyboard.press(KEYS[wrong_move])
    assert page.locator("#q-word .produced .chip.seen").count() == 1
    assert f"R{wrong}" in page.inner_text("#q-word .produced")
    assert page.locator("#q-word .chip.done, #q-word .chip.wrong").count() == 0
    assert "✓" not in marks(page, "#q-word") and "✗" not in marks(page, "#q-word")
    assert page.inner_text("#track") == "1 region entered. Send it once you have done the task."
    page.keyboard.press("r")
    page.mouse.click(box["x"] + (start[1] + 0.5) * cell, box["y"] + (start[0] + 0.5) * cell)
    assert page.locator("#map").get_attribute("data-start") == f"{start[0]},{start[1]}"
    page.keyboard.press(KEYS[actions[0]])
    page.keyboard.press("r")  # restart: the start cell stays marked, Enter takes it again
    assert page.locator("#map").get_attribute("data-start") == ""
    page.keyboard.press("Enter")
    assert page.locator("#map").get_attribute("data-start") == f"{start[0]},{start[1]}"
    for a in actions:
        page.keyboard.press(KEYS[a])
    # the regions entered, neutrally: no check marks (the page knows no task to check them by)
    assert page.locator("#q-word .produced .chip.seen").count() >= 1
    assert page.locator("#q-word .chip.done").count() == 0 and "✓" not in page.inner_text("#track")
    assert "✓" not in marks(page, "#q-word")
    page.keyboard.press("y")
    regions = client.get_map(created["map_id"])["regions"]
    send_reviewed(page, [tuple(replay_word(world, start, actions))], regions)
    page.wait_for_selector("#answer-status:has-text('Demonstration sent')")
    stored = client.demonstrations(created["id"])
    assert len(stored) == 1 and stored[0]["start"] == list(start) and stored[0]["actions"] == actions
    assert task.first_acceptance(stored[0]["word"]) is not None
    client.cancel(created["id"])


def wrong_first_region(world, task):
    """An unlabelled cell next to a region the task fails on entering first: the cell, the move
    into the region, and the region."""

    def dead(q: int) -> bool:
        return not set(dataclasses.replace(task, initial=q).reachable()) & task.accepting

    wrong = {k for k in range(task.n_symbols) if dead(task.step(task.initial, k))}
    for r in range(world.height):
        for c in range(world.width):
            if world.label((r, c)) is not None:
                continue
            for i, a in enumerate(ACTIONS):
                k = world.label(world.step((r, c), i))
                if k in wrong:
                    return (r, c), a, k
    raise AssertionError("no wrong first region on the map")


def test_job_page_asks_for_a_token_and_takes_the_jobs_own(client, watched, world_map):
    """Without a token in the link the job page asks for one: a wrong token is refused in
    place, the job's own demonstrator token opens the page."""
    page, watch = watched
    watch.allow(r"HTTP 401|status of 401")  # the wrong token, refused on purpose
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


# -- a person on a phone, a closed tab, a double tap, a failed job -------------------------------
PHONE = {"viewport": {"width": 390, "height": 844}, "is_mobile": True, "has_touch": True}


def cell_centre(page, world, cell):
    box = page.locator("#map").bounding_box()
    size = box["width"] / world.width
    return box["x"] + (cell[1] + 0.5) * size, box["y"] + (cell[0] + 0.5) * size, size


def swipe(cdp, x: float, y: float, dx: float, dy: float, steps: int = 6) -> None:
    """A finger on the screen (Chromium's touch input, as a phone sends it)."""
    cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": [{"x": x, "y": y}]})
    for i in range(1, steps + 1):
        cdp.send(
            "Input.dispatchTouchEvent",
            {"type": "touchMove", "touchPoints": [{"x": x + dx * i / steps, "y": y + dy * i / steps}]},
        )
    cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})


def free_start(world, task):
    """An unlabelled cell from which the task can be done, and a shortest way to do it."""
    return next(
        (c, a)
        for c in ((r, c) for r in range(world.height) for c in range(world.width))
        if world.label(c) is None and (a := shortest_completion(world, task, c))
    )


def test_phone_free_demonstration_by_touch(client, browser, world_map):
    """On a phone-sized touch screen: a tap picks the start, swipes and the on-screen arrows
    (thumb-sized) fly the agent, the regions entered show neutrally, the fixed bar sends it, and
    the next question is in view."""
    task = load_task("task1")
    job = client.create_job(world_map["id"], params=PARAMS)
    context, watch = open_context(browser, **PHONE)
    page = context.new_page()
    try:
        page.goto(job["answer_url"])
        page.wait_for_selector("#question[data-kind='demonstrate']:not([hidden])")
        page.wait_for_selector("#answer-card:not(.arming)")
        world = GridMap(np.asarray(world_map["grid"]))
        start, actions = free_start(world, task)
        assert page.locator("#pad").is_visible()
        assert page.inner_text("#effort") == "Your effort so far: nothing yet."
        for b in page.locator(".pad-btn").all():
            box = b.bounding_box()
            assert box["width"] >= 48 and box["height"] >= 48  # a thumb's size
        bar = page.locator("#btn-yes").bounding_box()
        assert bar["height"] >= 44 and bar["y"] + bar["height"] <= 844
        x, y, size = cell_centre(page, world, start)
        page.touchscreen.tap(x, y)
        assert page.locator("#map").get_attribute("data-start") == f"{start[0]},{start[1]}"
        cdp = context.new_cdp_session(page)
        dirs = {"up": (0, -1), "down": (0, 1), "left": (-1, 0), "right": (1, 0)}
        # as a person holds it: the map and the arrows under it in view, above the answer bar
        page.evaluate(
            "window.scrollBy(0, document.getElementById('pad').getBoundingClientRect().bottom"
            " - document.getElementById('answer-card').getBoundingClientRect().top + 8)"
        )
        assert page.locator("#map").bounding_box()["y"] >= 0
        for i, a in enumerate(actions):
            if i % 2 == 0:  # a swipe of a little more than one cell, anywhere on the map: one step
                x, y, size = cell_centre(page, world, (world.height // 2, world.width // 2))
                swipe(cdp, x, y, dirs[a][0] * size * 1.3, dirs[a][1] * size * 1.3)
            else:
                page.tap(f"[data-move='{a}']")
            assert page.locator("#map").get_attribute("data-steps") == str(i + 1), (i, a)
            if i == len(actions) // 2:
                screenshot(page, "screenshot-phone.png", full_page=False)
        # what the path produced, shown as it is: no check marks for a task the page doesn't know
        produced = replay_word(world, start, actions)
        assert page.locator("#q-word .produced .chip.seen").count() == len(produced)
        assert page.locator("#q-word .chip.done").count() == 0
        assert "✓" not in page.inner_text("#track") and "✓" not in marks(page, "#q-word")
        qid = page.locator("#question").get_attribute("data-query-id")
        page.tap("#btn-yes")
        send_reviewed(page, [tuple(produced)], world_map["regions"], tap=True)
        page.wait_for_selector("#answer-status:has-text('Demonstration sent')")
        stored = client.demonstrations(job["id"])
        assert [(d["start"], d["actions"]) for d in stored] == [(list(start), actions)]
        # the next question: visibly new and in view, the bar's buttons where they were
        next_question(page, qid)
        top = page.locator("#question").bounding_box()["y"]
        assert 0 <= top < 844 * 0.5, top
        assert page.locator("#btn-yes").bounding_box() == bar
        assert page.evaluate("document.documentElement.scrollWidth") <= 390
        watch.check()
    finally:
        context.close()
        client.cancel(job["id"])


def replay_word(world, start, actions) -> list[int]:
    return list(check_demonstration(world, tuple(start), list(actions), None).word)


def lease_of(client, job_id: str, query_id: str) -> tuple[str | None, str | None]:
    q = {q["id"]: q for q in client.queries(job_id)}[query_id]
    return q["lease_holder"], q["lease_expires_at"]


def wait_until(fn, timeout: float = 5.0, every: float = 0.02):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if v := fn():
            return v
        time.sleep(every)
    raise AssertionError("timed out")


def test_a_closed_tab_hands_its_question_back(client, browser, world_map):
    """A tab closed while holding a question releases its lease (a beacon as it closes); the
    same link reopened takes it back at once, as the same demonstrator. A hidden page hands its
    question back too, and takes it back, recording and all, when it shows again."""
    job = client.create_job(world_map["id"], params=PARAMS)
    context, watch = open_context(browser)
    try:
        first = context.new_page()
        first.goto(job["answer_url"])
        qid, _ = next_question(first, None)
        holder, _ = lease_of(client, job["id"], qid)
        assert holder and holder.startswith(f"job:{job['id']}/browser-")

        t0 = time.monotonic()
        first.close()
        wait_until(lambda: lease_of(client, job["id"], qid)[0] is None)
        released = time.monotonic() - t0
        again = context.new_page()
        again.goto(job["answer_url"])
        again.wait_for_selector(f"#question[data-query-id='{qid}']:not([hidden])")
        retaken = time.monotonic() - t0
        assert released < 2.0 and retaken < 2.0, (released, retaken)
        assert lease_of(client, job["id"], qid)[0] == holder  # the same demonstrator's name
        print(f"lease released {released:.2f} s after the tab closed, re-taken after {retaken:.2f} s")

        # hidden: handed back; shown again: taken back, the recording kept
        again.wait_for_selector("#answer-card:not(.arming)")
        again.keyboard.press("Enter")
        again.keyboard.press("ArrowLeft")
        assert again.locator("#map").get_attribute("data-steps") == "1"
        set_visibility(again, "hidden")
        wait_until(lambda: lease_of(client, job["id"], qid)[0] is None)
        set_visibility(again, "visible")
        wait_until(lambda: lease_of(client, job["id"], qid)[0] == holder)
        again.wait_for_selector("#log li:has-text('the question is yours again')")
        assert again.locator("#question").get_attribute("data-query-id") == qid
        assert again.locator("#map").get_attribute("data-steps") == "1"
        watch.check()
    finally:
        context.close()
        client.cancel(job["id"])


def set_visibility(page, state: str) -> None:
    """What the browser does when a tab goes to the background (or a phone locks) and back."""
    page.evaluate(
        "s => { Object.defineProperty(document, 'visibilityState', {value: s, configurable: true});"
        " Object.defineProperty(document, 'hidden', {value: s === 'hidden', configurable: true});"
        " document.dispatchEvent(new Event('visibilitychange')); }",
        state,
    )


def test_a_visible_page_renews_its_lease(browser, tmp_path, monkeypatch):
    """With a short lease (6 s) the open page renews it: still held, and later, long after it
    would have run out."""
    monkeypatch.setenv("ATIG_LEASE_TTL_SECONDS", "6")
    with EmbeddedServer(tmp_path / "short", ADMIN) as srv:
        admin = AtigClient(srv.url, ADMIN)
        m = admin.generate_map(10, 10, seed=2)
        job = admin.create_job(m["id"])
        context, watch = open_context(browser)
        try:
            p = context.new_page()
            p.goto(job["answer_url"])
            qid, _ = next_question(p, None)
            holder, first_expiry = lease_of(admin, job["id"], qid)
            time.sleep(8.5)  # past the first lease's end; renewed at about 5 s
            now_holder, expiry = lease_of(admin, job["id"], qid)
            assert now_holder == holder and expiry > first_expiry
            assert p.locator("#question").get_attribute("data-query-id") == qid
            watch.check()
        finally:
            context.close()
            admin.cancel(job["id"])
            admin.close()


def truthful_key(task, word) -> str:
    return "y" if task.first_acceptance(word) is not None else "n"


def test_what_a_question_is_worth_double_taps_and_buttons_that_stay(client, server, watched, world_map):
    """A free demonstration the learner wants from a given cell: that cell ringed on the map
    and taken by Enter, and why it is wanted. Then plain membership questions: no demonstration
    needed (the recording panel stays shut until asked for), why each is asked, the effort so
    far; the answer buttons in one place for every question, whatever the word's length; and a
    second tap (or key) just after a new question appears does not answer it."""
    page, _ = watched
    task = load_task("task1")
    job = client.create_job(world_map["id"], params={**PARAMS, "demonstrations_per_word": 0})
    first = wait_until(
        lambda: [q for q in client.queries(job["id"]) if q["kind"] == "demonstrate"], timeout=20
    )[0]
    world = GridMap(np.asarray(world_map["grid"]))
    start, actions = free_start(world, task)
    # the cell a later request suggests where the policy fails (set on the first one here,
    # which has none, to keep the test short: the page reads it from the lease all the same)
    with server.app.state.db.session() as s:
        s.execute(
            update(Query)
            .where(Query.id == first["id"])
            .values(
                start=list(start),
                reason=f"the policy fails from row {start[0]}, column {start[1]}: start there if you can",
            )
        )
    page.goto(job["answer_url"])
    next_question(page, None)
    canvas = page.locator("#map")
    assert canvas.get_attribute("data-suggested") == f"{start[0]},{start[1]}"
    assert canvas.get_attribute("data-cursor") == f"{start[0]},{start[1]}"
    assert f"best from row {start[0]}, column {start[1]} (marked on the map)" in page.inner_text("#q-need")
    assert page.inner_text("#q-reason").startswith("Why there: the policy fails from row")
    assert "example of the task done" in page.inner_text("#q-purpose")
    assert "suggested cell" in page.inner_text("#btn-start")
    assert page.locator("#record-card").is_visible() and page.locator("#pad").is_visible()
    assert page.locator("#btn-record").is_hidden()  # a demonstration is the answer: no toggle
    yes_box = page.locator("#btn-yes").bounding_box()
    page.keyboard.press("Enter")
    assert canvas.get_attribute("data-start") == f"{start[0]},{start[1]}"
    for a in actions:
        page.keyboard.press(KEYS[a])
    page.keyboard.press("y")
    send_reviewed(page, [tuple(replay_word(world, start, actions))], world_map["regions"])
    page.wait_for_selector("#answer-status:has-text('Demonstration sent')")
    # the demonstration's word, confirmed before anything rests on it (and why, in words)
    confirm, _ = next_question(page, first["id"])
    assert "a demonstration went this way" in page.inner_text("#q-reason")
    page.keyboard.press("y")

    qid, word = next_question(page, confirm)
    no_box = page.locator("#btn-no").bounding_box()
    assert page.locator("#btn-yes").bounding_box() == yes_box
    assert page.locator("#record-card").is_hidden() and page.locator("#pad").is_hidden()
    # keyboard: the new question's heading has the focus; Tab goes on to the map, then the answer
    assert page.evaluate("document.activeElement.id") == "q-title"
    order = []
    for _ in range(4):
        page.keyboard.press("Tab")
        order.append(page.evaluate("document.activeElement.id"))
    assert order == ["btn-record", "map", "btn-yes", "btn-no"], order
    page.locator("#q-title").focus()
    assert page.inner_text("#q-need") == "No demonstration needed: a yes or a no is the whole answer."
    assert "working out the task's rules" in page.inner_text("#q-purpose")
    page.wait_for_selector("#effort:has-text('1 demonstration')")
    effort = client.job(job["id"])["effort"]
    assert f"{effort['actions']} moves" in page.inner_text("#effort")

    # the recording panel on request, and shut again; the buttons don't move meanwhile
    page.click("#btn-record")
    assert page.locator("#record-card").is_visible() and page.locator("#pad").is_visible()
    assert page.get_attribute("#btn-record", "aria-expanded") == "true"
    assert page.locator("#btn-yes").bounding_box() == yes_box
    page.click("#btn-record")
    assert page.locator("#record-card").is_hidden()

    lengths = {len(word)}
    guarded = 0
    for n in range(12):
        key = truthful_key(task, word)
        if n in (2, 5):
            # a double tap: the first answers, the second lands on the question that follows
            page.click("#btn-yes" if key == "y" else "#btn-no")
            nxt, nword = next_question_now(page, qid)
            # visibly new: its highlight started just now, the buttons dimmed while input is off
            fresh = page.evaluate(
                "[...document.getElementById('question').getAnimations()]"
                ".filter(a => a.animationName === 'fresh').map(a => a.currentTime)"
            )
            assert len(fresh) == 1 and fresh[0] < 400, fresh
            assert page.locator("#answer-card.arming").count() == 1
            if n == 2:
                page.locator("#btn-no").dispatch_event("click")
            else:
                page.keyboard.press("n")
            page.wait_for_selector("#answer-status:has-text('it was ignored')")
            assert page.locator("#question.fresh").count() == 1
            assert {q["id"]: q for q in client.queries(job["id"])}[nxt]["status"] == "open"
            assert page.locator("#question").get_attribute("data-query-id") == nxt
            guarded += 1
            page.wait_for_selector("#answer-card:not(.arming)")
            qid, word = nxt, nword
        else:
            page.keyboard.press(key)
            qid, word = next_question(page, qid)
        lengths.add(len(word))
        assert page.locator("#btn-yes").bounding_box() == yes_box, word
        assert page.locator("#btn-no").bounding_box() == no_box, word
    assert guarded == 2 and len(lengths) >= 2, lengths
    client.cancel(job["id"])


def next_question_now(page, after: str) -> tuple[str, tuple[int, ...]]:
    """The next question as soon as it shows (the double-tap guard still on)."""
    q = page.wait_for_selector(f"#question:not([hidden]):not([data-query-id='{after}'])")
    return q.get_attribute("data-query-id"), tuple(
        int(x) for x in (q.get_attribute("data-word") or "").split(",") if x
    )


def test_another_way_shows_the_hypothesis_refuses_a_way_it_has_and_takes_none(client, watched, world_map):
    """The `alternative` query: the hypothesis in words and drawn; a way it already accepts is
    refused in place (422); "There is no other way" (N) ends the job."""
    page, watch = watched
    watch.allow(r"HTTP 422|status of 422")  # the way the hypothesis has, refused on purpose
    task = load_task("task3")  # one way only: "none" is the truth
    job = client.create_job(world_map["id"], params=PARAMS)
    script = AtigClient(client.http.base_url.__str__(), job["demonstrator_token"], demonstrator="script")
    oracle = ScriptedOracle(script, job["id"], task, seed=1)
    deadline = time.monotonic() + 240
    alternative = None
    while time.monotonic() < deadline and alternative is None:
        lease = script.lease(job["id"], wait=2.0)
        if lease is None:
            continue
        if lease.kind == "alternative":
            alternative = lease
            r = script.http.post(f"/api/queries/{lease.id}/release")
            assert r.status_code == 204, r.text
        else:
            oracle.answer_lease(lease)
    assert alternative is not None, "the job never asked for another way"

    # on a phone, the learner's guess (what the question is about) shows without scrolling
    phone_context, _ = open_context(page.context.browser, **PHONE)
    phone = phone_context.new_page()
    phone.goto(job["answer_url"])
    phone.wait_for_selector("#q-hyp-words:has-text('The learner thinks')")
    guess = phone.locator("#q-hyp-words").bounding_box()
    assert guess is not None and guess["y"] + guess["height"] <= PHONE["viewport"]["height"], guess
    phone_context.close()  # (the closed tab hands the question back)

    page.goto(job["answer_url"])
    page.wait_for_selector("#question[data-kind='alternative']")
    page.wait_for_selector("#answer-card:not(.arming)")
    assert page.locator("#q-kind").inner_text() == "another way?"
    page.wait_for_selector("#q-hyp-words:has-text('The learner thinks')")
    page.wait_for_selector("#q-hyp-graph svg")
    check_dfa_labels(page, "#q-hyp-graph")  # readable: a big drawing scrolls, and says so
    wide = page.evaluate("(b => b.scrollWidth > b.clientWidth + 2)(document.getElementById('q-hyp-graph'))")
    assert page.locator("#q-hyp-scroll").is_visible() == wide
    assert "There is no other way" in page.locator("#btn-no").inner_text()
    assert "Send this other way" in page.locator("#btn-yes").inner_text()
    assert page.locator("#record-card").is_visible() and page.locator("#pad").is_visible()
    # the learner's understanding in view, in words and drawn, above the answer bar
    page.evaluate("document.getElementById('q-kind').scrollIntoView({block: 'start'})")
    screenshot(page, "screenshot-alternative.png", full_page=False)

    # the way the free demonstration showed: the hypothesis has it, so it is refused
    free = client.demonstrations(job["id"])[0]
    page.keyboard.press("Enter")
    start = tuple(int(x) for x in page.locator("#map").get_attribute("data-start").split(","))
    found = plan(GridMap(np.asarray(world_map["grid"])), tuple(free["word"]), start=start)
    assert found is not None
    for a in found[1]:
        page.keyboard.press(KEYS[a])
    page.keyboard.press("y")
    send_reviewed(page, [tuple(free["word"])], world_map["regions"])
    err = page.wait_for_selector("#answer-error:not([hidden])")
    assert "the learner already knows that way" in err.inner_text()
    assert "accepted=" not in err.inner_text() and not re.search(r"\[\d", err.inner_text())
    # no other way: the job ends, resting on that answer, logged in the button's words
    page.keyboard.press("n")
    page.wait_for_selector("#log li:has-text('Answered “There is no other way”')")
    assert "does not complete the task" not in page.inner_text("#log")
    final = wait_finished(client, job["id"], timeout=120)
    assert final["status"] == "succeeded", final
    assert "no other way" in final["confirmed_by"]
