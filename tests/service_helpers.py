"""Helpers for tests that drive a real server over HTTP."""

from __future__ import annotations

import threading
import time

from client.api import AtigClient
from client.oracle import FINISHED, ScriptedOracle
from server.learning.dfa import load_task

FAST = {"max_steps": 40, "min_steps": 20, "demonstrations_per_word": 5, "seed": 0}


def start_job(url: str, admin_token: str, map_seed: int = 0, params: dict | None = None,
              size: int = 16) -> tuple[AtigClient, dict]:
    admin = AtigClient(url, admin_token)
    m = admin.generate_map(size, size, map_seed)
    job = admin.create_job(m["id"], "atig-dirl", {**FAST, **(params or {})})
    return admin, job


def wait_finished(admin: AtigClient, job_id: str, timeout: float = 300.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        j = admin.job(job_id)
        if j["status"] in FINISHED:
            return j
        time.sleep(0.2)
    raise TimeoutError(f"job {job_id} did not finish: {admin.job(job_id)}")


def run_oracles(url: str, job: dict, task: str, n: int = 1, retry_for: float = 60.0
                ) -> tuple[list[ScriptedOracle], list[threading.Thread]]:
    oracles, threads = [], []
    for i in range(n):
        client = AtigClient(url, job["demonstrator_token"], retry_for=retry_for,
                            demonstrator=f"oracle-{i}")
        o = ScriptedOracle(client, job["id"], load_task(task), seed=0)
        t = threading.Thread(target=o.run, kwargs={"poll": 0.5}, daemon=True)
        t.start()
        oracles.append(o)
        threads.append(t)
    return oracles, threads
