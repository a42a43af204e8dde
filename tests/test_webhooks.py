"""Webhooks: signed POSTs of a job's events, sent by the executor (the in-process runner on
SQLite and PostgreSQL, ``atig worker`` on PostgreSQL) to a real receiver on loopback; retries
after a 500; a receiver that hangs costs one timeout; non-global addresses refused unless
ATIG_WEBHOOK_ALLOW_PRIVATE says otherwise; no token in any payload."""

from __future__ import annotations

import hashlib
import hmac
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from service_helpers import BOTH_BACKENDS, FAST, ServeProcess, run_oracles, wait_finished
from test_metrics import parse

from client.api import AtigClient
from server.jobs.webhooks import MAX_URL_LENGTH, URL_PATTERN, check_url, refusal, sign, verify

SECRET = "test-webhook-secret-0123456789"
QUICK = {"ATIG_WEBHOOK_SECRET": SECRET, "ATIG_WEBHOOK_TIMEOUT_SECONDS": "1",
         "ATIG_WEBHOOK_BACKOFF_SECONDS": "0.2", "ATIG_WEBHOOK_POLL_SECONDS": "0.1"}


class Receiver:
    """An HTTP server on 127.0.0.1 that records every POST: ``/ok`` answers 204, ``/flaky``
    answers 500 to its first request and 200 after, ``/hang`` answers after 30 s."""

    def __init__(self) -> None:
        self.got: list[tuple[str, dict[str, str], bytes, float]] = []
        self.lock = threading.Lock()
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                with receiver.lock:
                    receiver.got.append((self.path, dict(self.headers), body, time.time()))
                    seen = sum(1 for p, *_ in receiver.got if p == self.path)
                if self.path == "/hang":
                    time.sleep(30)
                code = 500 if self.path == "/flaky" and seen == 1 else 204 if self.path == "/ok" else 200
                self.send_response(code)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def at(self, path: str) -> list[tuple[dict[str, str], bytes, float]]:
        with self.lock:
            return [(h, b, t) for p, h, b, t in self.got if p == path]

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


@pytest.fixture
def allow_private(monkeypatch):
    for k, v in {**QUICK, "ATIG_WEBHOOK_ALLOW_PRIVATE": "true"}.items():
        monkeypatch.setenv(k, v)


@pytest.fixture
def hooked_server(allow_private, live_server):
    """``live_server`` (SQLite or PostgreSQL, the in-process executor) allowed to reach the
    loopback receiver, with short timeouts and backoff."""
    return live_server


def _until(fn, timeout: float = 60.0, what: str = "it"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if got := fn():
            return got
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def documented_verify(secret: str, header: str, body: bytes, tolerance: int = 300) -> bool:
    """The recipe of docs/api.md, written out as a receiver would (not the server's code)."""
    fields = dict(part.split("=", 1) for part in header.split(","))
    t = int(fields["t"])
    expected = hmac.new(secret.encode(), f"{t}.".encode() + body, hashlib.sha256).hexdigest()
    return abs(time.time() - t) <= tolerance and hmac.compare_digest(expected, fields["v1"])


@BOTH_BACKENDS
def test_a_jobs_events_arrive_signed_and_a_500_is_retried(hooked_server, admin_token, receiver):
    srv = hooked_server
    admin = AtigClient(srv.url, admin_token)
    m = admin.generate_map(16, 16, 0)["id"]
    r = admin.http.post("/api/jobs", json={"map_id": m, "params": FAST, "webhooks": [
        f"{receiver.url}/ok", f"{receiver.url}/flaky"]})
    assert r.status_code == 201, r.text
    job = r.json()
    _, threads = run_oracles(srv.url, job, "task1", retry_for=120.0)
    final = wait_finished(admin, job["id"], timeout=400)
    for t in threads:
        t.join(timeout=30)

    def finished_arrived():
        return [b for _, b, _ in receiver.at("/ok") if json.loads(b)["type"] == "finished"]

    _until(finished_arrived, what="the finished event")

    def all_delivered():  # (in no set order: the finished event may overtake a query's)
        rows = admin.http.get(f"/api/jobs/{job['id']}/webhooks").json()
        return rows if all(d["status"] == "delivered" for d in rows) else None

    _until(all_delivered, what="every delivery")
    ok = receiver.at("/ok")
    types = {json.loads(b)["type"] for _, b, _ in ok}
    assert {"query", "hypothesis", "finished"} <= types, types
    for headers, body, at in ok:
        sig = headers["X-Atig-Signature"]
        assert documented_verify(SECRET, sig, body), sig
        assert verify(SECRET, sig, body)
        assert not documented_verify("another-secret-entirely", sig, body)
        assert not verify(SECRET, sig, body + b" ")
        t = int(sig.split(",")[0].removeprefix("t="))
        assert abs(at - t) < 30  # signed when sent
        payload = json.loads(body)
        assert payload["job_id"] == job["id"] and headers["X-Atig-Event"] == payload["type"]
        assert headers["X-Atig-Delivery"] == payload["id"]
    done = json.loads(finished_arrived()[0])
    assert done["data"]["status"] == final["status"]

    # nothing of a token in any payload or header sent: the admin's, the job's
    secrets_ = [admin_token, job["demonstrator_token"], job["demonstrator_token"].split(".")[1]]
    for _, headers, body, _ in receiver.got:
        sent = body.decode() + json.dumps(headers)
        assert not any(s in sent for s in secrets_)

    # the log: every /ok delivery delivered at its first attempt; /flaky's first one after a 500
    log = admin.http.get(f"/api/jobs/{job['id']}/webhooks")
    assert log.status_code == 200, log.text
    rows = log.json()
    assert {d["url"] for d in rows} == {f"{receiver.url}/ok", f"{receiver.url}/flaky"}
    ok_rows = [d for d in rows if d["url"].endswith("/ok")]
    assert len(ok_rows) == len(ok) and all(d["status"] == "delivered" for d in ok_rows)
    flaky = _until(lambda: [d for d in admin.http.get(f"/api/jobs/{job['id']}/webhooks").json()
                            if d["url"].endswith("/flaky") and d["attempts"] == 2
                            and d["status"] == "delivered"], what="the retried delivery")
    first = flaky[0]["log"]
    assert first[0]["status_code"] == 500 and first[1]["status_code"] == 200, first
    assert len(receiver.at("/flaky")) == len(rows) - len(ok_rows) + 1  # one retry in all
    # a demonstrator's token reads no delivery log
    person = AtigClient(srv.url, job["demonstrator_token"])
    assert person.http.get(f"/api/jobs/{job['id']}/webhooks").status_code == 403
    # and the metrics count them
    got = parse(admin.http.get("/metrics").text)
    assert got[("atig_webhook_deliveries", 'outcome="delivered"')] == len(rows)
    assert got[("atig_webhook_deliveries", 'outcome="failed"')] == 0


@BOTH_BACKENDS
def test_a_receiver_that_hangs_costs_one_timeout_and_holds_nothing_else(
        hooked_server, admin_token, receiver):
    admin = AtigClient(hooked_server.url, admin_token)
    m = admin.generate_map(8, 8, 0)["id"]
    r = admin.http.post("/api/jobs", json={"map_id": m, "webhooks": [f"{receiver.url}/hang",
                                                                     f"{receiver.url}/ok"]})
    assert r.status_code == 201, r.text
    job = r.json()
    _until(lambda: receiver.at("/hang"), what="the hanging receiver's first request")
    # the job went on while the receiver hangs: it waits on a person, and the other URL heard
    _until(lambda: admin.job(job["id"])["status"] == "waiting", what="the job to wait")
    _until(lambda: receiver.at("/ok"), timeout=10, what="the other receiver")
    started = time.monotonic()
    admin.cancel(job["id"])  # a request returns at once: it delivers nothing itself
    assert time.monotonic() - started < 2
    hung = _until(lambda: [d for d in admin.http.get(f"/api/jobs/{job['id']}/webhooks").json()
                           if d["url"].endswith("/hang") and d["log"]], timeout=10,
                  what="the timed-out attempt")
    attempt = hung[0]["log"][0]
    assert attempt["error"] == "no response within 1 s" and attempt["status_code"] is None
    assert 900 <= attempt["ms"] < 3000, attempt  # the timeout, not the receiver's 30 s
    assert hung[0]["status"] == "pending"  # to be tried again, after its backoff
    _until(lambda: any(json.loads(b)["type"] == "finished" for _, b, _ in receiver.at("/ok")),
           timeout=10, what="the finished event at the other receiver")


@BOTH_BACKENDS
def test_private_addresses_are_refused_by_default(live_server, admin_token, receiver):
    admin = AtigClient(live_server.url, admin_token)
    m = admin.generate_map(8, 8, 0)["id"]
    port = receiver.url.rsplit(":", 1)[1]
    urls = [f"{receiver.url}/ok", f"http://localhost:{port}/ok"]  # an address, and a name
    job = admin.http.post("/api/jobs", json={"map_id": m, "webhooks": urls}).json()
    rows = _until(lambda: [d for d in admin.http.get(f"/api/jobs/{job['id']}/webhooks").json()
                           if d["status"] == "failed"] or None, what="the refusals")
    time.sleep(1.5)  # the default poll is a second: nothing else goes out meanwhile
    rows = admin.http.get(f"/api/jobs/{job['id']}/webhooks").json()
    assert rows and all(d["status"] == "failed" and d["attempts"] == 1 for d in rows), rows
    assert all(d["last_error"].startswith("refused:") and "loopback" in d["last_error"]
               for d in rows), rows
    assert receiver.got == []
    got = parse(admin.http.get("/metrics").text)
    assert got[("atig_webhook_deliveries", 'outcome="failed"')] == len(rows)


def test_webhook_urls_are_http_or_https_with_a_host(live_server, admin_token):
    admin = AtigClient(live_server.url, admin_token)
    m = admin.generate_map(8, 8, 0)["id"]
    for bad in (["ftp://example.org/x"], ["file:///etc/passwd"], ["http://"], ["not a url"],
                ["https://example.org/" + "a" * 3000], [f"https://example.org/{i}" for i in range(6)],
                [7]):
        r = admin.http.post("/api/jobs", json={"map_id": m, "webhooks": bad})
        assert r.status_code == 422, (bad, r.text)
    assert check_url("https://hooks.example.org/atig?x=1") == "https://hooks.example.org/atig?x=1"


@settings(max_examples=300, deadline=None)
@given(st.from_regex(URL_PATTERN, fullmatch=True).filter(lambda u: len(u) <= MAX_URL_LENGTH))
def test_every_url_the_published_pattern_admits_is_one_a_job_accepts(url):
    """The schema's pattern is the whole rule: a client that follows it never meets a 422."""
    assert check_url(url) == url


@pytest.mark.parametrize("address,refused", [
    ("127.0.0.1", "loopback"), ("::1", "loopback"), ("10.1.2.3", "private"),
    ("192.168.0.7", "private"), ("172.16.5.4", "private"), ("169.254.169.254", "link-local"),
    ("fe80::1", "link-local"), ("fc00::1", "private"), ("::ffff:127.0.0.1", "loopback"),
    ("0.0.0.0", "unspecified"), ("100.64.0.1", "not a global"), ("224.0.0.1", "multicast"),
    ("93.184.216.34", None), ("2606:4700:4700::1111", None)])
def test_which_addresses_a_webhook_may_reach(address, refused):
    why = refusal(address)
    assert (why is None) if refused is None else (refused in why), why


def test_a_signature_is_bound_to_its_secret_body_and_time():
    body = b'{"type":"finished"}'
    now = int(time.time())
    header = sign(SECRET, now, body)
    assert verify(SECRET, header, body) and documented_verify(SECRET, header, body)
    assert not verify(SECRET, header, b'{"type":"query"}')
    assert not verify(SECRET, sign(SECRET, now - 600, body), body)  # too old: a replay
    assert not verify(SECRET, "v1=deadbeef", body)


@pytest.mark.postgres
def test_workers_deliver_on_postgresql_and_a_hanging_receiver_holds_no_step(
        postgres_url, admin_token, tmp_path, receiver):
    from test_workers import QUEUED, WorkerProcess

    hooks = {**QUICK, "ATIG_WEBHOOK_ALLOW_PRIVATE": "true"}
    srv = ServeProcess(postgres_url, admin_token, env={**QUEUED, **hooks},
                       log=tmp_path / "serve.log").start()
    worker = WorkerProcess(postgres_url, "w", tmp_path / "w.log")
    worker.env.update(hooks)
    worker.start()
    try:
        admin = AtigClient(srv.url, admin_token)
        m = admin.generate_map(8, 8, 0)["id"]
        jobs = [admin.http.post("/api/jobs", json={"map_id": m, "webhooks": [
            f"{receiver.url}/hang", f"{receiver.url}/ok"]}).json() for _ in range(2)]
        # both jobs' first steps ran on the one worker although the receiver hangs
        for job in jobs:
            _until(lambda job=job: admin.job(job["id"])["status"] == "waiting", timeout=120,
                   what="the worker's first step")
        _until(lambda: {json.loads(b)["job_id"] for _, b, _ in receiver.at("/ok")}
               == {j["id"] for j in jobs}, timeout=30, what="the deliveries from the worker")
        hung = _until(lambda: [d for d in admin.http.get(f"/api/jobs/{jobs[0]['id']}/webhooks")
                               .json() if d["url"].endswith("/hang") and d["log"]], timeout=30,
                      what="the timed-out attempt")
        assert hung[0]["log"][0]["error"] == "no response within 1 s"
        for headers, body, _ in receiver.at("/ok"):
            assert documented_verify(SECRET, headers["X-Atig-Signature"], body)
    finally:
        worker.stop()
        srv.stop()
