"""Leases that follow the person: an open page renews its lease, so the TTL is short, and a
question a vanished device held is back within that TTL; meanwhile the waiting page says the
question is held by another device, and until when. Chromium as in test_web.py."""

from __future__ import annotations

import time

import pytest
import test_web as web
from test_web import ADMIN, open_context

from client.api import AtigClient
from client.embedded import EmbeddedServer
from server.settings import Settings

pytestmark = pytest.mark.browser
browser = web.browser
TTL = 6.0


def test_the_default_lease_is_short_enough_for_a_vanished_device(monkeypatch):
    monkeypatch.delenv("ATIG_LEASE_TTL_SECONDS", raising=False)
    assert 60 <= Settings().lease_ttl_seconds <= 90


def test_a_vanished_devices_question_is_back_within_the_ttl(browser, tmp_path, monkeypatch):
    monkeypatch.setenv("ATIG_LEASE_TTL_SECONDS", str(TTL))
    with EmbeddedServer(tmp_path / "leases", ADMIN) as srv:
        admin = AtigClient(srv.url, ADMIN)
        m = admin.generate_map(10, 10, seed=2)
        job = admin.create_job(m["id"])
        gone, _ = open_context(browser)
        other, watch = open_context(browser)
        try:
            first = gone.new_page()
            first.goto(job["answer_url"])
            qid, _ = web.next_question(first, None)
            time.sleep(TTL + 1)  # an open page keeps its question past the TTL (renewed)
            holder, _ = web.lease_of(admin, job["id"], qid)
            assert holder and holder.endswith(first.evaluate(
                f"localStorage.getItem('atig.demonstrator.{job['id']}')"))

            # a second device waits, and says the question is held elsewhere, until when
            second = other.new_page()
            second.goto(job["answer_url"])
            held = second.wait_for_selector("#waiting-held:not([hidden])")
            text = held.inner_text()
            assert "One question is being answered on another device" in text and "until" in text

            # the first device vanishes (no network: no hand-back, no renewal)
            gone.set_offline(True)
            t0 = time.monotonic()
            second.wait_for_selector(f"#question[data-query-id='{qid}']:not([hidden])",
                                     timeout=(TTL + 8) * 1000)
            back = time.monotonic() - t0
            assert back < TTL + 4, back
            print(f"a vanished device's question was back after {back:.1f} s (TTL {TTL:.0f} s)")
            watch.check()
        finally:
            gone.close()
            other.close()
            admin.cancel(job["id"])
            admin.close()
