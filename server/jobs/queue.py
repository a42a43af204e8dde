"""The job queue: Procrastinate over PostgreSQL, its two tasks and the fetch the workers use.

Each step of a job is one Procrastinate job of the task :data:`TASK`, locked by the job's id
(``lock``: steps of one job never overlap, whichever worker takes them; ``queueing_lock``: at
most one waiting in the queue, however many answers arrive meanwhile). Evaluations of a job's
policy on other maps (:mod:`server.jobs.evaluations`) are a second task, :data:`EVALUATE_TASK`,
on a queue of its own (:data:`EVALUATION_QUEUE`: each worker takes them in slots of their own,
so a step never waits behind one), locked by ``evaluation:<id>``. Web processes enqueue
(:mod:`server.jobs.dispatcher`); ``atig worker`` processes take them (:mod:`server.jobs.worker`),
and announce on :data:`CHANNEL` that a job's open queries changed (:func:`notice`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Awaitable, Callable, Iterable
from typing import Any, TypeVar

import procrastinate
from procrastinate.exceptions import AlreadyEnqueued, ConnectorException
from procrastinate.jobs import Job as ProcrastinateJob
from procrastinate.jobs import Status
from procrastinate.manager import JobManager, NotificationCallback, get_channel_for_queues
from sqlalchemy import text
from sqlalchemy.engine import make_url

from ..db.session import Database
from .evaluations import EvaluationFlags, run_evaluation
from .steps import JobSteps
from .transient import BACKOFF

log = logging.getLogger("atig.workers")
TASK = "atig.advance_job"
EVALUATE_TASK = "atig.evaluate"
QUEUE = "atig-jobs"
EVALUATION_QUEUE = "atig-evaluations"
#: every queue a worker takes from (its steps, its evaluations)
QUEUES = (QUEUE, EVALUATION_QUEUE)
CHANNEL = "atig_queries"
#: the advisory lock held while a process creates or upgrades the queue's schema
SCHEMA_LOCK = 0x61746967  # "atig"


def libpq_url(database_url: str) -> str:
    """The libpq form of a SQLAlchemy PostgreSQL URL (``postgresql+psycopg://`` -> ``postgresql://``)."""
    url = make_url(database_url)
    if url.get_backend_name() != "postgresql":
        raise ValueError("the Procrastinate executor needs a PostgreSQL database "
                         f"(ATIG_DATABASE_URL is {url.get_backend_name()})")
    return url.set(drivername="postgresql").render_as_string(hide_password=False)


def make_queue(database_url: str, *, sync: bool,
               held: Callable[[], dict[str, int]] | None = None,
               patience: float = 0.0) -> procrastinate.App:
    """The Procrastinate app with its two tasks, over a sync connector (web processes: they
    enqueue from request threads) or an async one (workers, which say with ``held`` whose
    sessions they hold and with ``patience`` how long a step waits for them: see
    :data:`FETCH_SQL`)."""
    conninfo = libpq_url(database_url)
    connector = (procrastinate.SyncPsycopgConnector(conninfo=conninfo) if sync
                 else procrastinate.PsycopgConnector(conninfo=conninfo))
    app = procrastinate.App(connector=connector)
    if held is not None:
        app.job_manager = AffinityJobManager(connector, held, patience, conninfo)

    @app.task(name=TASK, queue=QUEUE, pass_context=True)
    def advance_job(context: procrastinate.JobContext, job_id: str) -> None:
        steps: JobSteps = context.additional_context["steps"]
        outcome = steps.advance(job_id)
        log.info("job %s: step done (%s)", job_id, outcome)

    @app.task(name=EVALUATE_TASK, queue=EVALUATION_QUEUE, pass_context=True)
    def evaluate(context: procrastinate.JobContext, evaluation_id: str) -> None:
        steps: JobSteps = context.additional_context["steps"]
        flags: EvaluationFlags = context.additional_context["evaluations"]
        try:  # (the flag is the worker's sweep's way to stop it: cancelled elsewhere)
            status = run_evaluation(steps.db, evaluation_id, steps.guard,
                                    flags.flag(evaluation_id))
        finally:
            flags.forget(evaluation_id)
        log.info("evaluation %s: %s", evaluation_id, status)

    return app


#: Procrastinate wakes idle workers when a job is inserted, not when a job's lock is released:
#: a step deferred while the job's previous step still ran would wait for an idle worker's
#: next poll (5 s) unless the worker that ran that step happened to take it. This trigger
#: sends the same notice as an insert when a finished (or requeued) job leaves a job of its
#: lock waiting. Idempotent: it runs at every start.
LOCK_RELEASED_SQL = (
    """
    CREATE OR REPLACE FUNCTION atig_notify_lock_released() RETURNS trigger
    LANGUAGE plpgsql AS $$
    DECLARE
        payload TEXT;
    BEGIN
        IF OLD.lock IS NOT NULL AND EXISTS (
                SELECT 1 FROM procrastinate_jobs j WHERE j.lock = OLD.lock AND j.status = 'todo')
        THEN
            payload := json_build_object('type', 'job_inserted', 'job_id', OLD.id)::text;
            PERFORM pg_notify('procrastinate_queue_v1#' || OLD.queue_name, payload);
            PERFORM pg_notify('procrastinate_any_queue_v1', payload);
        END IF;
        RETURN NULL;
    END;
    $$
    """,
    """
    CREATE OR REPLACE TRIGGER atig_lock_released_on_delete AFTER DELETE ON procrastinate_jobs
    FOR EACH ROW WHEN (OLD.status = 'doing') EXECUTE FUNCTION atig_notify_lock_released()
    """,
    """
    CREATE OR REPLACE TRIGGER atig_lock_released_on_update AFTER UPDATE OF status
    ON procrastinate_jobs FOR EACH ROW
    WHEN (OLD.status = 'doing' AND NEW.status <> 'doing')
    EXECUTE FUNCTION atig_notify_lock_released()
    """,
)


#: a todo step ``pj`` may start: no step of its lock runs, and none waits ahead of it
_RUNNABLE = """NOT EXISTS (
        SELECT 1 FROM procrastinate_jobs AS other
            WHERE pj.lock IS NOT NULL AND other.lock = pj.lock
                AND (other.status = 'doing'
                     OR (other.status = 'todo'
                         AND (other.priority > pj.priority
                              OR (other.priority = pj.priority AND other.id < pj.id)))))"""

#: A worker that takes a step of a job another worker last advanced restores the job from
#: the database first (its inputs replayed, its checkpoints loaded); with two workers that
#: was nearly every other step. So a free worker takes, of the runnable steps, those of the
#: jobs whose sessions it holds (at the revision it stored) before others queued less than
#: ``worker_affinity_seconds`` ago, and otherwise the oldest, as Procrastinate does.
#: This is Procrastinate's ``procrastinate_fetch_job_v2`` (3.10) with that preference: among the
#: first runnable steps in Procrastinate's order (a bounded look, however long the queue),
#: the held job's; the one chosen is then claimed as Procrastinate claims a step (the same
#: conditions, rechecked), and if another worker claimed it meanwhile, Procrastinate's own
#: fetch decides.
FETCH_SQL = """
CREATE OR REPLACE FUNCTION atig_fetch_job(
    target_queue_names character varying[], p_worker_id bigint,
    held_ids text[], held_revisions integer[], patience interval)
    RETURNS procrastinate_jobs
    LANGUAGE plpgsql
AS $$
DECLARE
    chosen bigint;
    found_jobs procrastinate_jobs;
BEGIN
    SELECT c.id INTO chosen FROM (
        SELECT pj.id, pj.priority, pj.lock
            FROM procrastinate_jobs AS pj
            WHERE pj.status = 'todo'
                AND (target_queue_names IS NULL OR pj.queue_name = ANY(target_queue_names))
                AND (pj.scheduled_at IS NULL OR pj.scheduled_at <= now())
                AND {runnable}
            ORDER BY pj.priority DESC, pj.id ASC
            LIMIT 32
    ) AS c
    ORDER BY c.priority DESC,
        CASE WHEN EXISTS (
                SELECT 1 FROM unnest(held_ids, held_revisions) AS h(id, revision)
                    JOIN jobs ON jobs.id = h.id AND jobs.revision = h.revision
                    WHERE h.id = c.lock) THEN 0
             WHEN COALESCE((SELECT min(e.at) FROM procrastinate_events AS e
                                WHERE e.job_id = c.id AND e.type = 'deferred'),
                           '-infinity') <= now() - patience
                 THEN 0
             ELSE 1 END,
        c.id ASC
    LIMIT 1;
    IF chosen IS NOT NULL THEN
        UPDATE procrastinate_jobs SET status = 'doing', worker_id = p_worker_id
            WHERE id = (
                SELECT pj.id FROM procrastinate_jobs AS pj
                    WHERE pj.id = chosen AND pj.status = 'todo'
                        AND {runnable}
                    FOR UPDATE SKIP LOCKED)
            RETURNING * INTO found_jobs;
    END IF;
    IF found_jobs.id IS NULL THEN
        found_jobs := procrastinate_fetch_job_v2(target_queue_names, p_worker_id);
    END IF;
    RETURN found_jobs;
END;
$$
""".replace("{runnable}", _RUNNABLE)
#: what Procrastinate's own fetch selects from the job it claimed
_FETCH_QUERY = (
    "SELECT id, status, task_name, priority, lock, queueing_lock, args, scheduled_at, "
    "queue_name, attempts, worker_id FROM atig_fetch_job(%(queues)s::varchar[], "
    "%(worker_id)s, %(held_ids)s::text[], %(held_revisions)s::integer[], "
    "make_interval(secs => %(patience)s))")


#: Procrastinate's finish of a step, only while the step is still this worker's: one that
#: stalled while the sweep gave its step back to the queue (and maybe to another worker)
#: would otherwise delete the row the other one runs, freeing the job's lock under it.
FINISH_SQL = """
CREATE OR REPLACE FUNCTION atig_finish_job(p_job_id bigint, p_worker_id bigint,
    end_status procrastinate_job_status, delete_job boolean) RETURNS boolean
    LANGUAGE plpgsql
AS $$
BEGIN
    PERFORM 1 FROM procrastinate_jobs
        WHERE id = p_job_id AND status = 'doing' AND worker_id = p_worker_id FOR UPDATE;
    IF NOT FOUND THEN
        RETURN false;
    END IF;
    PERFORM procrastinate_finish_job_v1(p_job_id, end_status, delete_job);
    RETURN true;
END;
$$
"""
#: the ``application_name`` of a worker's listening connection (pg_stat_activity shows it)
LISTENER_NAME = "atig-worker-listener"
#: how often a worker's listener checks that its connection still answers
LISTEN_PING_SECONDS = 5.0
T = TypeVar("T")


def _database_error(exc: BaseException) -> bool:
    import psycopg
    import psycopg_pool

    return isinstance(exc, ConnectorException | psycopg.Error | psycopg_pool.PoolTimeout | OSError)


class AffinityJobManager(JobManager):
    """A worker's job manager: fetches with :data:`FETCH_SQL`'s preference for the jobs whose
    sessions ``held()`` names (job id -> the revision this process stored), over steps
    queued less than ``patience`` seconds ago; finishes a step only while it is still this
    worker's (:data:`FINISH_SQL`). A database that drops its connections or restarts never
    stops the worker: the heartbeat and the fetch try again, a step's end is stored once the
    database answers, and the listener comes back (:meth:`listen_for_jobs`)."""

    def __init__(self, connector, held: Callable[[], dict[str, int]], patience: float,
                 conninfo: str) -> None:
        super().__init__(connector)
        self.held = held
        self.patience = patience
        self.conninfo = conninfo

    async def _patiently(self, what: str, call: Callable[[], Awaitable[T]],
                         pauses: Iterable[float] = BACKOFF) -> T:
        for pause in (*pauses, None):
            try:
                return await call()
            except Exception as exc:
                if pause is None or not _database_error(exc):
                    raise
                log.warning("%s failed (%s); trying again in %g s", what, exc, pause)
                await asyncio.sleep(pause)
        raise AssertionError("unreachable")

    async def fetch_job(self, queues: Iterable[str] | None, worker_id: int) -> ProcrastinateJob | None:
        async def fetch() -> Any:
            held = self.held()
            return await self.connector.execute_query_one_async(
                query=_FETCH_QUERY, queues=None if queues is None else list(queues),
                worker_id=worker_id, held_ids=list(held), held_revisions=list(held.values()),
                patience=self.patience)

        try:
            row = await self._patiently("fetching a step", fetch, (0.1, 0.25, 0.5, 1.0))
        except Exception as exc:
            if not _database_error(exc):
                raise
            return None  # the worker looks again at its next poll or notice
        return None if row["id"] is None else ProcrastinateJob.from_row(row)

    async def finish_job(self, job: ProcrastinateJob, status: Status, delete_job: bool) -> None:
        async def finish() -> Any:
            return await self.connector.execute_query_one_async(
                query="SELECT atig_finish_job(%(job_id)s, %(worker_id)s, %(status)s, "
                      "%(delete_job)s) AS mine",
                job_id=job.id, worker_id=job.worker_id, status=status.value,
                delete_job=delete_job)

        if not (await self._patiently(f"storing the end of step {job.id}", finish))["mine"]:
            log.warning("step %s of %s is no longer this worker's (it stalled and the queue "
                        "gave it back): its end is not stored", job.id, job.lock)

    async def update_heartbeat(self, worker_id: int) -> None:
        try:
            await super().update_heartbeat(worker_id)
        except Exception as exc:  # Procrastinate would stop the worker: the next beat may do
            if not _database_error(exc):
                raise
            log.warning("the worker's heartbeat failed (%s)", exc)

    async def listen_for_jobs(self, *, on_notification: NotificationCallback,
                              queues: Iterable[str] | None = None) -> None:
        """Procrastinate's notices of new steps, on a connection of its own that is opened
        again whenever it is lost (a database restart, a terminated backend, a silent
        network: it is pinged every :data:`LISTEN_PING_SECONDS`). Each time it is back the
        worker looks at the queue at once: steps queued meanwhile were announced to nobody."""
        import psycopg
        from psycopg import sql

        channels = list(get_channel_for_queues(queues=queues))
        wake: Any = {"type": "job_inserted", "job_id": None}
        while True:
            try:
                async with await psycopg.AsyncConnection.connect(
                        self.conninfo, autocommit=True, connect_timeout=5,
                        application_name=LISTENER_NAME) as conn:
                    for channel in channels:
                        await conn.execute(sql.SQL("LISTEN {}").format(sql.Identifier(channel)))
                    await on_notification(channel=channels[0], notification=wake)
                    while True:
                        async for note in conn.notifies(timeout=LISTEN_PING_SECONDS):
                            await on_notification(channel=note.channel,
                                                  notification=json.loads(note.payload))
                        await asyncio.wait_for(conn.execute("SELECT 1"), LISTEN_PING_SECONDS)
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.warning("the worker's queue listener lost the database (%s); listening "
                            "again", exc)
            await asyncio.sleep(0.5)


def ensure_queue_schema(db: Database) -> None:
    """Create Procrastinate's tables once, the lock-release notice and the workers' fetch
    (under an advisory lock: several processes may start at the same moment)."""
    with db.engine.connect() as c:
        c.execute(text("SELECT pg_advisory_lock(:k)"), {"k": SCHEMA_LOCK})
        try:
            if c.scalar(text("SELECT to_regclass('procrastinate_jobs')")) is None:
                app = make_queue(db.url, sync=True)
                with app.open():
                    app.schema_manager.apply_schema()
                log.info("created the job queue's tables")
            for statement in (*LOCK_RELEASED_SQL, FETCH_SQL, FINISH_SQL):
                c.exec_driver_sql(statement)
            c.commit()
        finally:
            c.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": SCHEMA_LOCK})
            c.commit()


def evaluation_lock(evaluation_id: str) -> str:
    """The lock (and queueing lock) of an evaluation's task: never a job's id."""
    return f"evaluation:{evaluation_id}"


def defer(app: procrastinate.App, task: str, lock: str, **args: str) -> None:
    """Enqueue ``task`` under ``lock`` (also its queueing lock: while one waits in the queue,
    another would be redundant; the waiting one will see what this one would)."""
    with contextlib.suppress(AlreadyEnqueued):
        app.configure_task(task, lock=lock, queueing_lock=lock).defer(**args)


async def defer_async(app: procrastinate.App, task: str, lock: str, **args: str) -> None:
    with contextlib.suppress(AlreadyEnqueued):
        await app.configure_task(task, lock=lock, queueing_lock=lock).defer_async(**args)


def notice(job_id: str, acted_on: int | None) -> str:
    """What ``NOTIFY atig_queries`` says of a job: its id, and the newest answer id its step
    has acted on (left out once the job is over)."""
    return job_id if acted_on is None else f"{job_id} {acted_on}"


def parse_notice(payload: str) -> tuple[str, int | None]:
    """A notice's job id and acted-on answer id (None where it doesn't say)."""
    job_id, _, acted_on = payload.partition(" ")
    return job_id, int(acted_on) if acted_on.isdigit() else None
