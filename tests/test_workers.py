"""Job steps on Procrastinate workers over a real PostgreSQL: `atig serve` processes only serve
and enqueue, `atig worker` processes run the steps. A worker SIGKILLed mid-training is replaced
by another; two web processes with demonstrators racing on them answer each query once."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from service_helpers import (
    ServeProcess,
    kill_process,
    run_oracles,
    start_job,
    stop_process,
    wait_finished,
)
from sqlalchemy import create_engine, text

from client.api import AtigClient
from client.oracle import ScriptedOracle
from server.learning.dfa import DFA, load_task

pytestmark = pytest.mark.postgres

#: quick failure detection for the tests (the defaults are 2 s / 10 s / 5 s)
FAST_FAILOVER = {"ATIG_WORKER_HEARTBEAT_SECONDS": "0.5", "ATIG_WORKER_STALLED_SECONDS": "3",
                 "ATIG_WORKER_SWEEP_SECONDS": "1"}
QUEUED = {"ATIG_EXECUTOR": "procrastinate"}
#: the largest evaluation a request may ask for on generated maps: tens of seconds of CPU
LONG_EVALUATION = {"generate": {"height": 128, "width": 128, "seed": 31}, "count": 20,
                   "rollouts": 5000}
PARAMS = {"max_steps": 60, "min_steps": 30}


class WorkerProcess:
    """`atig worker` on ``db_url``; its log goes to ``log``."""

    def __init__(self, db_url: str, name: str, log: Path) -> None:
        self.name = name
        self.log = log
        self.env = {**os.environ, "ATIG_DATABASE_URL": db_url, **FAST_FAILOVER}
        self.proc: subprocess.Popen | None = None

    def start(self) -> WorkerProcess:
        atig = str(Path(sys.executable).with_name("atig"))
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen([atig, "worker", "--name", self.name], env=self.env,
                                         stdout=out, stderr=subprocess.STDOUT)
        return self

    def kill(self) -> None:
        kill_process(self.proc)

    def stop(self) -> None:
        stop_process(self.proc)


def _scalar(db_url: str, sql: str, **params):
    """One statement in its own transaction (committed), and its first value."""
    eng = create_engine(db_url)
    try:
        with eng.begin() as c:
            return c.execute(text(sql), params).scalar()
    finally:
        eng.dispose()


def _each_query_answered_once(db_url: str) -> None:
    twice = _scalar(db_url, "SELECT COUNT(*) FROM (SELECT query_id FROM answers GROUP BY "
                    "query_id HAVING COUNT(*) > 1) AS a")
    same_key = _scalar(db_url, "SELECT COUNT(*) FROM (SELECT job_id, key FROM queries GROUP BY "
                       "job_id, key HAVING COUNT(*) > 1) AS q")
    answers = _scalar(db_url, "SELECT COUNT(*) FROM answers")
    assert answers > 0  # the checks looked at something
    assert twice == 0 and same_key == 0


def test_a_worker_killed_mid_training_is_replaced_and_nothing_is_asked_twice(
        postgres_url, admin_token, tmp_path):
    srv = ServeProcess(postgres_url, admin_token, env=QUEUED, log=tmp_path / "serve.log").start()
    workers = {n: WorkerProcess(postgres_url, n, tmp_path / f"{n}.log").start()
               for n in ("w1", "w2")}
    try:
        admin, job = start_job(srv.url, admin_token, params=PARAMS)
        _, threads = run_oracles(srv.url, job, "task1", retry_for=120.0)
        # wait until a worker trains the job's reward, then SIGKILL the one that does
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            j = admin.job(job["id"])
            assert j["status"] not in ("succeeded", "failed", "cancelled"), j
            if "training" in j["phase"] and (j["success_ratio"] or 0) > 0:
                step = _scalar(postgres_url, "SELECT id FROM procrastinate_jobs WHERE lock = :job "
                               "AND status = 'doing'", job=job["id"])
                holder = next((n for n, w in workers.items() if step is not None
                               and f"advance_job[{step}]" in w.log.read_text()), None)
                if holder is not None:
                    break
            time.sleep(0.05)
        else:
            pytest.fail("the job never trained")
        answered_at_kill = j["questions_answered"]
        workers[holder].kill()
        final = wait_finished(admin, job["id"], timeout=300)
        for t in threads:
            t.join(timeout=30)
        hyps = admin.hypotheses(job["id"])
        events = [kind_data for _, kind, kind_data in admin.events(job["id"]) if kind == "status"]
    finally:
        for w in workers.values():
            w.stop()
        srv.stop()
    assert final["status"] == "succeeded", final
    assert DFA.from_json(hyps[-1]["dfa"]).equivalent(load_task("task1"))
    assert final["questions_answered"] >= answered_at_kill
    # the other worker took the step over: it restored the job from what was stored
    assert any('"resuming"' in e for e in events), events
    _each_query_answered_once(postgres_url)


def test_two_web_processes_and_racing_demonstrators_answer_each_query_once(
        postgres_url, admin_token, tmp_path):
    web = [ServeProcess(postgres_url, admin_token, env=QUEUED, log=tmp_path / f"serve{i}.log").start()
           for i in range(2)]
    worker = WorkerProcess(postgres_url, "w", tmp_path / "w.log").start()
    try:
        admin, job = start_job(web[0].url, admin_token, params=PARAMS)
        oracles, threads = [], []
        for i in range(4):  # two demonstrators on each web process, racing for the same queries
            client = AtigClient(web[i % 2].url, job["demonstrator_token"], retry_for=120.0,
                                demonstrator=f"oracle-{i}")
            o = ScriptedOracle(client, job["id"], load_task("task1"), seed=0)
            t = threading.Thread(target=o.run, kwargs={"poll": 0.5}, daemon=True)
            t.start()
            oracles.append(o)
            threads.append(t)
        final = wait_finished(AtigClient(web[1].url, admin_token), job["id"], timeout=300)
        for t in threads:
            t.join(timeout=30)
        # the other web process streams the job's events too (read from the database)
        kinds = [kind for _, kind, _ in AtigClient(web[1].url, admin_token).events(job["id"])]
        hyps = admin.hypotheses(job["id"])
    finally:
        worker.stop()
        for w in web:
            w.stop()
    assert final["status"] == "succeeded", final
    assert DFA.from_json(hyps[-1]["dfa"]).equivalent(load_task("task1"))
    assert "finished" in kinds and "query" in kinds
    # both web processes took answers (the race was real), and the server counted each once
    by_process = [oracles[0].answered + oracles[2].answered, oracles[1].answered + oracles[3].answered]
    assert min(by_process) > 0, by_process
    assert sum(by_process) == _scalar(postgres_url, "SELECT COUNT(*) FROM answers")
    _each_query_answered_once(postgres_url)


def test_a_job_whose_step_was_lost_gets_one_from_a_worker(postgres_url, admin_token, tmp_path):
    """The web process stored a new job but its enqueue never reached the queue (the process
    died in between, say): a worker's sweep finds the job with work and no step, and runs it."""
    srv = ServeProcess(postgres_url, admin_token, env=QUEUED, log=tmp_path / "serve.log").start()
    worker = None
    try:
        admin, job = start_job(srv.url, admin_token, params=PARAMS)
        lost = _scalar(postgres_url, "WITH gone AS (DELETE FROM procrastinate_jobs WHERE lock = :job "
                       "RETURNING id) SELECT COUNT(*) FROM gone", job=job["id"])
        assert lost == 1  # the step the server enqueued, now lost
        worker = WorkerProcess(postgres_url, "w", tmp_path / "w.log").start()
        _, threads = run_oracles(srv.url, job, "task1", retry_for=120.0)
        final = wait_finished(admin, job["id"], timeout=300)
        for t in threads:
            t.join(timeout=30)
    finally:
        if worker is not None:
            worker.stop()
        srv.stop()
    assert final["status"] == "succeeded", final
    assert "has work and no step" in (tmp_path / "w.log").read_text()


def test_evaluations_run_on_a_worker_and_the_web_process_only_enqueues(
        postgres_url, admin_token, tmp_path):
    """With no worker running, a POST of an evaluation is stored and queued but not computed
    (202, pending, however long it waits); a worker then computes it, and one whose enqueue
    was lost as well (found by the worker's sweep). The same request gives the same numbers."""
    srv = ServeProcess(postgres_url, admin_token, env=QUEUED, log=tmp_path / "serve.log").start()
    trainer = WorkerProcess(postgres_url, "trainer", tmp_path / "trainer.log").start()
    worker = None
    try:
        admin, job = start_job(srv.url, admin_token, params=PARAMS)
        _, threads = run_oracles(srv.url, job, "task1", retry_for=120.0)
        final = wait_finished(admin, job["id"], timeout=300)
        for t in threads:
            t.join(timeout=30)
        trainer.stop()  # no worker from here on: whatever computes now is the web process
        slippery = admin.generate_map(14, 14, 6, slip=0.5)
        body = {"maps": [slippery["id"], job["map_id"]],
                "generate": {"height": 10, "width": 10, "seed": 3}, "count": 1, "rollouts": 100}
        posted = []
        for _ in range(2):
            r = admin.http.post(f"/api/jobs/{job['id']}/evaluations", json=body,
                                params={"wait": 2})
            assert r.status_code == 202, r.text
            assert r.json()["status"] == "pending" and r.json()["results"] is None
            posted.append(r.json()["id"])
        queued, lost = posted
        task = _scalar(postgres_url, "SELECT id FROM procrastinate_jobs WHERE lock = :lock AND "
                       "status = 'todo' AND task_name = 'atig.evaluate'",
                       lock=f"evaluation:{queued}")
        assert task is not None  # the web process enqueued it
        gone = _scalar(postgres_url, "WITH gone AS (DELETE FROM procrastinate_jobs WHERE lock = "
                       ":lock RETURNING id) SELECT COUNT(*) FROM gone", lock=f"evaluation:{lost}")
        assert gone == 1  # the second one's enqueue, now lost
        assert admin.evaluation(job["id"], queued)["status"] == "pending"
        worker = WorkerProcess(postgres_url, "w", tmp_path / "w.log").start()
        done = {}
        deadline = time.monotonic() + 120
        while len(done) < 2 and time.monotonic() < deadline:
            for ev_id in posted:
                ev = admin.evaluation(job["id"], ev_id)
                if ev["status"] != "pending":
                    done[ev_id] = ev
            time.sleep(0.2)
        # with a worker running, the client's evaluate waits for the result
        again = admin.evaluate(job["id"], **body)
        # a long one cancelled while the worker runs it: the worker's sweep stops it, and
        # the one queued behind it runs at once
        evals = f"/api/jobs/{job['id']}/evaluations"
        long = admin.http.post(evals, json=LONG_EVALUATION, params={"wait": 0}).json()
        behind = admin.http.post(evals, json={"maps": [job["map_id"]], "rollouts": 20},
                                 params={"wait": 0}).json()
        # cancel it once the worker runs it (a loaded machine may take a while to start it)
        deadline = time.monotonic() + 60
        while _scalar(postgres_url, "SELECT COUNT(*) FROM procrastinate_jobs WHERE status = "
                      "'doing' AND args->>'evaluation_id' = :e", e=long["id"]) == 0:
            assert time.monotonic() < deadline, "the worker never started the long evaluation"
            time.sleep(0.1)
        time.sleep(0.5)
        cancelled_at = time.monotonic()
        assert admin.cancel_evaluation(job["id"], long["id"])["status"] == "cancelled"
        while (after := admin.evaluation(job["id"], behind["id"]))["status"] == "pending" \
                and time.monotonic() < cancelled_at + 60:
            time.sleep(0.2)
        took = time.monotonic() - cancelled_at
        # the one worker (one step at a time) evaluates for a minute: a new job's steps run
        # meanwhile, training included (before, they waited on the queue behind it)
        slow = [admin.http.post(evals, params={"wait": 0}, json={
            **LONG_EVALUATION, "generate": {**LONG_EVALUATION["generate"], "seed": seed}}).json()
            for seed in (41, 61, 81)]
        _, second = start_job(srv.url, admin_token, map_seed=3, params=PARAMS)
        _, threads = run_oracles(srv.url, second, "task1", retry_for=120.0)
        deadline = time.monotonic() + 60
        while (trained := admin.job(second["id"]))["success_ratio"] is None \
                and time.monotonic() < deadline:
            time.sleep(0.2)
        meanwhile = [admin.evaluation(job["id"], e["id"])["status"] for e in slow]
        for e, st in zip(slow, meanwhile, strict=True):
            if st == "pending":
                admin.cancel_evaluation(job["id"], e["id"])
        admin.cancel(second["id"])
        for t in threads:
            t.join(timeout=30)
    finally:
        if worker is not None:
            worker.stop()
        trainer.stop()
        srv.stop()
    assert final["status"] in ("succeeded", "failed")
    assert sorted(done) == sorted(posted), done
    assert all(ev["status"] == "done" for ev in done.values()), done
    assert done[queued]["results"] == done[lost]["results"] == again["results"]
    assert len(again["results"]) == 3 and 0 < again["results"][0]["success_ratio"] < 1
    log = (tmp_path / "w.log").read_text()
    assert f"evaluate[{task}]" in log  # the worker ran the task the web process queued
    assert f"evaluation {lost} is pending and not queued" in log
    assert after["status"] == "done" and took < 6.0, (after, took)
    # the run stopped, writing nothing: whichever saw the cancel first, the worker's sweep
    # ("stopping it") or the run's own look between two maps
    assert f"evaluation {long['id']} interrupted; it stays cancelled" in log
    assert _scalar(postgres_url, "SELECT status FROM evaluations WHERE id = :id",
                   id=long["id"]) == "cancelled"
    assert trained["success_ratio"] is not None, trained  # it trained, within a minute
    assert "pending" in meanwhile, meanwhile  # while the worker was still evaluating


def test_a_released_lock_wakes_idle_workers(postgres_url):
    """A step deferred while its job's previous step ran becomes runnable when that step
    ends; idle workers hear of it then (Procrastinate itself announces only inserts)."""
    import psycopg

    from server.db.session import Database
    from server.jobs.queue import QUEUE, TASK, ensure_queue_schema, libpq_url

    db = Database(postgres_url)
    db.migrate()
    ensure_queue_schema(db)
    ensure_queue_schema(db)  # idempotent: every process runs it at start
    db.engine.dispose()
    conninfo = libpq_url(postgres_url)
    insert = ("INSERT INTO procrastinate_jobs (queue_name, task_name, lock, args, status) "
              "VALUES (%s, %s, %s, '{}', %s) RETURNING id")
    with psycopg.connect(conninfo, autocommit=True) as listen, \
            psycopg.connect(conninfo, autocommit=True) as c:
        listen.execute("LISTEN procrastinate_any_queue_v1")

        def notices() -> list[str]:
            return [n.payload for n in listen.notifies(timeout=0.5)]

        running = c.execute(insert, (QUEUE, TASK, "job-a", "doing")).fetchone()[0]
        alone = c.execute(insert, (QUEUE, TASK, "job-b", "doing")).fetchone()[0]
        c.execute(insert, (QUEUE, TASK, "job-a", "todo"))
        assert len(notices()) == 1  # Procrastinate's own, for the insert
        c.execute("DELETE FROM procrastinate_jobs WHERE id = %s", (alone,))
        assert notices() == []  # nothing waits on job-b's lock
        c.execute("DELETE FROM procrastinate_jobs WHERE id = %s", (running,))  # a success
        woken = notices()
        assert len(woken) == 1 and '"job_inserted"' in woken[0]


def test_a_free_worker_takes_a_step_of_a_job_whose_session_it_holds_first(postgres_url):
    """Of the runnable steps a worker takes those of the jobs it holds at their stored
    revision before ones queued a moment ago (the others would restore their job from the
    database first), and otherwise the oldest; a step whose job's lock is taken stays."""
    import asyncio

    import psycopg

    from server.db.models import MapRow
    from server.db.session import Database
    from server.jobs import service
    from server.jobs.queue import QUEUE, TASK, ensure_queue_schema, libpq_url, make_queue
    from server.learning.mapgen import generate_map

    db = Database(postgres_url)
    db.migrate()
    ensure_queue_schema(db)
    with db.session() as s:
        g = generate_map(10, 10, 1)
        m = MapRow(height=10, width=10, grid=g.grid.tolist(), slip=0.0, seed=1)
        s.add(m)
        s.flush()
        map_id = m.id
    a, b = (service.create_job(db, map_id, "atig-dirl", {}, None, lambda j: ("t", "h"))[0].job.id
            for _ in range(2))
    db.engine.dispose()
    held: dict[str, int] = {}
    with psycopg.connect(libpq_url(postgres_url), autocommit=True) as c:
        worker = c.execute("INSERT INTO procrastinate_workers DEFAULT VALUES RETURNING id").fetchone()[0]
        insert = ("INSERT INTO procrastinate_jobs (queue_name, task_name, lock, args, status) "
                  "VALUES (%s, %s, %s, '{}', %s) RETURNING id")
        step_a = c.execute(insert, (QUEUE, TASK, a, "todo")).fetchone()[0]
        step_b = c.execute(insert, (QUEUE, TASK, b, "todo")).fetchone()[0]
        c.execute("UPDATE jobs SET revision = 7 WHERE id = %s", (b,))

        async def take() -> int | None:
            app = make_queue(postgres_url, sync=False, held=lambda: dict(held), patience=0.25)
            async with app.open_async():
                job = await app.job_manager.fetch_job(queues=[QUEUE], worker_id=worker)
            if job is None:
                return None
            c.execute("UPDATE procrastinate_jobs SET status = 'todo', worker_id = NULL "
                      "WHERE id = %s", (job.id,))  # back in the queue for the next look
            return job.id

        assert asyncio.run(take()) == step_a  # holding nothing: the oldest
        held[b] = 7
        assert asyncio.run(take()) == step_b  # b's session, at b's stored revision
        held[b] = 6
        assert asyncio.run(take()) == step_a  # a session another worker has moved on since
        held[b] = 7
        c.execute("UPDATE procrastinate_events SET at = now() - interval '1 minute' "
                  "WHERE job_id = %s", (step_a,))
        assert asyncio.run(take()) == step_a  # a has waited long enough: the oldest again
        c.execute("UPDATE procrastinate_events SET at = now() WHERE job_id = %s", (step_a,))
        c.execute(insert, (QUEUE, TASK, b, "doing"))  # b's previous step still runs
        assert asyncio.run(take()) == step_a
        c.execute("DELETE FROM procrastinate_jobs WHERE id = %s", (step_a,))
        assert asyncio.run(take()) is None  # b's step waits for b's lock
