""""Not sure" is a release: the query goes back for anyone else at once, and the same
demonstrator is not leased it again for ATIG_UNSURE_HOLD_SECONDS."""

from __future__ import annotations

import time

import httpx
from service_helpers import BOTH_BACKENDS

from client.api import AtigClient


@BOTH_BACKENDS
def test_a_not_sure_hands_the_question_on_and_keeps_it_from_the_same_person_a_while(
        live_server, admin_token, monkeypatch):
    monkeypatch.setattr(live_server.app.state.settings, "unsure_hold_seconds", 2.0)
    admin = AtigClient(live_server.url, admin_token)
    job = admin.create_job(admin.generate_map(10, 10, seed=2)["id"])
    base, h = live_server.url, {"Authorization": f"Bearer {job['demonstrator_token']}"}
    lease = f"{base}/api/jobs/{job['id']}/queries/lease"
    # the job's first question may take a moment to come (a long poll waits for it)
    q = httpx.post(lease, params={"demonstrator": "ann", "wait": 60}, headers=h,
                   timeout=90).json()
    r = httpx.post(f"{base}/api/queries/{q['id']}/release", params={"unsure": "true"},
                   json={"demonstrator": "ann"}, headers=h)
    assert r.status_code == 204, r.text
    # not for ann, for a while; bob takes it at once and hands it back plainly
    assert httpx.post(lease, params={"demonstrator": "ann"}, headers=h).status_code == 204
    got = httpx.post(lease, params={"demonstrator": "bob"}, headers=h)
    assert got.status_code == 200 and got.json()["id"] == q["id"]
    assert httpx.post(f"{base}/api/queries/{q['id']}/release", json={"demonstrator": "bob"},
                      headers=h).status_code == 204
    assert httpx.post(lease, params={"demonstrator": "ann"}, headers=h).status_code == 204
    time.sleep(2.2)  # the hold is over: ann may have it again
    again = httpx.post(lease, params={"demonstrator": "ann"}, headers=h)
    assert again.status_code == 200 and again.json()["id"] == q["id"]
    # a plain release keeps nobody from it
    httpx.post(f"{base}/api/queries/{q['id']}/release", json={"demonstrator": "ann"}, headers=h)
    assert httpx.post(lease, params={"demonstrator": "ann"}, headers=h).json()["id"] == q["id"]
    admin.cancel(job["id"])
    admin.close()
