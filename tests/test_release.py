"""POST /api/queries/{id}/release over HTTP: a closing page hands its question back at once,
with its token in the body (navigator.sendBeacon can't set headers) or as the bearer."""

from __future__ import annotations

import time

import httpx

from client.api import AtigClient


def _lease(url: str, token: str, job_id: str, name: str) -> httpx.Response:
    return httpx.post(
        f"{url}/api/jobs/{job_id}/queries/lease",
        params={"demonstrator": name, "wait": 10},
        headers={"Authorization": f"Bearer {token}"},
        timeout=30,
    )


def _holder(admin: AtigClient, job_id: str, query_id: str) -> str | None:
    return {q["id"]: q for q in admin.queries(job_id)}[query_id]["lease_holder"]


def test_release(live_server, admin_token):
    url = live_server.url
    admin = AtigClient(url, admin_token)
    m = admin.generate_map(10, 10, seed=2)
    job = admin.create_job(m["id"])
    other = admin.create_job(m["id"])
    token = job["demonstrator_token"]
    got = _lease(url, token, job["id"], "tab-a")
    assert got.status_code == 200, got.text
    qid = got.json()["id"]
    assert _holder(admin, job["id"], qid) == f"job:{job['id']}/tab-a"
    release = f"{url}/api/queries/{qid}/release"

    # refusals, each a clear 4xx, and the lease still held afterwards
    cases = [
        (dict(data={"token": "nobody"}), 401),
        (dict(), 401),  # no token at all
        (dict(data={"token": other["demonstrator_token"]}), 403),  # another job's token
        (dict(data={"token": token, "demonstrator": "tab-b"}), 409),  # someone else's lease
        (dict(data={"token": token, "colour": "red"}), 422),
        (
            dict(content=b"token=a&token=b", headers={"Content-Type": "application/x-www-form-urlencoded"}),
            422,
        ),
        (dict(content=b"\xff\xfe", headers={"Content-Type": "application/json"}), 422),
        (dict(json=["not", "an", "object"]), 422),
        (dict(json={"token": 7}), 422),
        (dict(content=b"<x/>", headers={"Content-Type": "application/xml"}), 415),
        (dict(data={"token": token}, headers={"Authorization": f"Bearer {admin_token}"}), 401),
    ]
    for kw, code in cases:
        r = httpx.post(release, timeout=10, **kw)
        assert r.status_code == code, (kw, r.status_code, r.text)
        assert "detail" in r.json()
    r = httpx.post(f"{url}/api/queries/nosuchquery/release", data={"token": token}, timeout=10)
    assert r.status_code == 404
    assert _holder(admin, job["id"], qid) == f"job:{job['id']}/tab-a"

    # the holder's token in a form body (what the browser's beacon sends): 204, lease cleared
    t0 = time.monotonic()
    r = httpx.post(release, data={"token": token, "demonstrator": "tab-a"}, timeout=10)
    assert r.status_code == 204 and r.content == b""
    assert _holder(admin, job["id"], qid) is None
    # releasing again is harmless, and another demonstrator takes it at once
    assert httpx.post(release, data={"token": token}, timeout=10).status_code == 204
    again = _lease(url, token, job["id"], "tab-b")
    assert again.status_code == 200 and again.json()["id"] == qid
    assert time.monotonic() - t0 < 2.0
    # JSON body and the bearer header work as well; the admin may release anyone's lease
    r = httpx.post(release, json={"token": token, "demonstrator": "tab-b"}, timeout=10)
    assert r.status_code == 204
    assert _lease(url, token, job["id"], "tab-c").json()["id"] == qid
    r = httpx.post(release, headers={"Authorization": f"Bearer {admin_token}"}, timeout=10)
    assert r.status_code == 204 and _holder(admin, job["id"], qid) is None

    # a closed query has no lease to release
    admin.cancel(job["id"])
    r = httpx.post(release, data={"token": token}, timeout=10)
    assert r.status_code == 409, r.text
    admin.cancel(other["id"])
    admin.close()
