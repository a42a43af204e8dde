"""Job steps on Procrastinate workers over PostgreSQL: the web tier only serves and enqueues.

Each step of a job is one Procrastinate job of the task :data:`TASK`, locked by the job's id
(``lock``: steps of one job never overlap, whichever worker takes them; ``queueing_lock``: at
most one waiting in the queue, however many answers arrive meanwhile). A new job, an answer or
a cancel enqueues a step (:class:`QueueDispatcher`, in each web process); ``atig worker``
processes take them (:func:`run_worker`), on any number of machines.

A worker's maintenance loop (every ``worker_sweep_seconds``) keeps that honest without a
person: steps of workers whose heartbeat stopped (a SIGKILL, a lost machine) go back to the
queue and another worker takes them — the step restores the job from what is stored, and
training resumes from its last checkpoint; a job with work to do and no step queued or
running (its enqueue was lost with the process that stored its answer) gets one; and a step
whose job was cancelled elsewhere is stopped within a second. Open queries that a step
changed are announced with ``NOTIFY atig_queries`` so that long polls in every web process
wake at once.

Evaluations of a job's policy on other maps (:mod:`server.jobs.evaluations`) are a second
task, :data:`EVALUATE_TASK`, on the same queue, locked by ``evaluation:<id>``: the web tier
stores the request and enqueues it, a worker computes it. The maintenance loop treats them
like steps: a stalled one is retried, and a pending evaluation with nothing queued or running
for it gets enqueued.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import threading
from collections.abc import Callable, Iterable, Iterator

import procrastinate
from procrastinate.exceptions import AlreadyEnqueued
from procrastinate.jobs import Job as ProcrastinateJob
from procrastinate.jobs import Status
from procrastinate.manager import JobManager
from sqlalchemy import func, or_, select, text
from sqlalchemy.engine import make_url

from ..db.models import AnswerRow, EvaluationRow, Job
from ..db.session import Database
from ..learning.training import warm_up
from ..settings import Settings
from ..vocabulary import JobStatus
from .budget import StepBudget, StepGuard
from .evaluations import run_evaluation
from .state import UNFINISHED
from .steps import JobSteps
from .wakeups import QueryWakeups

log = logging.getLogger("atig.workers")
TASK = "atig.advance_job"
EVALUATE_TASK = "atig.evaluate"
QUEUE = "atig-jobs"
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
        app.job_manager = AffinityJobManager(connector, held, patience)

    @app.task(name=TASK, queue=QUEUE, pass_context=True)
    def advance_job(context: procrastinate.JobContext, job_id: str) -> None:
        steps: JobSteps = context.additional_context["steps"]
        outcome = steps.advance(job_id)
        log.info("job %s: step done (%s)", job_id, outcome)

    @app.task(name=EVALUATE_TASK, queue=QUEUE, pass_context=True)
    def evaluate(context: procrastinate.JobContext, evaluation_id: str) -> None:
        steps: JobSteps = context.additional_context["steps"]
        status = run_evaluation(steps.db, evaluation_id, steps.guard)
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


class AffinityJobManager(JobManager):
    """A worker's job manager: fetches with :data:`FETCH_SQL`'s preference for the jobs whose
    sessions ``held()`` names (job id -> the revision this process stored), over steps
    queued less than ``patience`` seconds ago."""

    def __init__(self, connector, held: Callable[[], dict[str, int]], patience: float) -> None:
        super().__init__(connector)
        self.held = held
        self.patience = patience

    async def fetch_job(self, queues: Iterable[str] | None, worker_id: int) -> ProcrastinateJob | None:
        held = self.held()
        row = await self.connector.execute_query_one_async(
            query=_FETCH_QUERY, queues=None if queues is None else list(queues),
            worker_id=worker_id, held_ids=list(held), held_revisions=list(held.values()),
            patience=self.patience)
        return None if row["id"] is None else ProcrastinateJob.from_row(row)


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
            for statement in (*LOCK_RELEASED_SQL, FETCH_SQL):
                c.exec_driver_sql(statement)
            c.commit()
        finally:
            c.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": SCHEMA_LOCK})
            c.commit()


def evaluation_lock(evaluation_id: str) -> str:
    """The lock (and queueing lock) of an evaluation's task: never a job's id."""
    return f"evaluation:{evaluation_id}"


def _defer(app: procrastinate.App, task: str, lock: str, **args: str) -> None:
    """Enqueue ``task`` under ``lock`` (also its queueing lock: while one waits in the queue,
    another would be redundant; the waiting one will see what this one would)."""
    with contextlib.suppress(AlreadyEnqueued):
        app.configure_task(task, lock=lock, queueing_lock=lock).defer(**args)


async def _defer_async(app: procrastinate.App, task: str, lock: str, **args: str) -> None:
    with contextlib.suppress(AlreadyEnqueued):
        await app.configure_task(task, lock=lock, queueing_lock=lock).defer_async(**args)


class QueueDispatcher:
    """The web tier's side: enqueue a step when something happened to a job, and wake long
    polls when a worker announces that a job's open queries changed. Same interface as the
    in-process :class:`~server.jobs.runner.JobRunner`."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self.app = make_queue(db.url, sync=True)
        self.wakeups = QueryWakeups()
        self.loop: asyncio.AbstractEventLoop | None = None
        self._listener: asyncio.Task | None = None
        self._stack = contextlib.ExitStack()

    async def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        await asyncio.to_thread(ensure_queue_schema, self.db)
        self._stack.enter_context(self.app.open())
        self._listener = asyncio.create_task(self._listen(), name="atig-listen")

    async def stop(self) -> None:
        if self._listener is not None:
            self._listener.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._listener
        self._stack.close()

    def submit(self, job_id: str) -> None:
        _defer(self.app, TASK, job_id, job_id=job_id)

    def notify_answer(self, job_id: str, answer_id: int | None = None) -> None:
        self.submit(job_id)
        if answer_id is not None:
            self._on_loop(self.wakeups.answered, job_id, answer_id)

    def notify_cancel(self, job_id: str) -> None:
        # the cancel is stored already; a worker running a step of it stops within a sweep
        _defer(self.app, TASK, job_id, job_id=job_id)
        self._on_loop(self.wakeups.changed, job_id)  # this process's long polls: at once

    def _on_loop(self, fn, *args) -> None:
        """``fn(*args)`` on the event loop (from a request's thread; not once it closed)."""
        if self.loop is not None:
            with contextlib.suppress(RuntimeError):
                self.loop.call_soon_threadsafe(fn, *args)

    def submit_evaluation(self, evaluation_id: str) -> None:
        _defer(self.app, EVALUATE_TASK, evaluation_lock(evaluation_id),
               evaluation_id=evaluation_id)

    async def _listen(self) -> None:
        import psycopg

        while True:
            try:
                async with await psycopg.AsyncConnection.connect(libpq_url(self.db.url),
                                                                 autocommit=True) as conn:
                    await conn.execute(f"LISTEN {CHANNEL}")
                    self.wakeups.all_changed()  # any missed while (re)connecting: look again
                    async for note in conn.notifies():
                        self.wakeups.changed(*parse_notice(note.payload))
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # the database restarted, most likely: listen again
                log.warning("listening for query changes failed (%s); retrying", exc)
                await asyncio.sleep(1.0)


def notice(job_id: str, acted_on: int | None) -> str:
    """What ``NOTIFY atig_queries`` says of a job: its id, and the newest answer id its step
    has acted on (left out once the job is over)."""
    return job_id if acted_on is None else f"{job_id} {acted_on}"


def parse_notice(payload: str) -> tuple[str, int | None]:
    """A notice's job id and acted-on answer id (None where it doesn't say)."""
    job_id, _, acted_on = payload.partition(" ")
    return job_id, int(acted_on) if acted_on.isdigit() else None


class Announcer:
    """``NOTIFY atig_queries`` for a job, over one autocommit connection of its own: one
    round trip, where a pooled connection would add a ping and a transaction each time.
    Called from the worker's step threads; a connection that broke is opened again, and a
    notice that could not be sent only delays the long polls to their next recheck."""

    def __init__(self, database_url: str) -> None:
        self.conninfo = libpq_url(database_url)
        self._conn = None
        self._lock = threading.Lock()

    def __call__(self, job_id: str, acted_on: int | None) -> None:
        import psycopg

        with self._lock:
            for attempt in (1, 2):
                try:
                    if self._conn is None or self._conn.closed:
                        # bounded: an unreachable database must not hold the step
                        self._conn = psycopg.connect(self.conninfo, autocommit=True,
                                                     connect_timeout=5)
                    self._conn.execute("SELECT pg_notify(%s, %s)",
                                       (CHANNEL, notice(job_id, acted_on)))
                    return
                except psycopg.OperationalError as exc:
                    self._conn = None  # the database restarted, most likely: once more
                    if attempt == 2:  # long polls look again on their own within seconds
                        log.warning("announcing job %s's queries failed (%s)", job_id, exc)

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None


# -- the worker process -----------------------------------------------------------------------
def _orphans(db: Database) -> list[str]:
    """Unfinished jobs with something to do — never started, a step cut short, or answers
    not acted on — and no step queued or running for them."""
    with db.session() as s:
        newest = (select(func.max(AnswerRow.id)).where(AnswerRow.job_id == Job.id)
                  .scalar_subquery())
        no_step = text("NOT EXISTS (SELECT 1 FROM procrastinate_jobs p WHERE p.lock = jobs.id "
                       "AND p.status IN ('todo', 'doing'))")
        return list(s.scalars(select(Job.id).where(
            Job.status.in_(UNFINISHED),
            or_(Job.status.in_((JobStatus.QUEUED, JobStatus.RUNNING)),
                newest > func.coalesce(Job.answers_seen, 0)),
            no_step)))


def _orphan_evaluations(db: Database) -> list[str]:
    """Pending evaluations with no task queued or running for them (the web process that
    stored one died before enqueuing it, or its task failed)."""
    with db.session() as s:
        no_task = text("NOT EXISTS (SELECT 1 FROM procrastinate_jobs p "
                       "WHERE p.lock = 'evaluation:' || evaluations.id "
                       "AND p.status IN ('todo', 'doing'))")
        return list(s.scalars(select(EvaluationRow.id).where(EvaluationRow.status == "pending",
                                                             no_task)
                              .order_by(EvaluationRow.created_at)))


def _ended(db: Database, job_ids: list[str]) -> list[str]:
    if not job_ids:
        return []
    with db.session() as s:
        still = set(s.scalars(select(Job.id).where(Job.id.in_(job_ids),
                                                   Job.status.in_(UNFINISHED))))
    return [j for j in job_ids if j not in still]


async def _maintain(app: procrastinate.App, db: Database, steps: JobSteps,
                    settings: Settings) -> None:
    sweep_every = max(1, round(settings.worker_sweep_seconds))
    tick = 0
    while True:
        try:
            for job_id in await asyncio.to_thread(_ended, db, steps.active()):
                log.info("job %s ended elsewhere: stopping its step", job_id)
                steps.cancel(job_id)
            if tick % sweep_every == 0:
                await _requeue_stalled(app, settings)
                for job_id in await asyncio.to_thread(_orphans, db):
                    log.info("job %s has work and no step: enqueuing one", job_id)
                    await _defer_async(app, TASK, job_id, job_id=job_id)
                for evaluation_id in await asyncio.to_thread(_orphan_evaluations, db):
                    log.info("evaluation %s is pending and not queued: enqueuing it",
                             evaluation_id)
                    await _defer_async(app, EVALUATE_TASK, evaluation_lock(evaluation_id),
                                       evaluation_id=evaluation_id)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("worker maintenance failed; trying again")
        tick += 1
        await asyncio.sleep(1.0)


async def _requeue_stalled(app: procrastinate.App, settings: Settings) -> None:
    """Steps and evaluations of workers whose heartbeat stopped go back to the queue."""
    stalled = await app.job_manager.get_stalled_jobs(
        queue=QUEUE, seconds_since_heartbeat=settings.worker_stalled_seconds)
    for job in stalled:
        if job.task_name == EVALUATE_TASK:
            log.warning("%s %s stalled (its worker stopped): retrying it", job.lock, job.id)
        else:
            log.warning("step %s of job %s stalled (its worker stopped): retrying it", job.id,
                        job.lock)
        try:
            await app.job_manager.retry_job(job)
        except Exception:  # another task of the same lock is queued already: that one will do
            await app.job_manager.finish_job_by_id_async(job.id, status=Status.FAILED,
                                                         delete_job=False)


@contextlib.contextmanager
def _lower_priority(nice: int) -> Iterator[None]:
    """Background learning yields the CPU to request handling on a shared machine."""
    if nice:
        with contextlib.suppress(OSError):
            os.nice(nice)
    yield


def run_worker(settings: Settings, name: str | None = None, concurrency: int = 1) -> None:
    """Run job steps until interrupted (SIGINT/SIGTERM finish the running step first),
    ``concurrency`` at a time (each in its own thread; torch uses one thread each)."""
    db = Database(settings.resolved_database_url())
    db.migrate()
    ensure_queue_schema(db)
    warm_up()
    budget = StepBudget(seconds=settings.step_time_budget_s,
                        memory_bytes=int(settings.step_memory_budget_mb * 2**20))
    announce = Announcer(db.url)
    steps = JobSteps(db, StepGuard(budget), on_queries_changed=announce)
    app = make_queue(db.url, sync=False, held=steps.held,
                     patience=settings.worker_affinity_seconds)
    name = name or f"{socket.gethostname()}-{os.getpid()}"

    async def main() -> None:
        async with app.open_async():
            upkeep = asyncio.create_task(_maintain(app, db, steps, settings))
            try:
                await app.run_worker_async(
                    queues=[QUEUE], name=name, concurrency=concurrency, wait=True,
                    additional_context={"steps": steps},
                    update_heartbeat_interval=settings.worker_heartbeat_seconds,
                    stalled_worker_timeout=settings.worker_stalled_seconds,
                    delete_jobs="successful")
            finally:
                upkeep.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await upkeep
                steps.guard.stop()
                announce.close()

    with _lower_priority(settings.worker_nice):
        log.info("worker %s: taking job steps from %s", name, make_url(db.url).render_as_string())
        asyncio.run(main())
