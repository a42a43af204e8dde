"""`atig serve` killed with SIGKILL during task inference, during training and between
iterations, restarted on the same database: the job finishes as a clean run does."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
from service_helpers import run_oracles, start_job, wait_finished
from sqlalchemy import create_engine, text

from client.api import AtigClient
from client.embedded import free_port
from server.learning.dfa import DFA, load_task

ATIG = str(Path(sys.executable).with_name("atig"))
PARAMS = {"max_steps": 60, "min_steps": 30}


class Server:
    def __init__(self, db_url: str, token: str) -> None:
        self.db_url, self.token = db_url, token
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        env = {**os.environ, "ATIG_ADMIN_TOKEN": self.token}
        self.proc = subprocess.Popen([ATIG, "serve", "--port", str(self.port), "--database-url",
                                      self.db_url, "--log-level", "warning"], env=env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.url}/api/health", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError("server did not start")

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=30)


def _run(tmp: Path, token: str, kill_when=()) -> tuple[dict, list, str]:
    tmp.mkdir(parents=True, exist_ok=True)
    db_url = f"sqlite:///{tmp / 'atig.db'}"
    srv = Server(db_url, token)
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
    return final, kills, db_url, hyps


def test_sigkill_at_any_phase_loses_nothing_and_asks_nothing_twice(tmp_path, admin_token):
    clean, _, _, clean_hyps = _run(tmp_path / "clean", admin_token)
    assert clean["status"] == "succeeded"
    assert clean["iteration"] >= 2, "task1 on this map takes two iterations; the test needs them"

    kill_when = [
        ("task inference", lambda j: j["questions_answered"] >= 5 and "task inference" in j["phase"]),
        ("training", lambda j: "training" in j["phase"] and j["iteration"] >= 1
         and (j["success_ratio"] or 0) > 0),
        ("between iterations", lambda j: j["iteration"] >= 2 and "training" not in j["phase"]),
    ]
    final, kills, db_url, hyps = _run(tmp_path / "killed", admin_token, kill_when)
    assert len(kills) == 3, kills
    assert final["status"] == "succeeded", final
    assert DFA.from_json(hyps[-1]["dfa"]).equivalent(load_task("task1"))
    assert final["questions_answered"] == clean["questions_answered"], (kills, final, clean)
    assert [h["dfa"] for h in hyps] == [h["dfa"] for h in clean_hyps]
    eng = create_engine(db_url)
    with eng.connect() as c:
        dup = c.execute(text("SELECT COUNT(*) FROM (SELECT answer_id, start_row, start_col, "
                             "actions, COUNT(*) n FROM demonstrations GROUP BY answer_id, "
                             "start_row, start_col, actions HAVING n > 1)")).scalar()
        per_answer = c.execute(text("SELECT COUNT(*) FROM (SELECT query_id, COUNT(*) n FROM "
                                    "answers GROUP BY query_id HAVING n > 1)")).scalar()
    assert dup == 0 and per_answer == 0
