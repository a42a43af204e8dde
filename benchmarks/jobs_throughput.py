"""Scale-out: concurrent task-1 jobs on PostgreSQL, one worker against two.

For each worker count: a fresh PostgreSQL database, one `atig serve` that only serves and
enqueues (ATIG_EXECUTOR=procrastinate), that many `atig worker` processes, and ``--jobs``
task-1 jobs (each on its own 16x16 map, service defaults) answered at once by scripted
demonstrators over HTTP. Reported per row: the seconds from the first job created to the
moment the last one ended (as stored), and the p99 of `/api/health` while the jobs ran next
to its p99 before they started (the reference, same processes, same run).

``--same-job``: one task-1 job (the same map, seeds and demonstrator) trained once by a web
process's in-process executor and once by one worker, each on a fresh database of the same
server, back to back; the row is the seconds its training runs took in each (from the stored
rows: a run starts with its "training" status event and ends with its last checkpoint) and
their ratio (the worker's over the in-process one's).

The processes get no ``OMP_NUM_THREADS``: each applies ``ATIG_TORCH_THREADS`` itself
(``server/threads.py``), as a deployment's do.

Needs a PostgreSQL server the PG* variables name (a throwaway one:
``pg_virtualenv -v 15 -- .venv/bin/python -m benchmarks.jobs_throughput --json``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import secrets
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from client.api import FINISHED, AtigClient
from client.oracle import ScriptedOracle
from server.learning.dfa import load_task

ATIG = str(Path(sys.executable).with_name("atig"))
#: how long a row's jobs may take before the row counts as failed
JOBS_TIMEOUT_S = 900


def _database() -> tuple[str, str]:
    """A fresh database on the server the PG* variables name: (its name, SQLAlchemy URL)."""
    import psycopg
    from sqlalchemy.engine import URL

    name = f"atig_bench_{secrets.token_hex(4)}"
    with psycopg.connect(dbname=os.environ.get("PGDATABASE") or "postgres", autocommit=True) as c:
        c.execute(f'CREATE DATABASE "{name}"')
    host = os.environ.get("PGHOST", "localhost")
    port = os.environ.get("PGPORT")
    user, password = os.environ.get("PGUSER"), os.environ.get("PGPASSWORD")
    if host.startswith("/"):
        url = URL.create("postgresql+psycopg", user, password, None, None, name,
                         {"host": host, **({"port": port} if port else {})})
    else:
        url = URL.create("postgresql+psycopg", user, password, host, int(port) if port else None, name)
    return name, url.render_as_string(hide_password=False)


def _drop(name: str) -> None:
    import psycopg

    with psycopg.connect(dbname=os.environ.get("PGDATABASE") or "postgres", autocommit=True) as c:
        c.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _stop(procs: list[subprocess.Popen], name: str) -> None:
    """Stop the run's processes (the last started first) and drop its database ``name``."""
    for p in reversed(procs):
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
    _drop(name)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _health(url: str, stop: threading.Event, interval: float, out: list[float]) -> None:
    with httpx.Client(base_url=url, timeout=10) as http:
        while not stop.is_set():
            t0 = time.perf_counter()
            http.get("/api/health").raise_for_status()
            out.append((time.perf_counter() - t0) * 1000)
            stop.wait(interval)


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process (and its reaped children), from /proc."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return sum(int(x) for x in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def _postgres_cpu() -> float:
    total = 0.0
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/comm") as f:
                    if f.read().strip() in ("postgres", "postmaster"):
                        total += _cpu_seconds(int(d))
            except OSError:
                pass
    return total


def _wait_registered(db_url: str, workers: int, timeout: float = 120.0) -> None:
    """Until ``workers`` workers have registered with the queue (and settled for a second)."""
    from sqlalchemy import create_engine, text

    eng = create_engine(db_url)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with eng.connect() as c:
                if c.scalar(text("SELECT to_regclass('procrastinate_workers')")) is not None and \
                        c.scalar(text("SELECT COUNT(*) FROM procrastinate_workers")) >= workers:
                    time.sleep(1.0)
                    return
            time.sleep(0.2)
        raise RuntimeError(f"{workers} workers did not start within {timeout:.0f} s")
    finally:
        eng.dispose()


def _p99(xs: list[float]) -> float:
    return round(float(np.percentile(xs, 99)), 2) if xs else float("nan")


def _output(logs: Path | None, name: str):
    return open(logs / f"{name}.log", "ab") if logs else subprocess.DEVNULL


def _environment(db_url: str, token: str, executor: str) -> dict[str, str]:
    """The processes' environment: no ``OMP_NUM_THREADS`` (they decide their threads)."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    return {**env, "ATIG_DATABASE_URL": db_url, "ATIG_EXECUTOR": executor,
            "ATIG_ADMIN_TOKEN": token}


def _wait_serving(url: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(f"{url}/api/health", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError("atig serve did not start")
        time.sleep(0.2)


def run_row(workers: int, jobs: int, idle_s: float, interval: float,
            logs: Path | None = None) -> dict:
    name, db_url = _database()
    token = secrets.token_urlsafe(16)
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = _environment(db_url, token, "procrastinate")
    procs = [subprocess.Popen([ATIG, "serve", "--port", str(port), "--log-level", "warning"],
                              env=env, stdout=_output(logs, f"serve-{workers}"),
                              stderr=subprocess.STDOUT)]
    try:
        _wait_serving(url)
        procs += [subprocess.Popen([ATIG, "worker", "--name", f"w{i}", "--log-level",
                                    "info" if logs else "warning"], env=env,
                                   stdout=_output(logs, f"worker-{workers}-{i}"),
                                   stderr=subprocess.STDOUT)
                  for i in range(workers)]
        _wait_registered(db_url, workers)  # the idle reference starts once they all run
        idle: list[float] = []
        stop = threading.Event()
        t = threading.Thread(target=_health, args=(url, stop, interval, idle), daemon=True)
        t.start()
        time.sleep(idle_s)
        stop.set()
        t.join()

        admin = AtigClient(url, token, retry_for=120)
        maps = [admin.generate_map(16, 16, seed)["id"] for seed in range(jobs)]
        busy: list[float] = []
        stop = threading.Event()
        watch = threading.Thread(target=_health, args=(url, stop, interval, busy), daemon=True)
        cpu0 = [_cpu_seconds(p.pid) for p in procs], _cpu_seconds(os.getpid()), _postgres_cpu()
        t0 = dt.datetime.now(dt.UTC)
        created = [admin.create_job(m, "atig-dirl", {"seed": k}) for k, m in enumerate(maps)]
        watch.start()
        oracles = []
        for job in created:
            client = AtigClient(url, job["demonstrator_token"], retry_for=120)
            o = ScriptedOracle(client, job["id"], load_task("task1"), seed=0)
            th = threading.Thread(target=o.run, daemon=True)  # the client's own long poll
            th.start()
            oracles.append(th)
        # each demonstrator returns once its job has ended (the watcher adds no load)
        deadline = time.monotonic() + JOBS_TIMEOUT_S
        for th in oracles:
            th.join(timeout=max(deadline - time.monotonic(), 0.0))
        cpu = ([round(_cpu_seconds(p.pid) - c, 1) for p, c in zip(procs, cpu0[0], strict=True)],
               round(_cpu_seconds(os.getpid()) - cpu0[1], 1), round(_postgres_cpu() - cpu0[2], 1))
        stop.set()
        watch.join()
        ids = {j["id"] for j in created}
        listing = [j for j in admin.jobs() if j["id"] in ids]
        statuses = {j["id"]: j["status"] for j in listing if j["status"] in FINISHED}
        if len(statuses) < len(ids):
            raise RuntimeError(f"{len(ids) - len(statuses)} of {len(ids)} jobs did not end "
                               f"within {JOBS_TIMEOUT_S} s (a demonstrator failed?)")
        answers = sum(j["questions_answered"] for j in listing)
        # the stored moment the last job ended (its last update), on the same clock as t0
        ended = max(dt.datetime.fromisoformat(j["updated_at"]) for j in listing)
        seconds = (ended.astimezone(dt.UTC) - t0).total_seconds()
        return {"workers": workers, "jobs": jobs, "seconds": round(seconds, 1),
                "succeeded": sum(s == "succeeded" for s in statuses.values()),
                # how many answers the jobs took: the web tier's and the database's work
                # grows with it (it varies a little from run to run)
                "answers": answers,
                "health_p99_ms": _p99(busy), "health_idle_p99_ms": _p99(idle),
                # CPU seconds while the jobs ran: where the machine's time went
                "cpu_s": {"web": cpu[0][0], "workers": cpu[0][1:], "demonstrators": cpu[1],
                          "postgres": cpu[2]}}
    finally:
        _stop(procs, name)


def training_seconds(db_url: str, job_id: str) -> dict[int, float]:
    """Per iteration, the seconds its training run took, as stored: from the job's "training
    (iteration k)" status event to the last checkpoint of iteration k's model."""
    from sqlalchemy import create_engine, select

    from server.db.models import JobEvent, ModelRow

    eng = create_engine(db_url)
    try:
        with eng.connect() as c:
            started: dict[int, dt.datetime] = {}
            for at, data in c.execute(select(JobEvent.created_at, JobEvent.data).where(
                    JobEvent.job_id == job_id, JobEvent.kind == "status")
                    .order_by(JobEvent.id)):
                stage = data.get("stage") or {}
                if stage.get("doing") == "training" and stage.get("iteration") is not None:
                    started.setdefault(int(stage["iteration"]), at)
            ended = dict(c.execute(select(ModelRow.iteration, ModelRow.updated_at).where(
                ModelRow.job_id == job_id, ModelRow.done.is_(True))).all())
    finally:
        eng.dispose()
    return {k: round((ended[k] - t).total_seconds(), 2) for k, t in sorted(started.items())
            if k in ended}


def same_job_row(mode: str, logs: Path | None = None) -> dict:
    """One task-1 job on a fresh database, trained in-process (``mode`` ``inprocess``) or by
    one worker (``worker``): its training runs' seconds, per iteration and in all."""
    name, db_url = _database()
    token = secrets.token_urlsafe(16)
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = _environment(db_url, token, "inprocess" if mode == "inprocess" else "procrastinate")
    procs = [subprocess.Popen([ATIG, "serve", "--port", str(port), "--log-level", "warning"],
                              env=env, stdout=_output(logs, f"same-job-serve-{mode}"),
                              stderr=subprocess.STDOUT)]
    try:
        _wait_serving(url)
        if mode == "worker":
            procs.append(subprocess.Popen([ATIG, "worker", "--name", "w0"], env=env,
                                          stdout=_output(logs, "same-job-worker"),
                                          stderr=subprocess.STDOUT))
            _wait_registered(db_url, 1)
        admin = AtigClient(url, token, retry_for=120)
        job = admin.create_job(admin.generate_map(16, 16, 0)["id"], "atig-dirl", {"seed": 0})
        t0 = time.monotonic()
        oracle = ScriptedOracle(AtigClient(url, job["demonstrator_token"], retry_for=120),
                                job["id"], load_task("task1"), seed=0)
        status = oracle.run()
        seconds = time.monotonic() - t0
        per_iteration = training_seconds(db_url, job["id"])
        return {"mode": mode, "status": status, "job_seconds": round(seconds, 1),
                "training_s": per_iteration, "training_total_s": round(sum(per_iteration.values()), 2)}
    finally:
        _stop(procs, name)


def same_job(rounds: int, logs: Path | None, as_json: bool) -> int:
    """The ``--same-job`` rows, alternating which mode goes first, and their ratios."""
    ratios = []
    for r in range(rounds):
        modes = ("inprocess", "worker") if r % 2 == 0 else ("worker", "inprocess")
        rows = {m: {"round": r + 1, **same_job_row(m, logs)} for m in modes}
        ratio = round(rows["worker"]["training_total_s"] / rows["inprocess"]["training_total_s"], 2)
        ratios.append(ratio)
        for m in modes:
            print(json.dumps(rows[m]) if as_json else
                  f"round {r + 1} {m:>9}: training {rows[m]['training_total_s']:.2f} s "
                  f"({rows[m]['training_s']}), whole job {rows[m]['job_seconds']} s", flush=True)
        print(json.dumps({"round": r + 1, "worker_over_inprocess": ratio}) if as_json else
              f"round {r + 1}: a worker's training over the in-process one's: {ratio}x",
              flush=True)
    return 0 if all(x <= 1.3 for x in ratios) else 1


def _cpu_total(row: dict) -> float:
    c = row["cpu_s"]
    return c["web"] + sum(c["workers"]) + c["demonstrators"] + c["postgres"]


def _speed_ups(rows: list[dict]) -> tuple[list[float], list[float]]:
    """Per round: the one-worker row's seconds over each other row's (rows of one round ran
    back to back, so a machine that got slower or faster in between skews them least), and
    the most that row could have reached: its run can't end before the machine's cores have
    done all of its CPU work (every process's, the web tier's and the database's too)."""
    cores = os.cpu_count() or 1
    ups, bounds = [], []
    for r in sorted({row["round"] for row in rows}):
        this = {row["workers"]: row for row in rows if row["round"] == r}
        if 1 not in this:
            continue
        for w, row in sorted(this.items()):
            if w != 1:
                ups.append(round(this[1]["seconds"] / row["seconds"], 2))
                floor = _cpu_total(row) / cores
                bounds.append(round(this[1]["seconds"] / floor, 2))
    return ups, bounds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--jobs", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=1,
                    help="measure every worker count this many times (the order turns round "
                         "each time); the speed-up is the median over rounds")
    ap.add_argument("--idle-seconds", type=float, default=10.0,
                    help="how long the idle reference is measured")
    ap.add_argument("--interval", type=float, default=0.1, help="seconds between health probes")
    ap.add_argument("--json", action="store_true", help="rows as JSON lines")
    ap.add_argument("--logs", type=Path, help="write each process's output to a file here")
    ap.add_argument("--same-job", action="store_true",
                    help="one job trained in-process and by a worker (exit 1 past 1.3x)")
    args = ap.parse_args(argv)
    if not os.environ.get("PGHOST"):
        ap.error("no PostgreSQL: set the PG* variables, or run it under pg_virtualenv")
    if args.logs:
        args.logs.mkdir(parents=True, exist_ok=True)
    if args.same_job:
        return same_job(args.rounds, args.logs, args.json)
    rows = []
    for r in range(args.rounds):
        for w in args.workers if r % 2 == 0 else list(reversed(args.workers)):
            print(f"round {r + 1}/{args.rounds}: {w} worker(s), {args.jobs} jobs ...",
                  file=sys.stderr, flush=True)
            row = {"round": r + 1, **run_row(w, args.jobs, args.idle_seconds, args.interval,
                                             args.logs)}
            rows.append(row)
            if args.json:
                print(json.dumps(row), flush=True)
    speed_ups, bounds = _speed_ups(rows)
    if args.json:
        if speed_ups:
            print(json.dumps({"speed_ups": speed_ups,
                              "median_speed_up": float(np.median(speed_ups)),
                              "cpu_bound_speed_ups": bounds}), flush=True)
        return 0
    print(f"{'round':>5} {'workers':>7} {'jobs':>5} {'seconds':>8} {'health p99':>11} "
          f"{'idle p99':>9}")
    for row in rows:
        print(f"{row['round']:5d} {row['workers']:7d} {row['jobs']:5d} {row['seconds']:8.1f} "
              f"{row['health_p99_ms']:9.2f}ms {row['health_idle_p99_ms']:7.2f}ms")
    if speed_ups:
        print(f"speed-up of the rows with more workers over one, per round: {speed_ups} "
              f"(median {np.median(speed_ups):.2f}); the most their CPU seconds allow on "
              f"{os.cpu_count()} cores: {bounds}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
