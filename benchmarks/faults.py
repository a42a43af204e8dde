"""Faults over one job's life on PostgreSQL: a clean run, then the same job under faults.

Both runs: a fresh database, one `atig serve` (ATIG_EXECUTOR=procrastinate), two `atig
worker` (heartbeat 0.5 s, taken for dead after 3 s, sweep every 1 s: the test suite's fast
fail-over, so that a stall is noticed within the job's life), one task-1 job on a 16x16 map
answered by a scripted demonstrator over HTTP. The faulty run alternates, from the job's
first step to its end, ``--cycles`` times each: SIGSTOP of the worker that runs the job's step
for ``--stall`` seconds (past the 3 s, so the other worker takes the step over), then
SIGCONT; and ``pg_terminate_backend`` of every client backend every 50 ms for 1 s.

Reported per run: the job's status and seconds, answers and queries (and any query asked
twice or answered twice), hypotheses stored per iteration (more than one: stored twice),
training progress going backwards after a stalled worker woke, the faults injected, what
the workers' logs say of them; and whether the faulty run's final DFA is the clean run's.

Needs a PostgreSQL server the PG* variables name (a throwaway one:
``pg_virtualenv -v 15 -o fsync=off -- .venv/bin/python -m benchmarks.faults --json``).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchmarks.jobs_throughput import _database, _drop, _free_port, _wait_registered
from client.api import FINISHED, AtigClient
from client.oracle import ScriptedOracle
from server.learning.dfa import DFA, load_task

ATIG = str(Path(sys.executable).with_name("atig"))
FAILOVER = {"ATIG_WORKER_HEARTBEAT_SECONDS": "0.5", "ATIG_WORKER_STALLED_SECONDS": "3",
            "ATIG_WORKER_SWEEP_SECONDS": "1"}
PARAMS = {"max_steps": 60, "min_steps": 30, "demonstrations_per_word": 5, "seed": 0}
JOB_TIMEOUT_S = 900


def query_rows(db_url: str, sql: str, **params) -> list:
    """The rows of one statement, in its own committed transaction."""
    from sqlalchemy import create_engine, text

    eng = create_engine(db_url)
    try:
        with eng.begin() as c:
            return list(c.execute(text(sql), params))
    finally:
        eng.dispose()


def terminate_backends(db_url: str, seconds: float, every: float = 0.05) -> int:
    """pg_terminate_backend on every client backend of the database (but this one), every
    ``every`` seconds for ``seconds``; how many were terminated."""
    import psycopg

    from server.jobs.queue import libpq_url

    killed = 0
    with psycopg.connect(libpq_url(db_url), autocommit=True) as c:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            killed += c.execute(
                "SELECT COUNT(*) FILTER (WHERE pg_terminate_backend(pid)) FROM pg_stat_activity "
                "WHERE datname = current_database() AND pid <> pg_backend_pid() "
                "AND backend_type = 'client backend'").fetchone()[0]
            time.sleep(every)
    return killed


class Faults(threading.Thread):
    """Alternates worker stalls and backend storms until each was done ``cycles`` times or
    ``done`` is set; records when each stalled worker woke (the highest event id then)."""

    def __init__(self, db_url: str, workers: dict[str, subprocess.Popen], cycles: int,
                 stall: float, pause: float, done: threading.Event) -> None:
        super().__init__(daemon=True)
        self.db_url, self.workers, self.cycles = db_url, workers, cycles
        self.stall, self.pause, self.done = stall, pause, done
        self.stalls = self.storms = self.terminated = 0
        self.woke_at: list[int] = []

    def _holder(self) -> subprocess.Popen:
        rows = query_rows(self.db_url, "SELECT p.worker_id FROM procrastinate_jobs p WHERE "
                    "p.status = 'doing' AND p.task_name = 'atig.advance_job'")
        ids = sorted(r[0] for r in query_rows(self.db_url, "SELECT id FROM procrastinate_workers"))
        # workers register in start order: w1 first (a worker that restarted would not)
        names = sorted(self.workers)
        if rows and rows[0][0] in ids and len(ids) == len(names):
            return self.workers[names[ids.index(rows[0][0])]]
        return self.workers[names[self.stalls % len(names)]]

    def run(self) -> None:
        while not self.done.is_set() and (self.stalls < self.cycles or self.storms < self.cycles):
            if self.stalls <= self.storms and self.stalls < self.cycles:
                proc = self._holder()
                proc.send_signal(signal.SIGSTOP)
                self.done.wait(self.stall)
                self.woke_at.append(query_rows(self.db_url, "SELECT COALESCE(MAX(id), 0) FROM "
                                         "job_events")[0][0])
                proc.send_signal(signal.SIGCONT)
                self.stalls += 1
            else:
                self.terminated += terminate_backends(self.db_url, 1.0)
                self.storms += 1
            self.done.wait(self.pause)


def _backwards(db_url: str, job_id: str, after: int) -> int:
    """Progress events stored after event id ``after`` whose step is not past the previous
    one of the same iteration (two writers of one training)."""
    last: dict[int, int] = {}
    n = 0
    for (data,) in query_rows(db_url, "SELECT data FROM job_events WHERE job_id = :j AND kind = "
                        "'progress' AND id > :a ORDER BY id", j=job_id, a=after):
        d = data if isinstance(data, dict) else json.loads(data)
        if d["step"] <= last.get(d["iteration"], -1):
            n += 1
        last[d["iteration"]] = d["step"]
    return n


def run(faulty: bool, cycles: int, stall: float, pause: float, logs: Path) -> dict:
    name, db_url = _database()
    token = secrets.token_urlsafe(16)
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "ATIG_DATABASE_URL": db_url, "ATIG_EXECUTOR": "procrastinate",
           "ATIG_ADMIN_TOKEN": token, "OMP_NUM_THREADS": "1", **FAILOVER}
    tag = "faulty" if faulty else "clean"
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs["serve"] = subprocess.Popen(
            [ATIG, "serve", "--port", str(port), "--log-level", "warning"], env=env,
            stdout=open(logs / f"{tag}-serve.log", "wb"), stderr=subprocess.STDOUT)  # noqa: SIM115
        for w in ("w1", "w2"):
            procs[w] = subprocess.Popen([ATIG, "worker", "--name", f"{tag}-{w}"], env=env,
                                        stdout=open(logs / f"{tag}-{w}.log", "wb"),  # noqa: SIM115
                                        stderr=subprocess.STDOUT)
            _wait_registered(db_url, 1 if w == "w1" else 2)
        admin = AtigClient(url, token, retry_for=120.0)
        m = admin.generate_map(16, 16, 0)
        t0 = time.monotonic()
        job = admin.create_job(m["id"], "atig-dirl", PARAMS)
        demo = AtigClient(url, job["demonstrator_token"], retry_for=120.0, demonstrator="oracle")
        oracle = ScriptedOracle(demo, job["id"], load_task("task1"), seed=0)
        answering = threading.Thread(target=oracle.run, kwargs={"poll": 0.5}, daemon=True)
        answering.start()
        done = threading.Event()
        faults = Faults(db_url, {w: procs[w] for w in ("w1", "w2")}, cycles, stall, pause, done)
        if faulty:
            faults.start()
        while (j := admin.job(job["id"]))["status"] not in FINISHED:
            if time.monotonic() - t0 > JOB_TIMEOUT_S:
                break
            time.sleep(0.2)
        seconds = time.monotonic() - t0
        done.set()
        if faulty:
            faults.join(timeout=60)
        answering.join(timeout=30)
        hyps = admin.hypotheses(job["id"])
        twice = query_rows(db_url, "SELECT COUNT(*) FROM (SELECT query_id FROM answers GROUP BY "
                     "query_id HAVING COUNT(*) > 1) a")[0][0]
        same_key = query_rows(db_url, "SELECT COUNT(*) FROM (SELECT key FROM queries GROUP BY key "
                        "HAVING COUNT(*) > 1) q")[0][0]
        answers = query_rows(db_url, "SELECT COUNT(*) FROM answers")[0][0]
        queries = query_rows(db_url, "SELECT COUNT(*) FROM queries")[0][0]
        workers_alive = [w for w in ("w1", "w2") if procs[w].poll() is None]
        backwards = sum(_backwards(db_url, job["id"], after) for after in faults.woke_at)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        _drop(name)
    worker_logs = "".join((logs / f"{tag}-{w}.log").read_text(errors="replace")
                          for w in ("w1", "w2"))
    return {
        "run": tag, "status": j["status"], "error": j.get("error"), "seconds": round(seconds, 1),
        "answers": answers, "oracle_answers": oracle.answered, "queries": queries,
        "queries_asked_twice": same_key, "queries_answered_twice": twice,
        "hypotheses": len(hyps), "hypotheses_stored_twice": len(hyps) - len(
            {h["iteration"] for h in hyps}),
        "progress_backwards_after_wake": backwards,
        "stalls": faults.stalls, "storms": faults.storms,
        "backends_terminated": faults.terminated,
        "steps_superseded": worker_logs.count("took it over while this one stalled"),
        "steps_retried_on_database_errors": worker_logs.count("the database failed during"),
        "workers_alive_at_end": len(workers_alive),
        "dfa": hyps[-1]["dfa"] if hyps else None,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=10, help="stalls, and backend storms (each)")
    ap.add_argument("--stall", type=float, default=5.0, help="seconds a worker stays stopped")
    ap.add_argument("--pause", type=float, default=2.0, help="seconds between two faults")
    ap.add_argument("--logs", type=Path, default=None, help="keep the processes' logs here")
    ap.add_argument("--json", action="store_true", help="rows as JSON lines")
    args = ap.parse_args(argv)
    logs = args.logs or Path(tempfile.mkdtemp(prefix="atig-faults-"))
    logs.mkdir(parents=True, exist_ok=True)
    rows = [run(False, args.cycles, args.stall, args.pause, logs),
            run(True, args.cycles, args.stall, args.pause, logs)]
    clean, faulty = rows
    same = (clean["dfa"] is not None and faulty["dfa"] is not None and
            DFA.from_json(clean["dfa"]).equivalent(DFA.from_json(faulty["dfa"])))
    for r in rows:
        r.pop("dfa")
        r["same_dfa_as_clean"] = same if r is faulty else None
        print(json.dumps(r) if args.json else "  ".join(f"{k}={v}" for k, v in r.items()))
    ok = (faulty["status"] == clean["status"] == "succeeded" and same
          and faulty["queries_asked_twice"] == faulty["queries_answered_twice"] == 0
          and faulty["hypotheses_stored_twice"] == 0 and faulty["answers"] == faulty["oracle_answers"]
          and faulty["stalls"] == faulty["storms"] == args.cycles)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
