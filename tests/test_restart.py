"""`atig serve` killed with SIGKILL during task inference, during training and between
iterations, restarted on the same database: the job finishes as a clean run does."""

from __future__ import annotations

import time

import pytest
from service_helpers import BOTH_BACKENDS, ServeProcess, run_oracles, start_job, wait_finished
from sqlalchemy import create_engine, text

from client.api import AtigClient
from server.learning.dfa import DFA, load_task

pytestmark = pytest.mark.slow

PARAMS = {"max_steps": 60, "min_steps": 30}


def _run(db_url: str, token: str, kill_when=()) -> tuple[dict, list, list]:
    srv = ServeProcess(db_url, token)
    srv.start()
    kills = []
    try:
        admin, job = start_job(srv.url, token, params=PARAMS)
        _, threads = run_oracles(srv.url, job, "task1", retry_for=120.0)
        watcher = AtigClient(srv.url, token, retry_for=120.0)
        for name, cond in kill_when:
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline:
                j = watcher.job(job["id"])
                if cond(j):
                    break
                if j["status"] in ("succeeded", "failed", "cancelled"):
                    raise AssertionError(f"job ended before the kill {name!r}: {j['phase']}")
                time.sleep(0.05)
            srv.kill()
            kills.append((name, j["phase"], j["questions_answered"]))
            time.sleep(0.5)
            srv.start()
        final = wait_finished(watcher, job["id"], timeout=300)
        for t in threads:
            t.join(timeout=30)
        hyps = admin.hypotheses(job["id"])
    finally:
        srv.stop()
    return final, kills, hyps


@BOTH_BACKENDS
def test_sigkill_at_any_phase_loses_nothing_and_asks_nothing_twice(new_database, admin_token):
    clean, _, clean_hyps = _run(new_database(), admin_token)
    assert clean["status"] == "succeeded"
    assert clean["iteration"] >= 2, "task1 on this map takes two iterations; the test needs them"

    kill_when = [
        ("task inference", lambda j: j["questions_answered"] >= 5 and "task inference" in j["phase"]),
        ("training", lambda j: "training" in j["phase"] and j["iteration"] >= 1
         and (j["success_ratio"] or 0) > 0),
        ("between iterations", lambda j: j["iteration"] >= 2 and "training" not in j["phase"]),
    ]
    db_url = new_database()
    final, kills, hyps = _run(db_url, admin_token, kill_when)
    assert len(kills) == 3, kills
    assert final["status"] == "succeeded", final
    assert DFA.from_json(hyps[-1]["dfa"]).equivalent(load_task("task1"))
    assert final["questions_answered"] == clean["questions_answered"], (kills, final, clean)
    assert [h["dfa"] for h in hyps] == [h["dfa"] for h in clean_hyps]
    eng = create_engine(db_url)
    with eng.connect() as c:
        # (the actions as text: PostgreSQL's json type has no equality)
        dup = c.execute(text("SELECT COUNT(*) FROM (SELECT answer_id FROM demonstrations "
                             "GROUP BY answer_id, start_row, start_col, CAST(actions AS TEXT) "
                             "HAVING COUNT(*) > 1) AS d")).scalar()
        per_answer = c.execute(text("SELECT COUNT(*) FROM (SELECT query_id FROM answers "
                                    "GROUP BY query_id HAVING COUNT(*) > 1) AS a")).scalar()
        demos = c.execute(text("SELECT COUNT(*) FROM demonstrations")).scalar()
    eng.dispose()
    assert demos > 0  # the duplicate check looked at something
    assert dup == 0 and per_answer == 0
