"""Inputs no database stores and bodies no parser survives, on both databases: a NUL (or an
unpaired surrogate) in any query parameter, body string or token gets 422 before it reaches
a query (PostgreSQL answered 500, and an answer sent with such a name was lost); deeply
nested JSON gets 400, with or without a token; every error body is JSON; HEAD is GET
without a body."""

from __future__ import annotations

import json

import httpx
import pytest
from service_helpers import BOTH_BACKENDS, raw_request

from client.api import AtigClient
from server.api.inputs import MAX_JSON_DEPTH, body_refusal


def _lease(url: str, token: str, job_id: str) -> dict:
    r = httpx.post(f"{url}/api/jobs/{job_id}/queries/lease", params={"wait": 10},
                   headers={"Authorization": f"Bearer {token}"}, timeout=20)
    assert r.status_code == 200, r.text
    return r.json()


@BOTH_BACKENDS
def test_a_nul_in_any_string_input_gets_422_and_nothing_is_stored(live_server, admin_token):
    url = live_server.url
    admin = AtigClient(url, admin_token)
    m = admin.generate_map(10, 10, seed=2)
    job = admin.create_job(m["id"])
    token = job["demonstrator_token"]
    q = _lease(url, token, job["id"])
    auth = {"Authorization": f"Bearer {token}"}
    root = {"Authorization": f"Bearer {admin_token}"}
    answer = {"accepted": True, "demonstrations": []}
    for bad in ("a\x00b", "\x00", "x\ud800y"):
        for method, path, kw in (
                ("GET", "/api/jobs", {"params": {"status": bad}, "headers": root}),
                ("GET", f"/api/jobs/{job['id']}/queries", {"params": {"status": bad},
                                                            "headers": auth}),
                ("POST", f"/api/jobs/{job['id']}/queries/lease",
                 {"params": {"demonstrator": bad}, "headers": auth}),
                ("POST", f"/api/queries/{q['id']}/answer",
                 {"params": {"demonstrator": bad}, "headers": auth, "json": answer}),
                ("POST", f"/api/queries/{q['id']}/release",
                 {"content": json.dumps({"token": bad}), "headers":
                  {"Content-Type": "application/json"}}),
                ("POST", f"/api/queries/{q['id']}/release",
                 {"content": json.dumps({"token": token, "demonstrator": bad}),
                  "headers": {"Content-Type": "application/json"}}),
                ("POST", f"/api/queries/{q['id']}/release",
                 {"content": f"token={token}&demonstrator=a%00b", "headers":
                  {"Content-Type": "application/x-www-form-urlencoded"}}),
                ("POST", "/api/jobs", {"content": json.dumps(
                    {"map_id": m["id"], "method": "atig-dirl", "params": {bad: 1}}),
                    "headers": {**root, "Content-Type": "application/json"}}),
                ("POST", "/api/jobs", {"content": json.dumps(
                    {"map_id": m["id"], "method": bad}),
                    "headers": {**root, "Content-Type": "application/json"}}),
                ("POST", f"/api/queries/{q['id']}/answer", {"content": json.dumps(
                    {"accepted": True, "demonstrations": [{"start": [0, 0], "actions": [bad]}]}),
                    "headers": {**auth, "Content-Type": "application/json"}})):
            if "\ud800" in bad and "params" in kw:
                continue  # a query string is bytes: a surrogate can't be sent in one
            r = httpx.request(method, f"{url}{path}", timeout=10, **kw)
            assert r.status_code == 422, (method, path, bad, r.status_code, r.text)
            assert "NUL" in r.json()["detail"], r.text
    # a NUL in the bearer token itself (no HTTP client sends one: a raw request)
    head = (f"GET /api/jobs/{job['id']} HTTP/1.1\r\nHost: x\r\n"
            "Authorization: Bearer ab\x00cd\r\nConnection: close\r\n\r\n").encode("latin-1")
    reply = raw_request(live_server.port, head)
    assert reply.startswith((b"HTTP/1.1 422", b"HTTP/1.1 400")), reply[:200]
    assert b'"detail"' in reply, reply[:300]
    # nothing was stored or changed: the lease is still the demonstrator's, no answer taken
    assert admin.job(job["id"])["questions_answered"] == 0
    r = httpx.post(f"{url}/api/queries/{q['id']}/release", headers=auth, timeout=10)
    assert r.status_code == 204, r.text


@BOTH_BACKENDS
def test_deep_json_gets_400_with_or_without_a_token(live_server, admin_token):
    url = live_server.url
    root = {"Authorization": f"Bearer {admin_token}", "Content-Type": "application/json"}
    for depth in (MAX_JSON_DEPTH + 1, 100_000):
        deep = ("[" * depth + "]" * depth).encode()
        nested = b'{"token": ' + deep + b"}"
        for path, headers in (("/api/queries/abc/release", {"Content-Type": "application/json"}),
                              ("/api/jobs", root), ("/api/maps", root)):
            r = httpx.post(f"{url}{path}", content=nested, headers=headers, timeout=30)
            assert r.status_code == 400, (path, depth, r.status_code, r.text[:200])
            assert "nests deeper" in r.json()["detail"]
    assert httpx.get(f"{url}/api/health", timeout=5).status_code == 200


def test_the_body_check_parses_only_what_could_be_refused():
    assert body_refusal(b'{"accepted": true}', b"application/json") is None
    assert body_refusal(b'{"a": "\\u0000"}', b"application/json")[0] == 422
    assert body_refusal(b'{"a": "\\\\u0000"}', b"application/json") is None  # a backslash, a u
    assert body_refusal(b'{"\\ud800": 1}', b"application/json")[0] == 422
    assert body_refusal(b'{"a": "\\ud83d\\ude00"}', b"application/json") is None  # a pair
    assert body_refusal(b"[" * 33 + b"]" * 33, None)[0] == 400
    assert body_refusal(b"[" * 32 + b"]" * 32, None) is None
    assert body_refusal(b"not json {{{{", b"application/json") is None  # the route says 422
    assert body_refusal(b"token=a%00b", b"text/plain")[0] == 422


def test_every_error_body_is_json_and_head_is_get_without_a_body(live_server, admin_token):
    url = live_server.url
    cases = [("GET", "/api/no-such-thing", {}, 404), ("GET", "/no/such/page", {}, 404),
             ("DELETE", "/api/health", {}, 405),
             ("POST", "/api/jobs", {"content": b"x", "headers": {
                 "Content-Length": "1", "Transfer-Encoding": "chunked"}}, 400),
             ("GET", "/api/jobs", {}, 401)]
    for method, path, kw, code in cases:
        headers = {"Authorization": f"Bearer {admin_token}"} if code != 401 else {}
        headers.update(kw.pop("headers", {}))
        try:
            r = httpx.request(method, f"{url}{path}", headers=headers, timeout=10, **kw)
        except httpx.HTTPError:
            continue  # the client itself refused to send it
        assert r.status_code == code, (method, path, r.status_code, r.text)
        assert r.headers["content-type"].startswith("application/json"), (path, r.headers)
        assert "detail" in r.json()
    head = httpx.head(f"{url}/api/health", timeout=5)
    get = httpx.get(f"{url}/api/health", timeout=5)
    assert head.status_code == 200 and head.content == b""
    assert head.headers["content-length"] == get.headers["content-length"]
    assert httpx.head(f"{url}/api/jobs", timeout=5).status_code == 401  # as GET would


def test_an_unexpected_error_is_json_with_an_incident_and_a_database_blip_is_503(tmp_path):
    from fastapi.testclient import TestClient
    from sqlalchemy.exc import OperationalError

    from server.app import create_app
    from server.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, admin_token="t" * 16, run_jobs=False))

    @app.get("/boom")
    def boom():
        raise RuntimeError("a bug")

    @app.get("/blip")
    def blip():
        import sqlite3

        raise OperationalError("SELECT 1", {}, sqlite3.OperationalError("database is locked"))

    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/boom")
        assert r.status_code == 500 and "incident" in r.json()["detail"], r.text
        r = c.get("/blip")
        assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
        assert r.json()["code"] == "database_unavailable"


@pytest.mark.parametrize("message", ["database is locked", "database table is locked"])
def test_sqlite_busy_is_transient_and_a_bug_is_not(message):
    import sqlite3

    from sqlalchemy.exc import IntegrityError, OperationalError

    from server.jobs.transient import is_transient

    assert is_transient(OperationalError("x", {}, sqlite3.OperationalError(message)))
    assert not is_transient(OperationalError("x", {}, sqlite3.OperationalError("no such table")))
    assert not is_transient(IntegrityError("x", {}, sqlite3.IntegrityError("UNIQUE")))
    assert not is_transient(ValueError("a bug"))
