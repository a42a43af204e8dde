"""What a token may do over time: a rotated admin token stops working in every web process
within ATIG_TOKEN_CACHE_SECONDS (two `atig serve` on one database, one restarted with a new
ATIG_ADMIN_TOKEN: the other kept taking the old one, remembered, until it restarted); one
token holds at most ATIG_MAX_LONG_POLLS_PER_TOKEN long polls."""

from __future__ import annotations

import time

import httpx
import pytest
from service_helpers import ServeProcess

pytestmark = pytest.mark.slow


def test_a_rotated_admin_token_stops_working_in_every_web_process(tmp_path):
    old, new = "old-admin-token-" + "x" * 8, "new-admin-token-" + "y" * 8
    env = {"ATIG_RUN_JOBS": "false", "ATIG_TOKEN_CACHE_SECONDS": "1"}
    a = ServeProcess(tmp_path / "atig.db", old, env=env).start()
    b = ServeProcess(tmp_path / "atig.db", old, env=env).start()
    try:
        for srv in (a, b):
            assert httpx.get(f"{srv.url}/api/jobs", headers={"Authorization": f"Bearer {old}"},
                             timeout=10).status_code == 200  # looked up, and remembered
        b.stop()
        b.env["ATIG_ADMIN_TOKEN"] = new
        b.start()  # the rotation: b stores the new token's digest
        rotated = time.monotonic()
        while True:
            code = httpx.get(f"{a.url}/api/jobs", headers={"Authorization": f"Bearer {old}"},
                             timeout=10).status_code
            if code == 401:
                break
            assert code == 200 and time.monotonic() - rotated < 3.0, "the old token lives on"
            time.sleep(0.1)
        for srv in (a, b):
            assert httpx.get(f"{srv.url}/api/jobs", headers={"Authorization": f"Bearer {new}"},
                             timeout=10).status_code == 200
            assert httpx.get(f"{srv.url}/api/jobs", headers={"Authorization": f"Bearer {old}"},
                             timeout=10).status_code == 401
    finally:
        a.stop()
        b.stop()


def test_long_polls_are_capped_per_token(tmp_path):
    """Past ATIG_MAX_LONG_POLLS_PER_TOKEN waiting leases of one token, the next gets 429
    (with Retry-After) at once; another token's are not counted; a freed slot is taken."""
    import threading

    token = "long-poll-admin-" + "z" * 8
    srv = ServeProcess(tmp_path / "atig.db", token,
                       env={"ATIG_MAX_LONG_POLLS_PER_TOKEN": "2"}).start()
    try:
        admin = srv.client()
        m = admin.generate_map(10, 10, 2)
        job = admin.create_job(m["id"])
        link = {"Authorization": f"Bearer {job['demonstrator_token']}"}
        url = f"{srv.url}/api/jobs/{job['id']}/queries/lease"
        first = httpx.post(url, params={"wait": 20, "demonstrator": "a"}, headers=link, timeout=30)
        assert first.status_code == 200  # the job's one open query, now a's: none left
        done: list[int] = []
        waiters = [threading.Thread(target=lambda d=d: done.append(httpx.post(
            url, params={"wait": 3, "demonstrator": d}, headers=link, timeout=30).status_code))
            for d in ("b", "c")]
        for t in waiters:
            t.start()
        time.sleep(1.0)  # both wait
        r = httpx.post(url, params={"wait": 3, "demonstrator": "d"}, headers=link, timeout=30)
        assert r.status_code == 429 and r.headers["retry-after"] == "1", r.text
        assert "long polls" in r.json()["detail"]
        # no wait: not a long poll, never refused; the admin's token has its own quota
        assert httpx.post(url, params={"demonstrator": "e"}, headers=link,
                          timeout=30).status_code == 204
        assert httpx.post(url, params={"wait": 0.5}, headers={
            "Authorization": f"Bearer {token}"}, timeout=30).status_code == 204
        for t in waiters:
            t.join(timeout=30)
        assert sorted(done) == [204, 204]
        r = httpx.post(url, params={"wait": 0.5, "demonstrator": "d"}, headers=link, timeout=30)
        assert r.status_code == 204  # the slots are free again
    finally:
        srv.stop()
