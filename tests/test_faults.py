"""Faults a team install meets, on PostgreSQL with `atig worker` processes: a worker that
stalls and comes back after the queue gave its step to another, and a database that drops
every connection again and again while a job trains. Each job ends as a clean run does."""

from __future__ import annotations

import json
import signal
import threading
import time

import pytest
from service_helpers import ServeProcess, run_oracles, start_job, wait_finished
from test_workers import PARAMS, QUEUED, WorkerProcess, _each_query_answered_once, _scalar

from benchmarks.faults import query_rows, terminate_backends
from server.learning.dfa import DFA, load_task

pytestmark = [pytest.mark.postgres, pytest.mark.slow]


def _training_holder(admin, db_url: str, job_id: str, workers: dict, timeout: float = 240.0):
    """The worker that trains the job's reward now (its step is 'doing' and its log has it)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        j = admin.job(job_id)
        assert j["status"] not in ("succeeded", "failed", "cancelled"), j
        if "training" in j["phase"] and (j["success_ratio"] or 0) > 0:
            step = _scalar(db_url, "SELECT id FROM procrastinate_jobs WHERE lock = :job "
                           "AND status = 'doing'", job=job_id)
            holder = next((n for n, w in workers.items() if step is not None
                           and f"advance_job[{step}]" in w.log.read_text()), None)
            if holder is not None:
                return holder
        time.sleep(0.05)
    pytest.fail("the job never trained")


def _progress_after(db_url: str, job_id: str, after: int) -> list[tuple[int, int]]:
    """(iteration, step) of the job's progress events stored after event id ``after``."""
    rows = query_rows(db_url, "SELECT data FROM job_events WHERE job_id = :job AND kind = 'progress' "
                 "AND id > :after ORDER BY id", job=job_id, after=after)
    out = []
    for (data,) in rows:
        d = data if isinstance(data, dict) else json.loads(data)
        out.append((d["iteration"], d["step"]))
    return out


def _never_backwards(progress: list[tuple[int, int]]) -> None:
    last: dict[int, int] = {}
    for iteration, step in progress:
        assert step > last.get(iteration, -1), progress  # one writer, moving forward
        last[iteration] = step


def test_a_stalled_worker_that_comes_back_writes_nothing_and_the_job_ends_as_a_clean_run(
        postgres_url, admin_token, tmp_path):
    srv = ServeProcess(postgres_url, admin_token, env=QUEUED, log=tmp_path / "serve.log").start()
    workers = {n: WorkerProcess(postgres_url, n, tmp_path / f"{n}.log").start()
               for n in ("w1", "w2")}
    stopped = None
    try:
        admin, job = start_job(srv.url, admin_token, params=PARAMS)
        _, threads = run_oracles(srv.url, job, "task1", retry_for=120.0)
        stopped = _training_holder(admin, postgres_url, job["id"], workers)
        other = next(n for n in workers if n != stopped)
        seen = workers[other].log.read_text().count("restored from the database")
        workers[stopped].proc.send_signal(signal.SIGSTOP)  # a paused VM, a partition
        deadline = time.monotonic() + 60
        while workers[other].log.read_text().count("restored from the database") == seen:
            assert time.monotonic() < deadline, "the other worker never took the step over"
            time.sleep(0.1)
        time.sleep(1.0)  # the replacement trains from the last checkpoint
        woke_at = _scalar(postgres_url, "SELECT COALESCE(MAX(id), 0) FROM job_events")
        workers[stopped].proc.send_signal(signal.SIGCONT)
        stopped = None
        final = wait_finished(admin, job["id"], timeout=300)
        for t in threads:
            t.join(timeout=30)
        hyps = admin.hypotheses(job["id"])
    finally:
        if stopped is not None:
            workers[stopped].proc.send_signal(signal.SIGCONT)
        for w in workers.values():
            w.stop()
        srv.stop()
    assert final["status"] == "succeeded", final
    assert DFA.from_json(hyps[-1]["dfa"]).equivalent(load_task("task1"))
    # the stale worker stopped at its next write: no second writer of the training's progress
    _never_backwards(_progress_after(postgres_url, job["id"], woke_at))
    logs = "".join(w.log.read_text() for w in workers.values())
    assert "took it over while this one stalled" in logs
    assert "uq_hypotheses_job_iteration" not in logs and "IntegrityError" not in logs
    assert [i for i, _ in query_rows(postgres_url, "SELECT iteration, COUNT(*) FROM hypotheses "
                                "GROUP BY iteration HAVING COUNT(*) > 1")] == []
    assert [h["iteration"] for h in hyps] == sorted({h["iteration"] for h in hyps})
    _each_query_answered_once(postgres_url)


def test_backends_terminated_every_50_ms_for_8_s_mid_training_and_the_job_succeeds(
        postgres_url, admin_token, tmp_path):
    srv = ServeProcess(postgres_url, admin_token, env=QUEUED, log=tmp_path / "serve.log").start()
    workers = {n: WorkerProcess(postgres_url, n, tmp_path / f"{n}.log").start()
               for n in ("w1", "w2")}
    try:
        admin, job = start_job(srv.url, admin_token, params=PARAMS)
        _, threads = run_oracles(srv.url, job, "task1", retry_for=120.0)
        _training_holder(admin, postgres_url, job["id"], workers)
        killed = terminate_backends(postgres_url, 8.0)
        final = wait_finished(admin, job["id"], timeout=300)
        for t in threads:
            t.join(timeout=30)
        hyps = admin.hypotheses(job["id"])
        alive = [n for n, w in workers.items() if w.proc.poll() is None]
    finally:
        for w in workers.values():
            w.stop()
        srv.stop()
    assert killed > 20  # the storm was real
    assert final["status"] == "succeeded", final
    assert DFA.from_json(hyps[-1]["dfa"]).equivalent(load_task("task1"))
    assert alive == list(workers)  # no worker gave up on the database
    _each_query_answered_once(postgres_url)


def test_the_workers_listener_comes_back_after_its_backend_is_terminated(postgres_url):
    """Steps queued after the listener's connection was killed still reach an idle worker
    at once (its listener reconnects), not at its next 5 s poll."""
    import psycopg

    from server.db.session import Database
    from server.jobs.queue import LISTENER_NAME, QUEUE, ensure_queue_schema, libpq_url, make_queue

    db = Database(postgres_url)
    db.migrate()
    ensure_queue_schema(db)
    db.engine.dispose()
    heard: list[float] = []
    woke = threading.Event()

    async def on_notification(*, channel, notification):
        heard.append(time.monotonic())
        woke.set()

    import asyncio

    async def listen_for(seconds: float) -> None:
        app = make_queue(postgres_url, sync=False, held=dict, patience=0.0)
        async with app.open_async():
            task = asyncio.create_task(app.job_manager.listen_for_jobs(
                on_notification=on_notification, queues=[QUEUE]))
            await asyncio.sleep(seconds)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    runner = threading.Thread(target=asyncio.run, args=(listen_for(12.0),), daemon=True)
    runner.start()
    conninfo = libpq_url(postgres_url)
    listening = ("SELECT pid FROM pg_stat_activity WHERE datname = current_database() "
                 f"AND application_name = '{LISTENER_NAME}'")
    with psycopg.connect(conninfo, autocommit=True) as c:
        deadline = time.monotonic() + 5
        while not c.execute(listening).fetchall():
            assert time.monotonic() < deadline, "the listener never listened"
            time.sleep(0.05)
        for round_ in range(2):
            assert woke.wait(5)
            woke.clear()
            pids = [p for (p,) in c.execute(listening).fetchall()]
            c.execute("SELECT pg_terminate_backend(pid) FROM unnest(%s::int[]) AS pid", (pids,))
            deadline = time.monotonic() + 2
            while not c.execute(listening).fetchall() or set(pids) & {
                    p for (p,) in c.execute(listening).fetchall()}:
                assert time.monotonic() < deadline, "the listener never came back"
                time.sleep(0.05)
            time.sleep(0.2)  # its LISTEN runs; then it wakes the worker once (cleared here)
            woke.clear()
            sent = time.monotonic()
            c.execute(f"SELECT pg_notify('procrastinate_queue_v1#{QUEUE}', %s)",
                      (json.dumps({"type": "job_inserted", "job_id": round_}),))
            assert woke.wait(2.0), f"round {round_}: no notice after the listener was killed"
            assert heard[-1] - sent < 0.5
            woke.set()
    runner.join(timeout=20)


@pytest.mark.parametrize("backend", ["postgresql"])
def test_an_event_committed_after_a_later_one_still_reaches_an_open_stream(
        live_server, admin_token, backend):
    """Transaction A stores an event, B stores one and commits, then A commits: PostgreSQL
    gave A's event the lower id, and a stream that had read B's skipped it for ever."""
    from client.api import AtigClient
    from server.db.session import Database
    from server.jobs import events

    admin = AtigClient(live_server.url, admin_token)
    m = admin.generate_map(8, 8, 1)
    job = admin.create_job(m["id"])
    wait_for = time.monotonic() + 60
    while admin.job(job["id"])["status"] != "waiting":
        assert time.monotonic() < wait_for
        time.sleep(0.1)
    got: list[tuple[int, str, dict]] = []

    def follow() -> None:
        for ev_id, kind, data in admin.events(job["id"]):
            got.append((ev_id, kind, json.loads(data)))

    streaming = threading.Thread(target=follow, daemon=True)
    streaming.start()
    time.sleep(1.0)  # the stream has sent what there was and waits
    db = Database(live_server.app.state.db.url)
    try:
        with db.session() as a:
            events.emit(a, job["id"], events.Progress(99, 1, 0.25))
            a.flush()
            with db.session() as b:
                events.emit(b, job["id"], events.Progress(99, 2, 0.5))
                b.commit()  # (it would wait here for A's lock if A held it: it doesn't)
            time.sleep(1.5)  # the stream's poller reads B's event meanwhile
    finally:
        db.engine.dispose()
    deadline = time.monotonic() + 10
    while len([g for g in got if g[1] == "progress"]) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    admin.cancel(job["id"])
    streaming.join(timeout=20)
    steps = [d["step"] for _, kind, d in got if kind == "progress"]
    assert sorted(steps) == [1, 2], got
    ids = [i for i, _, _ in got]
    assert ids == sorted(ids)  # in id order, as streams promise


def _restartable_cluster() -> list[str] | None:
    """``[version, name]`` of the throwaway cluster the PG* variables name (pg_virtualenv's,
    which pg_ctlcluster can restart), or None."""
    import os
    import shutil
    import subprocess

    if shutil.which("pg_lsclusters") is None or shutil.which("pg_ctlcluster") is None:
        return None
    port = os.environ.get("PGPORT", "5432")
    out = subprocess.run(["pg_lsclusters", "-h"], capture_output=True, text=True).stdout
    rows = [line.split() for line in out.splitlines() if len(line.split()) > 3]
    found = [r[:2] for r in rows if r[1] == "regress" and (r[2] == port or len(rows) == 1)]
    return found[0] if len(found) == 1 else None


def test_after_a_postgresql_restart_an_idle_worker_takes_new_steps_at_once(
        postgres_url, tmp_path):
    """The cluster restarts under a running worker: the worker stays up, its listener comes
    back, and a step queued then is taken within a fraction of a second (it waited for the
    5 s poll once the listener was gone)."""
    import statistics
    import subprocess

    from server.db.session import Database
    from server.jobs import queue

    cluster = _restartable_cluster()
    if cluster is None:
        pytest.skip("needs a throwaway cluster pg_ctlcluster may restart (pg_virtualenv's)")
    db = Database(postgres_url)
    db.migrate()
    queue.ensure_queue_schema(db)
    db.engine.dispose()
    worker = WorkerProcess(postgres_url, "w", tmp_path / "w.log").start()
    listening = ("SELECT COUNT(*) FROM pg_stat_activity WHERE datname = current_database() "
                 f"AND application_name = '{queue.LISTENER_NAME}'")

    def wait_listening(timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                if _scalar(postgres_url, listening):
                    return
            except Exception:  # the cluster is still starting
                pass
            assert time.monotonic() < deadline, "the worker's listener never came back"
            time.sleep(0.1)

    def gap(n: int) -> float:
        """Seconds from a step queued to the worker having run it (its row is deleted)."""
        app = queue.make_queue(postgres_url, sync=True)
        with app.open():
            t0 = time.monotonic()
            queue.defer(app, queue.TASK, f"nosuchjob{n}", job_id=f"nosuchjob{n}")
        while _scalar(postgres_url, "SELECT COUNT(*) FROM procrastinate_jobs WHERE lock = :l",
                      l=f"nosuchjob{n}"):
            assert time.monotonic() - t0 < 30
            time.sleep(0.02)
        return time.monotonic() - t0

    try:
        wait_listening(60)
        before = [gap(i) for i in range(3)]
        # stop, wait for the postmaster to be gone, start: `restart` may find the old one
        # still there on a loaded machine ("Cluster is already running.")
        subprocess.run(["pg_ctlcluster", *cluster, "stop", "-m", "fast"], check=True, timeout=120)
        deadline = time.monotonic() + 60
        while subprocess.run(["pg_ctlcluster", *cluster, "status"], capture_output=True,
                             timeout=30).returncode == 0:
            assert time.monotonic() < deadline, "the cluster never stopped"
            time.sleep(0.2)
        subprocess.run(["pg_ctlcluster", *cluster, "start"], check=True, timeout=120)
        wait_listening(30)
        time.sleep(0.5)
        after = [gap(10 + i) for i in range(5)]
        alive = worker.proc.poll() is None
    finally:
        worker.stop()
    assert alive, (tmp_path / "w.log").read_text()[-3000:]
    assert statistics.median(after) < 0.5, (before, after)
