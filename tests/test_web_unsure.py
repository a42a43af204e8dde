""""Not sure" on the answer page: the question is handed on (anyone else may take it at
once), the page says so while it waits, and the same page gets it back only after the hold.
Chromium as in test_web.py."""

from __future__ import annotations

import time

import pytest
import test_web as web
from test_web import ADMIN, open_context

from client.api import AtigClient
from client.embedded import EmbeddedServer

pytestmark = pytest.mark.browser
browser = web.browser
HOLD = 4.0


def test_not_sure_hands_the_question_on_for_a_while(browser, tmp_path, monkeypatch):
    monkeypatch.setenv("ATIG_UNSURE_HOLD_SECONDS", str(HOLD))
    with EmbeddedServer(tmp_path / "unsure", ADMIN) as srv:
        admin = AtigClient(srv.url, ADMIN)
        job = admin.create_job(admin.generate_map(10, 10, seed=2)["id"])
        other = AtigClient(srv.url, job["demonstrator_token"], demonstrator="someone-else")
        context, watch = open_context(browser)
        try:
            page = context.new_page()
            page.goto(job["answer_url"])
            qid, _ = web.next_question(page, None)
            page.click("#btn-unsure")
            t0 = time.monotonic()
            page.wait_for_selector("#waiting-card:not([hidden])")
            web.wait_until(lambda: web.lease_of(admin, job["id"], qid)[0] is None)
            page.wait_for_selector("#waiting-held:has-text('You handed on question 1')")
            assert "Handed on (not sure)" in page.inner_text("#log")
            # someone else may take it at once, and hand it back
            taken = other.lease(job["id"])
            assert taken is not None and taken.id == qid
            assert other.http.post(f"/api/queries/{qid}/release",
                                   json={"demonstrator": "someone-else"}).status_code == 204
            # not this page's again until the hold is over; then it is
            time.sleep(max(0.0, HOLD - 1.5 - (time.monotonic() - t0)))
            assert page.locator("#question").is_hidden()
            page.wait_for_selector(f"#question[data-query-id='{qid}']:not([hidden])", timeout=20_000)
            assert time.monotonic() - t0 >= HOLD
            watch.check()
        finally:
            context.close()
            admin.cancel(job["id"])
            admin.close()
