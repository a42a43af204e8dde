"""Named demonstrator links and a job's instructions over HTTP: the admin issues a token per
person (only its digest stored; issued again, the old one stops working), lists the names
(never the tokens), and a named token answers as that person whatever name it sends."""

from __future__ import annotations

import time

import httpx
import pytest
from service_helpers import BOTH_BACKENDS

from client.api import AtigClient
from client.oracle import ScriptedOracle
from server.api.auth import digest
from server.db.models import AnswerRow, DemonstratorToken
from server.learning.dfa import load_task


@pytest.fixture
def quick_tokens(monkeypatch):
    monkeypatch.setenv("ATIG_TOKEN_CACHE_SECONDS", "0")


@BOTH_BACKENDS
def test_named_links_are_issued_listed_revoked_and_answer_as_their_person(quick_tokens, live_server,
                                                                         admin_token):
    admin = AtigClient(live_server.url, admin_token)
    m = admin.generate_map(10, 10, seed=2)
    h = {"Authorization": f"Bearer {admin_token}"}
    base = live_server.url
    job = httpx.post(f"{base}/api/jobs", headers=h, json={
        "map_id": m["id"], "instructions": "Fly to the barrel first, then the crate."}).json()
    jid = job["id"]
    assert admin.job(jid)["instructions"] == "Fly to the barrel first, then the crate."
    assert admin.job(admin.create_job(m["id"])["id"])["instructions"] is None

    r = httpx.post(f"{base}/api/jobs/{jid}/demonstrators", json={"name": "Ada L."}, headers=h)
    assert r.status_code == 201, r.text
    ada = r.json()
    assert ada["name"] == "Ada L." and ada["token"].startswith(f"{jid}.")
    assert ada["answer_url"].endswith(f"/answer/{jid}#token={ada['token']}")
    # only the digest is stored
    with live_server.app.state.db.session() as s:
        row = s.query(DemonstratorToken).one()
        assert row.token_hash == digest(ada["token"]) and ada["token"] not in row.token_hash

    # a named token reads its job and answers as its person, whatever name it sends
    person = AtigClient(base, ada["token"], demonstrator="someone-else")
    assert person.job(jid)["id"] == jid
    lease = person.lease(jid, wait=20)
    assert lease is not None and lease.kind == "demonstrate"
    holder = {q["id"]: q for q in admin.queries(jid)}[lease.id]["lease_holder"]
    assert holder.startswith(f"job:{jid}~Ada L./")
    # another job's pages are not its
    other = admin.create_job(m["id"])
    assert httpx.get(f"{base}/api/jobs/{other['id']}", headers={
        "Authorization": f"Bearer {ada['token']}"}).status_code == 403
    # the job creator's token can't issue links; nor can a named one
    for t in (job["demonstrator_token"], ada["token"]):
        r = httpx.post(f"{base}/api/jobs/{jid}/demonstrators", json={"name": "x"},
                       headers={"Authorization": f"Bearer {t}"})
        assert r.status_code == 403, r.text

    # listed: names, never tokens
    httpx.post(f"{base}/api/jobs/{jid}/demonstrators", json={"name": "Bo"}, headers=h)
    listed = httpx.get(f"{base}/api/jobs/{jid}/demonstrators", headers=h).json()
    assert [d["name"] for d in listed] == ["Ada L.", "Bo"]
    assert all("token" not in d for d in listed)
    assert all((d["answers"], d["error_rate"]) == (0, None) for d in listed)  # none yet

    # issued again: a new token, the old one revoked
    again = httpx.post(f"{base}/api/jobs/{jid}/demonstrators", json={"name": "Ada L."},
                       headers=h).json()
    assert again["token"] != ada["token"]
    time.sleep(0.1)
    assert httpx.get(f"{base}/api/jobs/{jid}", headers={
        "Authorization": f"Bearer {ada['token']}"}).status_code == 401
    assert httpx.get(f"{base}/api/jobs/{jid}", headers={
        "Authorization": f"Bearer {again['token']}"}).status_code == 200
    assert [d["name"] for d in httpx.get(f"{base}/api/jobs/{jid}/demonstrators",
                                         headers=h).json()] == ["Ada L.", "Bo"]

    # the longest name, leasing under the longest device name: held, handed back, in the columns
    long = httpx.post(f"{base}/api/jobs/{other['id']}/demonstrators", json={"name": "n" * 64},
                      headers=h).json()
    device = "d" * 100
    lh = {"Authorization": f"Bearer {long['token']}"}
    r = httpx.post(f"{base}/api/jobs/{other['id']}/queries/lease", params={"demonstrator": device},
                   headers=lh)
    assert r.status_code == 200, r.text
    held = {q["id"]: q for q in admin.queries(other["id"])}[r.json()["id"]]["lease_holder"]
    assert len(held) <= 128 and held.startswith(f"job:{other['id']}~{'n' * 64}/")
    r = httpx.post(f"{base}/api/queries/{r.json()['id']}/release", json={"demonstrator": device},
                   headers=lh)
    assert r.status_code == 204, r.text

    # bad names and long instructions: 422, never a 500
    for bad in ({"name": ""}, {"name": "a" * 65}, {"name": "<script>"}, {}, {"name": 3}):
        r = httpx.post(f"{base}/api/jobs/{jid}/demonstrators", json=bad, headers=h)
        assert r.status_code == 422, (bad, r.text)
    assert httpx.post(f"{base}/api/jobs/nosuchjob/demonstrators", json={"name": "x"},
                      headers=h).status_code == 404
    r = httpx.post(f"{base}/api/jobs", json={"map_id": m["id"], "instructions": "x" * 2001},
                   headers=h)
    assert r.status_code == 422, r.text
    admin.cancel(other["id"])
    admin.cancel(jid)
    # a deleted job takes its named tokens with it
    assert httpx.delete(f"{base}/api/jobs/{jid}", headers=h).status_code == 204
    with live_server.app.state.db.session() as s:
        assert s.query(DemonstratorToken).filter_by(job_id=jid).count() == 0
        assert s.query(DemonstratorToken).filter_by(job_id=other["id"]).count() == 1
    admin.close()


def test_a_named_tokens_answer_is_stored_as_its_person(quick_tokens, live_server, admin_token):
    admin = AtigClient(live_server.url, admin_token)
    m = admin.generate_map(10, 10, seed=2)
    job = admin.create_job(m["id"])
    r = httpx.post(f"{live_server.url}/api/jobs/{job['id']}/demonstrators", json={"name": "Cy"},
                   headers={"Authorization": f"Bearer {admin_token}"})
    person = AtigClient(live_server.url, r.json()["token"], demonstrator="pretender")
    lease = person.lease(job["id"], wait=20)
    assert lease is not None
    ScriptedOracle(person, job["id"], load_task("task1"), seed=0).answer_lease(lease)
    with live_server.app.state.db.session() as s:
        assert [a.demonstrator for a in s.query(AnswerRow)] == [f"job:{job['id']}~Cy"]
    admin.cancel(job["id"])
    admin.close()
