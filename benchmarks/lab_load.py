"""A lab's load on PostgreSQL: many jobs waiting on people, demonstrators long-polling across
two web processes, two workers training whichever jobs have work.

A fresh PostgreSQL database, ``--webs`` `atig serve` processes that only serve and enqueue
(ATIG_EXECUTOR=procrastinate), ``--workers`` `atig worker` processes, ``--jobs`` task-1 jobs
created at once (they wait on people), and ``--demonstrators`` scripted demonstrators, each
serving ``--jobs-per-demonstrator`` jobs in turn (one after the other, each to its end or the
window's) through one web process (alternating), long-polling for a query, thinking 1-3 s
(``--think``) and answering, for ``--seconds``. Each job's own demonstrator token is used (one
per job: there are no per-person tokens). Rows:

- lease latency p50/p99: from a query's creation (as stored) to its lease (the demonstrator
  may be busy elsewhere meanwhile: it serves one job at a time), and the lease call itself
  (only calls for a query already open when the call began: a long poll that waited for a step
  measures the step);
- answer call p50/p99;
- web and database CPU (% of one core over the window), database connections in use (max and
  median of ``pg_stat_activity`` sampled each second), jobs finished per minute, duplicates
  (a query answered twice, or a job asking one word twice: must be 0), `/api/health` p99 under
  the load next to its p99 before the jobs started (the reference, same processes, same run).

Needs a PostgreSQL server the PG* variables name (a throwaway one:
``pg_virtualenv -v 15 -o max_connections=200 -- .venv/bin/python -m benchmarks.lab_load --json``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import random
import secrets
import statistics
import subprocess
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.jobs_throughput import (
    ATIG,
    _cpu_seconds,
    _database,
    _environment,
    _free_port,
    _health,
    _output,
    _postgres_cpu,
    _stop,
    _wait_registered,
    _wait_serving,
)
from client.api import FINISHED, AtigClient
from client.oracle import ScriptedOracle
from server.learning.dfa import load_task


def _pct(xs: list[float], q: float) -> float:
    return round(float(np.percentile(xs, q)), 1) if xs else float("nan")


class Demonstrator(threading.Thread):
    """Serves its jobs one after the other: long-poll, think, answer; records each call."""

    def __init__(self, url: str, jobs: list[dict], think: tuple[float, float], poll: float,
                 stop: threading.Event, seed: int) -> None:
        super().__init__(daemon=True)
        self.url, self.jobs, self.think, self.poll, self.stop = url, jobs, think, poll, stop
        self.rng = random.Random(seed)
        #: (query id, call start, call end) of each lease call that got a query (wall clock)
        self.leases: list[tuple[str, float, float]] = []
        self.answers: list[float] = []  # ms
        self.errors: list[str] = []

    def run(self) -> None:
        try:
            for job in self.jobs:
                self._serve(job)
                if self.stop.is_set():
                    return
        except Exception as exc:  # the run reports it and fails
            self.errors.append(f"{type(exc).__name__}: {exc}")

    def _serve(self, job: dict) -> None:
        client = AtigClient(self.url, job["demonstrator_token"], retry_for=60)
        oracle = ScriptedOracle(client, job["id"], load_task("task1"), seed=0)
        answer = client.answer

        def timed_answer(*args, **kw):
            t0 = time.perf_counter()
            try:
                return answer(*args, **kw)
            finally:
                self.answers.append((time.perf_counter() - t0) * 1000)

        client.answer = timed_answer  # type: ignore[method-assign]
        try:
            while not self.stop.is_set():
                t0 = time.time()
                lease = client.lease(job["id"], wait=self.poll)
                if lease is None:
                    if client.job(job["id"])["status"] in FINISHED:
                        return
                    continue
                self.leases.append((lease.id, t0, time.time()))
                self.stop.wait(self.rng.uniform(*self.think))
                if self.stop.is_set():
                    return
                oracle.answer_lease(lease)
        finally:
            client.close()


def _connections(db_url: str, stop: threading.Event, out: list[int]) -> None:
    from sqlalchemy import create_engine, text

    eng = create_engine(db_url, pool_size=1)
    try:
        with eng.connect() as c:
            while not stop.is_set():
                out.append(int(c.scalar(text(
                    "SELECT COUNT(*) FROM pg_stat_activity WHERE datname = current_database() "
                    "AND pid <> pg_backend_pid()"))))
                c.commit()
                stop.wait(1.0)
    finally:
        eng.dispose()


def _stored(db_url: str) -> dict:
    from sqlalchemy import create_engine, text

    eng = create_engine(db_url)
    try:
        with eng.connect() as c:
            created = {q: at for q, at in c.execute(text("SELECT id, created_at FROM queries"))}
            twice = c.scalar(text("SELECT COUNT(*) FROM (SELECT query_id FROM answers GROUP BY "
                                  "query_id HAVING COUNT(*) > 1) a"))
            same_word = c.scalar(text(
                "SELECT COUNT(*) FROM (SELECT job_id, kind, word::text FROM queries "
                "WHERE kind = 'membership' GROUP BY job_id, kind, word::text "
                "HAVING COUNT(*) > 1) q"))
            answers = c.scalar(text("SELECT COUNT(*) FROM answers"))
            return {"created": created, "duplicates": int(twice) + int(same_word),
                    "answers": int(answers)}
    finally:
        eng.dispose()


def run(args) -> dict:
    name, db_url = _database()
    token = secrets.token_urlsafe(16)
    env = _environment(db_url, token, "procrastinate")
    ports = [_free_port() for _ in range(args.webs)]
    urls = [f"http://127.0.0.1:{p}" for p in ports]
    procs = [subprocess.Popen([ATIG, "serve", "--port", str(p), "--log-level", "warning"],
                              env=env, stdout=_output(args.logs, f"serve-{i}"),
                              stderr=subprocess.STDOUT) for i, p in enumerate(ports)]
    try:
        for u in urls:
            _wait_serving(u, timeout=180)  # (a loaded machine: migrations take a while)
        procs += [subprocess.Popen([ATIG, "worker", "--name", f"w{i}", "--log-level", "warning"],
                                   env=env, stdout=_output(args.logs, f"worker-{i}"),
                                   stderr=subprocess.STDOUT) for i in range(args.workers)]
        _wait_registered(db_url, args.workers)
        idle: list[float] = []
        stop = threading.Event()
        probe = threading.Thread(target=_health, args=(urls[0], stop, 0.1, idle), daemon=True)
        probe.start()
        time.sleep(args.idle_seconds)
        stop.set()
        probe.join()

        admin = AtigClient(urls[0], token, retry_for=120)
        maps = [admin.generate_map(args.map_size, args.map_size, s)["id"]
                for s in range(min(args.jobs, 20))]
        jobs = [admin.create_job(maps[k % len(maps)], "atig-dirl", {"seed": k})
                for k in range(args.jobs)]
        per = args.jobs_per_demonstrator
        stop = threading.Event()
        busy: list[float] = []
        conns: list[int] = []
        watchers = [threading.Thread(target=_health, args=(urls[0], stop, 0.1, busy), daemon=True),
                    threading.Thread(target=_connections, args=(db_url, stop, conns), daemon=True)]
        people = [Demonstrator(urls[d % len(urls)], jobs[d * per:(d + 1) * per], args.think,
                               args.poll, stop, seed=d) for d in range(args.demonstrators)]
        cpu0 = [_cpu_seconds(p.pid) for p in procs], _postgres_cpu()
        t0 = time.time()
        for t in (*watchers, *people):
            t.start()
        stop.wait(args.seconds)
        stop.set()
        window = time.time() - t0
        cpu = ([_cpu_seconds(p.pid) - c for p, c in zip(procs, cpu0[0], strict=True)],
               _postgres_cpu() - cpu0[1])
        for t in (*watchers, *people):
            t.join(timeout=args.poll + 60)
        errors = [e for p in people for e in p.errors]
        if errors:
            raise RuntimeError(f"{len(errors)} demonstrator(s) failed: {errors[:3]}")
        stored = _stored(db_url)
        finished = [j for j in admin.jobs() if j["status"] in FINISHED]
        leases = [(q, a, b) for p in people for q, a, b in p.leases]

        def wall(at: dt.datetime) -> float:
            return at.replace(tzinfo=dt.UTC).timestamp()

        to_lease = [(b - wall(stored["created"][q])) * 1000 for q, _, b in leases
                    if q in stored["created"]]
        call = [(b - a) * 1000 for q, a, b in leases
                if q in stored["created"] and wall(stored["created"][q]) < a]
        answers = [ms for p in people for ms in p.answers]
        minutes = window / 60
        return {
            "window_s": round(window, 1), "jobs": args.jobs, "demonstrators": args.demonstrators,
            "webs": args.webs, "workers": args.workers, "leases": len(leases),
            "answers": len(answers),
            "open_to_lease_ms": {"p50": _pct(to_lease, 50), "p99": _pct(to_lease, 99)},
            "lease_call_ms": {"p50": _pct(call, 50), "p99": _pct(call, 99), "n": len(call)},
            "answer_call_ms": {"p50": _pct(answers, 50), "p99": _pct(answers, 99)},
            "cpu_percent": {"web": [round(100 * c / window, 1) for c in cpu[0][:args.webs]],
                            "workers": [round(100 * c / window, 1) for c in cpu[0][args.webs:]],
                            "postgres": round(100 * cpu[1] / window, 1)},
            "db_connections": {"max": max(conns, default=0),
                               "median": statistics.median(conns) if conns else 0},
            "jobs_finished": len(finished),
            "jobs_finished_per_minute": round(len(finished) / minutes, 2),
            "duplicates": stored["duplicates"],
            "health_p99_ms": _pct(busy, 99), "health_idle_p99_ms": _pct(idle, 99),
        }
    finally:
        _stop(procs, name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="the load's window")
    ap.add_argument("--jobs", type=int, default=200)
    ap.add_argument("--demonstrators", type=int, default=50)
    ap.add_argument("--jobs-per-demonstrator", type=int, default=4)
    ap.add_argument("--webs", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--think", type=float, nargs=2, default=[1.0, 3.0], metavar=("MIN", "MAX"))
    ap.add_argument("--poll", type=float, default=10.0, help="a lease's long poll (s)")
    ap.add_argument("--map-size", type=int, default=16)
    ap.add_argument("--idle-seconds", type=float, default=10.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--logs", type=Path, help="write each process's output to a file here")
    args = ap.parse_args(argv)
    if args.demonstrators * args.jobs_per_demonstrator > args.jobs:
        ap.error("--demonstrators x --jobs-per-demonstrator is more than --jobs")
    if args.logs:
        args.logs.mkdir(parents=True, exist_ok=True)
    row = run(args)
    print(json.dumps(row) if args.json else json.dumps(row, indent=2))
    return 0 if row["duplicates"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
