"""Hardening: what a careless or hostile client can do to a real `atig serve` on loopback
(a child process with its own SQLite file, so its memory and CPU can be read from /proc).

One test per defect of the "Hardening" issue, each written to fail on the code before the
fix, and a bounded abuse run: oversized, mis-framed and deeply nested bodies, 10,000-action
and 10,000-symbol demonstrations and 100 event streams, while the server's peak memory and
``/api/health`` latency are watched and nothing stored may change.
"""

from __future__ import annotations

import contextlib
import json
import re
import select
import socket
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from service_helpers import (
    BOTH_BACKENDS,
    HealthWatch,
    ServeProcess,
    in_and_out,
    raw_request,
    read_response,
    status_of,
)
from sqlalchemy import create_engine, text

from server.learning.planner import plan
from server.learning.world import GridMap
from server.vocabulary import FINISHED
from testkit.paper import ACTIONS

#: each test runs `atig serve` processes (one shared by the quick ones) or trains
pytestmark = pytest.mark.slow

WEB = Path(__file__).resolve().parents[1] / "web"
TABLES = ("maps", "jobs", "queries", "answers", "demonstrations", "hypotheses", "models")
#: lets a test feed one very long free demonstration (the defaults refuse it)
LONG_WORDS = {"ATIG_MAX_WORD_LENGTH": "5000", "ATIG_MAX_ACTIONS_PER_CELL": "100"}


# -- fixtures and helpers ------------------------------------------------------------------
@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One default server for the tests that only read or are refused."""
    srv = ServeProcess(tmp_path_factory.mktemp("shared") / "atig.db", "hardening-admin").start()
    yield srv
    srv.stop()


@pytest.fixture
def serve(new_database, admin_token):
    """Start servers with given settings (environment variables), each on a fresh database on
    the test's backend (SQLite unless it runs on both); stopped at the end."""
    started: list[ServeProcess] = []

    def make(env: dict[str, str] | None = None) -> ServeProcess:
        srv = ServeProcess(new_database(), admin_token, env).start()
        started.append(srv)
        assert srv.schema_version() is not None  # it migrated the database it was given
        return srv

    yield make
    for srv in started:
        srv.stop()


def counts(srv: ServeProcess) -> dict[str, int]:
    eng = create_engine(srv.db_url)
    try:
        with eng.connect() as c:
            return {t: c.execute(text(f"SELECT COUNT(*) FROM {t}")).scalar() for t in TABLES}
    finally:
        eng.dispose()


def free_query(srv: ServeProcess, size: int = 16, seed: int = 0):
    """A new job on a generated map and its leased free-demonstration query."""
    admin = srv.client()
    m = admin.generate_map(size, size, seed)
    job = admin.create_job(m["id"])
    demo = srv.client(job["demonstrator_token"])
    lease = demo.lease(job["id"], wait=30)
    assert lease is not None and lease.kind == "demonstrate", lease
    return admin, demo, job, lease, GridMap(np.asarray(m["grid"]))


def answer(demo, query_id: str, **body) -> httpx.Response:
    return demo.http.post(f"/api/queries/{query_id}/answer", json=body)


def one_demo(start, actions) -> list[dict]:
    return [{"start": list(start), "actions": list(actions)}]


def unlabelled_pair(world: GridMap) -> tuple[tuple[int, int], str, str]:
    """An unlabelled cell with an unlabelled neighbour: (cell, move there, move back)."""
    back = {"up": "down", "down": "up", "left": "right", "right": "left"}
    for r in range(world.height):
        for c in range(world.width):
            if world.label((r, c)) is not None:
                continue
            for a in ACTIONS:
                n = world.step((r, c), ACTIONS.index(a))
                if n != (r, c) and world.label(n) is None:
                    return (r, c), a, back[a]
    raise ValueError("no two neighbouring unlabelled cells")


def wait_for(cond, timeout: float, step: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(step)
    return cond()


def answer_membership_no_until(srv: ServeProcess, demo, job_id: str, done, timeout: float) -> None:
    """Answer every membership query "no" until ``done()`` or ``timeout`` seconds (and confirm
    the free demonstration's word: a demonstration is confirmed before anything rests on it)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not done():
        lease = demo.lease(job_id, wait=0.5)
        if lease is not None and lease.kind != "demonstrate":
            shown = lease.kind == "confirm" and "demonstration" in (lease.reason or "")
            answer(demo, lease.id, accepted=shown)


def chunked(data: bytes, size: int = 65536) -> list[bytes]:
    return [b"%x\r\n" % len(data[i:i + size]) + data[i:i + size] + b"\r\n"
            for i in range(0, len(data), size)]


def send_until_answered(port: int, head: bytes, pieces, read_for: float = 10.0) -> bytes:
    """Send ``head`` then the body pieces, stopping as soon as the server answers."""
    with socket.create_connection(("127.0.0.1", port), timeout=read_for) as s:
        s.sendall(head)
        deadline = time.monotonic() + read_for
        for piece in pieces:
            if time.monotonic() > deadline or select.select([s], [], [], 0)[0]:
                break
            try:
                s.sendall(piece)
            except OSError:
                break
        return read_response(s, read_for)


def post_head(path: str, token: str | None, *extra: str) -> bytes:
    lines = [f"POST {path} HTTP/1.1", "Host: 127.0.0.1", "Content-Type: application/json"]
    if token:
        lines.append(f"Authorization: Bearer {token}")
    return ("\r\n".join([*lines, *extra]) + "\r\n\r\n").encode()


# -- 1. the body cap ------------------------------------------------------------------------
def test_body_cap_counts_arriving_bytes_refuses_mixed_framing_and_checks_the_token_first(shared):
    token = shared.token
    body = json.dumps({"generate": {"height": 8, "width": 8, "seed": 3}}).encode()
    before = counts(shared)
    # Content-Length and Transfer-Encoding together: 400, whatever the body
    r = raw_request(shared.port, post_head("/api/maps", token, "Content-Length: 5",
                                           "Transfer-Encoding: chunked"),
                    b"".join(chunked(body)) + b"0\r\n\r\n")
    assert status_of(r) == 400 and b"Transfer-Encoding" in r, r[:300]
    # a chunked body (no length given) is counted as it arrives: 413 past the 1 MiB cap
    r = send_until_answered(shared.port, post_head("/api/maps", token, "Transfer-Encoding: chunked"),
                            chunked(b'{"grid": [' + b" " * (3 << 20)))
    assert status_of(r) == 413 and b"application/json" in r and b"limit" in r, r[:300]
    # a declared length over the cap: 413 before anything is read
    r = raw_request(shared.port, post_head("/api/maps", token, f"Content-Length: {100 << 20}"))
    assert status_of(r) == 413, r[:300]
    # no token: 401 at once, without waiting for (or reading) the body
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", shared.port), timeout=5) as s:
        s.sendall(post_head("/api/maps", None, "Transfer-Encoding: chunked") + chunked(b"[1,")[0])
        r = read_response(s, 5.0)
    assert status_of(r) == 401 and time.monotonic() - t0 < 3, r[:300]
    with socket.create_connection(("127.0.0.1", shared.port), timeout=5) as s:
        s.sendall(post_head("/api/maps", "not-a-token", f"Content-Length: {1 << 20}"))
        r = read_response(s, 5.0)
    assert status_of(r) == 401, r[:300]
    assert counts(shared) == before


# -- 2. bounded demonstrations and step budgets --------------------------------------------
def test_free_demonstrations_are_bounded_in_subgoals_and_actions(shared):
    admin, demo, job, lease, world = free_query(shared, seed=1)
    before = counts(shared)
    start, actions = in_and_out(world, 50)  # 50 subgoal events in 98 actions
    r = answer(demo, lease.id, accepted=True, demonstrations=one_demo(start, actions))
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["reason"] == "too many subgoals" and "32" in d["message"], d
    cell, there, back = unlabelled_pair(world)
    r = answer(demo, lease.id, accepted=True,
               demonstrations=one_demo(cell, [there, back] * 5000))  # 10,000 actions
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d["reason"] == "too many actions" and "1024" in d["message"], d
    assert counts(shared) == before
    assert admin.job(job["id"])["status"] == "waiting"


@pytest.mark.parametrize("budget", ["time", "memory"])
def test_a_step_past_its_budget_fails_the_job_cleanly_and_the_server_keeps_serving(serve, budget):
    env = {**LONG_WORDS, **({"ATIG_STEP_TIME_BUDGET_S": "2"} if budget == "time" else
                            {"ATIG_STEP_MEMORY_BUDGET_MB": "4"})}
    srv = serve(env)
    admin, demo, job, lease, world = free_query(srv)
    start, actions = in_and_out(world, 2500)  # L* on this word takes ~30 s a step
    r = answer(demo, lease.id, accepted=True, demonstrations=one_demo(start, actions))
    assert r.status_code == 200, r.text

    def failed():
        j = admin.job(job["id"])
        return j if j["status"] in FINISHED else None

    answer_membership_no_until(srv, demo, job["id"], failed, timeout=60)
    j = failed()
    assert j is not None and j["status"] == "failed", j
    assert f"{budget} budget" in j["error"] and "ATIG_STEP_" in j["error"], j["error"]
    assert httpx.get(f"{srv.url}/api/health", timeout=2).status_code == 200
    # after a restart the failed job stays failed: nothing resumes it
    srv.restart()
    time.sleep(1.5)
    assert admin.job(job["id"])["status"] == "failed"
    assert srv.cpu_seconds() < 30


# -- 3. the empty word ----------------------------------------------------------------------
def test_empty_words_are_refused_or_confirmed_and_an_empty_task_does_not_crash(serve):
    srv = serve()
    admin, demo, job, lease, world = free_query(srv, seed=2)
    cell, there, back = unlabelled_pair(world)
    for actions in ([], [there, back, there]):  # no move; moves that visit no region
        r = answer(demo, lease.id, accepted=True, demonstrations=one_demo(cell, actions))
        assert r.status_code == 422, r.text
        assert r.json()["detail"]["reason"] == "no subgoal", r.text
        assert r.json()["code"] == "demonstration_refused", r.text
    good = plan(world, (0, 2, 1))
    assert good is not None
    r = answer(demo, lease.id, accepted=True, demonstrations=one_demo(*good))
    assert r.status_code == 200, r.text
    # a demonstrator who says the empty word completes the task (and so every word does)
    asked_empty = False
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        j = admin.job(job["id"])
        if j["status"] in FINISHED:
            break
        q = demo.lease(job["id"], wait=1)
        if q is None:
            continue
        if q.kind == "demonstrate":
            body = {"accepted": True, "demonstrations": one_demo(*good)}
        elif q.kind == "alternative":  # "another way?": with every word complete, none
            body = {"accepted": False}
        else:
            word = tuple(q.word or ())
            path = (cell, []) if not word else plan(world, word)
            demos = one_demo(*path) if q.demonstrations_wanted and path else []
            body = {"accepted": True, "demonstrations": demos}
            if not word:
                asked_empty = True
                r = answer(demo, q.id, **body)
                assert r.status_code == 422, r.text
                assert r.json()["detail"]["reason"] == "confirmation needed", r.text
                assert r.json()["code"] == "confirmation_needed", r.text
                body["confirmed"] = True
        r = answer(demo, q.id, **body)
        assert r.status_code in (200, 409), r.text
    assert asked_empty, "the job never asked the empty word"
    assert j["status"] == "succeeded", j
    assert j["error"] is None


def test_training_on_an_already_complete_task_does_not_crash():
    """The learning core alone: a hypothesis that accepts the empty word makes every product
    state terminal, so demonstrations have no state-action pairs; training ends at once with
    a measured success ratio and a (uniform) policy instead of a RuntimeError."""
    from server.learning.dfa import DFA
    from server.learning.mapgen import generate_map
    from server.learning.product import dfa_memory
    from server.learning.training import Demonstration, Trainer, TrainingParams

    world = generate_map(8, 8, 1)
    everything = DFA.from_json({"states": ["q0"], "initial": "q0", "accepting": ["q0"],
                                "transitions": {"q0": {str(a): "q0" for a in range(4)}}})
    cell, there, back = unlabelled_pair(world)
    trainer = Trainer(world, dfa_memory(everything),
                      [Demonstration.of(cell, []), Demonstration.of(cell, [there, back])],
                      TrainingParams(max_steps=5, min_steps=1, rollouts=20), judge=lambda w: True)
    st = trainer.run()
    assert st.done and st.curve and st.success_ratio == 1.0
    policy = trainer.policy()
    assert policy.shape[1] == 4 and bool(((policy - 0.25).abs() < 1e-9).all())


# -- 4. cancel ------------------------------------------------------------------------------
@BOTH_BACKENDS
def test_a_cancel_sticks_through_the_runner_and_a_restart(serve):
    srv = serve()
    admin = srv.client()
    m = admin.generate_map(16, 16, 0)
    jobs = []
    for _ in range(20):
        j = admin.create_job(m["id"])
        assert admin.cancel(j["id"])["status"] == "cancelled"
        jobs.append(j)

    def check() -> None:
        for j in jobs:
            assert admin.job(j["id"])["status"] == "cancelled", admin.job(j["id"])
            assert srv.client(j["demonstrator_token"]).lease(j["id"]) is None

    time.sleep(1.5)  # the runner has picked every one of them up by now
    check()
    srv.restart()
    time.sleep(1.5)
    check()


def test_a_cancel_interrupts_a_long_learning_step_within_a_second(serve):
    srv = serve(LONG_WORDS)
    admin, demo, job, lease, world = free_query(srv)
    start, actions = in_and_out(world, 2500)
    assert answer(demo, lease.id, accepted=True,
                  demonstrations=one_demo(start, actions)).status_code == 200

    def busy() -> bool:  # a long step runs: the server burns CPU
        c0 = srv.cpu_seconds()
        time.sleep(0.5)
        return srv.cpu_seconds() - c0 > 0.3

    answer_membership_no_until(srv, demo, job["id"], busy, timeout=30)
    assert busy(), "no long step started"
    assert admin.cancel(job["id"])["status"] == "cancelled"
    time.sleep(1.0)
    c0 = srv.cpu_seconds()
    time.sleep(1.0)
    assert srv.cpu_seconds() - c0 < 0.25, "the step went on after the cancel"
    assert admin.job(job["id"])["status"] == "cancelled"


# -- 5. 422 amplification ---------------------------------------------------------------------
def test_a_large_invalid_body_gets_a_short_quick_422(shared):
    url = f"{shared.url}/api/queries/nope/answer"
    auth = {"Authorization": f"Bearer {shared.token}", "Content-Type": "application/json"}
    # 99,000 bad items of a list; 60,000 unknown fields: a few errors, not one per item
    for body in ({"accepted": True, "demonstrations": [{"start": [0, 0], "actions": [{}] * 99_000}]},
                 {"accepted": True, **{f"k{i}": 0 for i in range(60_000)}}):
        raw = json.dumps(body).encode()
        assert len(raw) < 1 << 20
        t0 = time.monotonic()
        r = httpx.post(url, content=raw, timeout=30, headers=auth)
        elapsed = time.monotonic() - t0
        assert r.status_code == 422, r.text[:300]
        assert len(r.content) < 5_000 and len(r.json()["detail"]) <= 20, len(r.content)
        assert elapsed < 1.0, elapsed
    # more errors than 20 (every job parameter wrong): the first 20, and how many there were
    params = httpx.get(f"{shared.url}/openapi.json").json()["components"]["schemas"]["JobParams"]
    body = {"map_id": "m", "params": {k: "wrong" for k in params["properties"]}}
    r = httpx.post(f"{shared.url}/api/jobs", json=body, headers=auth, timeout=30)
    assert r.status_code == 422
    d = r.json()
    assert len(d["detail"]) == 20 and d["error_count"] > 20, d


# -- 6. the small ones ------------------------------------------------------------------------
def test_integers_past_64_bits_get_4xx_not_500(shared):
    admin = shared.client()
    m = admin.generate_map(8, 8, 4)
    job = admin.create_job(m["id"])
    huge = 2**64
    h = admin.http
    r = h.get(f"/api/jobs/{job['id']}/hypotheses/{huge}.svg")
    assert r.status_code == 422, r.text
    r = h.get(f"/api/jobs/{job['id']}/events", params={"after": huge})
    assert r.status_code == 422, r.text
    r = h.get(f"/api/jobs/{job['id']}/events", headers={"Last-Event-ID": str(huge)})
    assert r.status_code == 400 and "Last-Event-ID" in r.json()["detail"], r.text
    assert admin.cancel(job["id"])["status"] == "cancelled"


def test_ids_in_bodies_are_ids_a_nul_byte_included(shared):
    """An id in a body is checked like one in a path: PostgreSQL refuses a NUL byte in text
    with an error, so it must never reach a query."""
    admin = shared.client()
    m = admin.generate_map(8, 8, 4)
    job = admin.create_job(m["id"])
    h = admin.http
    for body in ({"map_id": "a\x00b"}, {"map_id": m["id"], "demonstrations_from": "a\x00b"},
                 {"map_id": "no such map!"}):
        r = h.post("/api/jobs", json=body)
        assert r.status_code == 422, (body, r.text)
    r = h.post(f"/api/jobs/{job['id']}/evaluations", json={"maps": ["a\x00b"]})
    assert r.status_code == 422 and "maps" in r.text, r.text
    assert admin.cancel(job["id"])["status"] == "cancelled"


def test_every_405_names_the_allowed_methods(shared):
    h = shared.client().http
    for method, path, must in (("PUT", "/api/jobs/abc", {"GET", "DELETE"}),
                               ("PUT", "/api/jobs", {"GET", "POST"}),
                               ("POST", "/static/style.css", {"GET", "HEAD"}),
                               ("DELETE", "/answer/abc", {"GET"}),
                               ("PUT", "/api/health", {"GET"})):
        r = h.request(method, path)
        assert r.status_code == 405, (method, path, r.status_code)
        allowed = {m.strip() for m in r.headers.get("allow", "").split(",") if m.strip()}
        assert must <= allowed and method not in allowed, (method, path, r.headers.get("allow"))


def test_answer_url_comes_from_settings_never_from_the_host_header(shared, serve):
    admin = shared.client()
    m = admin.generate_map(8, 8, 5)
    r = admin.http.post("/api/jobs", json={"map_id": m["id"]},
                        headers={"Host": "evil.example.com"})
    assert r.status_code == 201, r.text
    url = r.json()["answer_url"]
    assert "evil" not in url and url.startswith(f"http://127.0.0.1:{shared.port}/answer/"), url
    admin.cancel(r.json()["id"])
    srv = serve({"ATIG_PUBLIC_BASE_URL": "https://atig.example.org/"})
    admin = srv.client()
    m = admin.generate_map(8, 8, 5)
    r = admin.http.post("/api/jobs", json={"map_id": m["id"]},
                        headers={"Host": "evil.example.com"})
    assert r.json()["answer_url"].startswith("https://atig.example.org/answer/"), r.json()


def test_job_error_shows_a_summary_not_the_exception(serve):
    srv = serve()
    _admin, demo, job, _lease, _world = free_query(srv, seed=6)
    # a broken stored state (as a bug could leave it): the job fails when it is restored
    eng = create_engine(srv.db_url)
    with eng.begin() as c:
        c.execute(text("UPDATE jobs SET ledger = :l WHERE id = :i"),
                  {"l": json.dumps({"iterations": [{"bogus": "traceback material"}]}),
                   "i": job["id"]})
    eng.dispose()
    srv.restart()
    j = wait_for(lambda: (lambda j: j if j["status"] == "failed" else None)(demo.job(job["id"])),
                 timeout=20)
    assert j and j["status"] == "failed", demo.job(job["id"])
    assert "KeyError" not in j["error"] and "bogus" not in j["error"] and "'" not in j["error"]
    assert re.search(r"internal error \(incident [0-9a-f]{8}", j["error"]), j["error"]


def test_pages_carry_security_headers_and_no_inline_code(shared):
    for path in ("/", "/jobs/abc", "/answer/abc", "/static/answer.js", "/api/health"):
        r = httpx.get(f"{shared.url}{path}", timeout=5)
        assert r.status_code == 200, path
        csp = r.headers.get("content-security-policy", "")
        assert "frame-ancestors 'none'" in csp and "unsafe-inline" not in csp, (path, csp)
        assert "script-src 'self'" in csp and "default-src 'self'" in csp, (path, csp)
        assert r.headers.get("x-content-type-options") == "nosniff", path
        assert r.headers.get("referrer-policy") == "no-referrer", path
    for page in WEB.glob("*.html"):
        html = page.read_text()
        assert not re.search(r"<script(?![^>]*\bsrc=)[^>]*>", html), page.name  # inline script
        assert "<style" not in html and not re.search(r"\sstyle=", html), page.name
        assert not re.search(r"\son[a-z]+=", html), page.name  # inline handlers


@pytest.mark.browser
def test_pages_run_under_the_policy_in_a_real_browser(shared):
    """No policy violation (an inline script or style, a foreign source) on any page."""
    chromium = "/usr/bin/chromium"
    if not Path(chromium).exists():
        pytest.skip(f"{chromium} is missing")
    sync_api = pytest.importorskip("playwright.sync_api")
    admin = shared.client()
    m = admin.generate_map(12, 12, 8)
    job = admin.create_job(m["id"])
    pages = [f"/#token={shared.token}", f"/jobs/{job['id']}#token={shared.token}",
             f"/answer/{job['id']}#token={job['demonstrator_token']}"]
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium,
                                     args=["--headless", "--no-sandbox", "--disable-gpu"])
        try:
            for path in pages:
                page = browser.new_page()
                violations: list[str] = []
                page.on("console", lambda msg, v=violations: v.append(msg.text)
                        if "Content Security Policy" in msg.text else None)
                page.add_init_script("window.__csp = []; document.addEventListener("
                                     "'securitypolicyviolation', e => window.__csp.push("
                                     "e.violatedDirective + ' ' + e.blockedURI));")
                page.goto(f"{shared.url}{path}")
                page.wait_for_load_state("load")
                page.wait_for_timeout(2000)  # the page's scripts fetch and draw meanwhile
                violations += page.evaluate("window.__csp")
                assert page.evaluate("document.querySelectorAll('script[src]').length") >= 1
                page.close()
                assert not violations, (path, violations)
        finally:
            browser.close()
    admin.cancel(job["id"])


def test_event_streams_are_limited_per_token(serve):
    srv = serve({"ATIG_MAX_STREAMS_PER_TOKEN": "3"})
    admin = srv.client()
    m = admin.generate_map(8, 8, 7)
    job = admin.create_job(m["id"])
    head = (f"GET /api/jobs/{job['id']}/events HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Authorization: Bearer {job['demonstrator_token']}\r\n\r\n").encode()

    def open_stream() -> tuple[socket.socket, int | None]:
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        s.sendall(head)
        first = b""
        with contextlib.suppress(TimeoutError):
            while b"\r\n" not in first:
                first += s.recv(4096)
        return s, status_of(first)

    streams = [open_stream() for _ in range(3)]
    try:
        assert [code for _, code in streams] == [200, 200, 200]
        extra, code = open_stream()
        extra.close()
        assert code == 429
        r = httpx.get(f"{srv.url}/api/jobs/{job['id']}/events", timeout=5,
                      headers={"Authorization": f"Bearer {job['demonstrator_token']}"})
        assert r.status_code == 429 and r.json()["detail"], r.text
        # a closed stream gives its slot back (and another token has slots of its own)
        s, code = streams.pop()
        s.close()
        assert wait_for(lambda: (lambda x: (x[0].close(), x[1])[1] == 200)(open_stream()),
                        timeout=5, step=0.3)
    finally:
        for s, _ in streams:
            s.close()
    with httpx.stream("GET", f"{srv.url}/api/jobs/{job['id']}/events", timeout=5,
                      headers={"Authorization": f"Bearer {srv.token}"}) as r:
        assert r.status_code == 200


# -- the bounded abuse run ----------------------------------------------------------------------
def test_abuse_leaves_memory_latency_and_stored_data_alone(serve, admin_token):
    srv = serve()
    admin = srv.client()
    m = admin.generate_map(16, 16, 0)
    world = GridMap(np.asarray(m["grid"]))
    jobs = [admin.create_job(m["id"]) for _ in range(5)]
    leases = [srv.client(j["demonstrator_token"]).lease(j["id"], wait=30) for j in jobs]
    assert all(q is not None and q.kind == "demonstrate" for q in leases)
    token = jobs[0]["demonstrator_token"]
    answer_path = f"/api/queries/{leases[0].id}/answer"
    # warm up: each route builds its validators on first use (a one-off 0.1-0.2 s)
    assert httpx.post(f"{srv.url}{answer_path}", json={"accepted": 1},
                      headers={"Authorization": f"Bearer {token}"}).status_code == 422
    with httpx.stream("GET", f"{srv.url}/api/jobs/{jobs[0]['id']}/events", timeout=5,
                      headers={"Authorization": f"Bearer {token}"}) as r:
        assert r.status_code == 200
    time.sleep(0.5)
    before = counts(srv)
    t_start = time.monotonic()
    with HealthWatch(srv) as watch:
        time.sleep(0.5)
        # oversized and mis-framed bodies (20 MiB offered each time)
        blob = chunked(b" " * (20 << 20), size=1 << 20)
        for extra in (("Content-Length: 5", "Transfer-Encoding: chunked"),
                      ("Transfer-Encoding: chunked",)):
            for who in (token, None):
                r = send_until_answered(srv.port, post_head(answer_path, who, *extra), blob)
                assert status_of(r) in (400, 401, 413), r[:200]
        r = raw_request(srv.port, post_head(answer_path, token, f"Content-Length: {95 << 20}"))
        assert status_of(r) == 413
        # deeply nested JSON, just under the cap
        nested = b"[" * 500_000 + b"]" * 500_000
        r = httpx.post(f"{srv.url}{answer_path}", content=nested, timeout=30,
                       headers={"Authorization": f"Bearer {token}",
                                "Content-Type": "application/json"})
        assert r.status_code in (400, 422) and r.json()["detail"], r.text[:200]
        # a large invalid body
        r = httpx.post(f"{srv.url}{answer_path}", timeout=30, headers={
            "Authorization": f"Bearer {token}"}, json={"accepted": True, "demonstrations": [
                {"start": [0, 0], "actions": [{}] * 99_000}]})
        assert r.status_code == 422 and len(r.content) < 10_000
        # a 10,000-action and a 10,000-symbol demonstration
        cell, there, back = unlabelled_pair(world)
        start, actions = in_and_out(world, 10_000)
        for demo in (one_demo(cell, [there, back] * 5000), one_demo(start, actions)):
            r = httpx.post(f"{srv.url}{answer_path}", timeout=30, json={
                "accepted": True, "demonstrations": demo},
                headers={"Authorization": f"Bearer {token}"})
            assert r.status_code == 422, r.text[:200]
        # 100 event streams, spread over the five jobs' tokens
        socks, codes = [], []
        try:
            for i in range(100):
                j = jobs[i % 5]
                s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
                s.sendall((f"GET /api/jobs/{j['id']}/events HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                           f"Authorization: Bearer {j['demonstrator_token']}\r\n\r\n").encode())
                socks.append(s)
            for s in socks:
                first = b""
                with contextlib.suppress(TimeoutError, OSError):
                    while b"\r\n" not in first:
                        first += s.recv(4096)
                codes.append(status_of(first))
            time.sleep(2.0)  # held open while the health checks go on
        finally:
            for s in socks:
                s.close()
        time.sleep(0.5)
    elapsed = time.monotonic() - t_start
    assert codes.count(200) == 5 * 8 and codes.count(429) == 60, codes
    assert not watch.errors, watch.errors[:5]
    peak = watch.peak_kb * 1024
    print(f"\nabuse run: {elapsed:.1f} s, {len(watch.latencies)} health checks, "
          f"p99 {watch.p99 * 1000:.1f} ms, max {max(watch.latencies) * 1000:.1f} ms, "
          f"server VmHWM {peak / 2**20:.0f} MiB")
    assert peak < 1 << 30, f"server peak memory {peak / 2**20:.0f} MiB"
    # A stall check, not a speed target: handling any of these bodies on the event loop
    # would hold health checks for seconds; a loaded 2-core CI machine alone gives 0.2 s.
    assert watch.p99 < 0.500, f"/api/health p99 {watch.p99 * 1000:.0f} ms"
    assert counts(srv) == before
    assert all(admin.job(j["id"])["status"] == "waiting" for j in jobs)
