"""Named links from the job page: with the admin token it issues a link per person, lists the
names, and issues one again (the old link stops working, the new one opens the job); what each
person gives is counted as theirs. Chromium and the fixtures as in test_web.py."""

from __future__ import annotations

import pytest
import test_web as web
from test_web import ADMIN, open_context

from client.api import AtigClient
from client.oracle import ScriptedOracle
from server.learning.dfa import load_task

pytestmark = pytest.mark.browser
browser, server, client, world_map = web.browser, web.server, web.client, web.world_map


def test_the_job_page_issues_a_named_link_and_issues_it_again(client, browser, world_map, monkeypatch):
    job = client.create_job(world_map["id"], params=web.PARAMS)
    context, watch = open_context(browser)
    watch.allow(r"HTTP 401|status of 401")  # the revoked link, refused on purpose
    try:
        page = context.new_page()
        page.goto(f"{client.http.base_url}/jobs/{job['id']}#token={ADMIN}")
        page.wait_for_selector("#named:not([hidden])")
        page.fill("#named-name", "Ada")
        page.press("#named-name", "Enter")
        page.wait_for_selector("#named-list li[data-name='Ada']")
        first = page.locator("#link-url").input_value()
        assert f"/answer/{job['id']}#token={job['id']}." in first
        assert "Ada" in page.inner_text("#link-known")
        page.fill("#named-name", "Bo")
        page.click("#named-form button")
        page.wait_for_selector("#named-list li[data-name='Bo']")
        # the link can't be shown again (only its digest is kept): a new one is issued instead
        page.click("#named-list li[data-name='Ada'] button")
        page.wait_for_function(
            "u => document.getElementById('link-url').value !== u && "
            "document.getElementById('link-known').textContent.includes('Ada')", arg=first)
        second = page.locator("#link-url").input_value()
        assert second != first and page.locator("#named-list li").count() == 2

        old = context.new_page()
        old.goto(first)
        old.wait_for_selector("#auth-card:not([hidden])")
        assert "does not open this job" in old.inner_text("#auth-card")
        fresh = context.new_page()
        fresh.goto(second)
        fresh.wait_for_selector("#question:not([hidden])")
        holder, _ = web.lease_of(client, job["id"], fresh.locator("#question").get_attribute("data-query-id"))
        assert holder.startswith(f"job:{job['id']}~Ada/")
        # what Ada gives is counted as hers on the job page: a demonstration, its confirmation
        fresh.close()  # the closed tab hands its question back
        ada = AtigClient(str(client.http.base_url), second.split("#token=", 1)[1])
        oracle = ScriptedOracle(ada, job["id"], load_task("task1"), seed=1)
        assert oracle.answer_one(wait=30) and oracle.answer_one(wait=30)
        page.wait_for_selector("#named-list li[data-name='Ada'] .person-counts:has-text("
                               "'2 answers, 1 demonstration')", timeout=30_000)
        assert "no answers yet" in page.inner_text("#named-list li[data-name='Bo']")
        watch.check()
    finally:
        context.close()
        client.cancel(job["id"])


def test_the_job_page_says_when_a_word_waits_for_another_person(client, browser, world_map):
    job = client.create_job(world_map["id"], params={**web.PARAMS, "min_demonstrators": 2})
    context, watch = open_context(browser)
    try:
        creator = AtigClient(str(client.http.base_url), job["demonstrator_token"])
        oracle = ScriptedOracle(creator, job["id"], load_task("task1"), seed=1)
        assert oracle.answer_one(wait=30)  # the demonstration: its word needs a second person
        page = context.new_page()
        page.goto(f"{client.http.base_url}/jobs/{job['id']}#token={ADMIN}")
        page.wait_for_selector("#st-others:not([hidden]):has-text(\"another person's answer\")",
                               timeout=30_000)
        assert "2 different people" in page.inner_text("#st-others")
        assert [q["waits_for_another"] for q in client.queries(job["id"])
                if q["status"] == "open"] == [True]
        watch.check()
    finally:
        context.close()
        client.cancel(job["id"])
