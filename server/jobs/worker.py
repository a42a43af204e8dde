"""The worker process (``atig worker``): takes job steps and evaluations from the queue
(:mod:`server.jobs.queue`), on any number of machines.

Its maintenance loop (every ``worker_sweep_seconds``) keeps the queue honest without a person:
steps of workers whose heartbeat stopped (a SIGKILL, a lost machine) go back to the queue and
another worker takes them — the step restores the job from what is stored, and training
resumes from its last checkpoint; a job with work to do and no step queued or running (its
enqueue was lost with the process that stored its answer) gets one; a step whose job was
cancelled elsewhere is stopped within a second; evaluations are treated like steps. Open
queries that a step changed are announced (:class:`Announcer`) so that long polls in every
web process wake at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import threading

import procrastinate
from procrastinate.jobs import Status
from sqlalchemy import func, or_, select, text
from sqlalchemy.engine import make_url

from ..db.models import AnswerRow, Job
from ..db.session import Database
from ..learning.training import warm_up
from ..settings import Settings
from ..threads import apply_torch_threads, available_cores
from ..vocabulary import JobStatus
from . import queue
from .budget import StepBudget, StepGuard
from .evaluations import EvaluationFlags, no_longer_pending, pending_evaluations
from .state import UNFINISHED
from .steps import JobSteps
from .webhooks import delivering

log = logging.getLogger("atig.workers")


class Announcer:
    """``NOTIFY atig_queries`` for a job, over one autocommit connection of its own: one
    round trip, where a pooled connection would add a ping and a transaction each time.
    Called from the worker's step threads; a connection that broke is opened again, and a
    notice that could not be sent only delays the long polls to their next recheck."""

    def __init__(self, database_url: str) -> None:
        self.conninfo = queue.libpq_url(database_url)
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
                                       (queue.CHANNEL, queue.notice(job_id, acted_on)))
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


#: an evaluation with no task queued or running for it (the web process that stored it died
#: before enqueuing it, or its task failed)
_NO_EVALUATION_TASK = text("NOT EXISTS (SELECT 1 FROM procrastinate_jobs p "
                           "WHERE p.lock = 'evaluation:' || evaluations.id "
                           "AND p.status IN ('todo', 'doing'))")


def _ended(db: Database, job_ids: list[str]) -> list[str]:
    if not job_ids:
        return []
    with db.session() as s:
        still = set(s.scalars(select(Job.id).where(Job.id.in_(job_ids),
                                                   Job.status.in_(UNFINISHED))))
    return [j for j in job_ids if j not in still]


async def _maintain(app: procrastinate.App, db: Database, steps: JobSteps,
                    settings: Settings, evaluations: EvaluationFlags) -> None:
    sweep_every = max(1, round(settings.worker_sweep_seconds))
    tick = 0
    while True:
        try:
            for job_id in await asyncio.to_thread(_ended, db, steps.active()):
                log.info("job %s ended elsewhere: stopping its step", job_id)
                steps.cancel(job_id)
            for evaluation_id in await asyncio.to_thread(no_longer_pending, db,
                                                         evaluations.running()):
                log.info("evaluation %s was cancelled: stopping it", evaluation_id)
                evaluations.cancel(evaluation_id)
            if tick % sweep_every == 0:
                await _requeue_stalled(app, settings)
                for job_id in await asyncio.to_thread(_orphans, db):
                    log.info("job %s has work and no step: enqueuing one", job_id)
                    await queue.defer_async(app, queue.TASK, job_id, job_id=job_id)
                unqueued = await asyncio.to_thread(pending_evaluations, db, _NO_EVALUATION_TASK)
                for evaluation_id in unqueued:
                    log.info("evaluation %s is pending and not queued: enqueuing it",
                             evaluation_id)
                    await queue.defer_async(app, queue.EVALUATE_TASK,
                                            queue.evaluation_lock(evaluation_id),
                                            evaluation_id=evaluation_id)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("worker maintenance failed; trying again")
        tick += 1
        await asyncio.sleep(1.0)


async def _requeue_stalled(app: procrastinate.App, settings: Settings) -> None:
    """Steps and evaluations of workers whose heartbeat stopped go back to the queue."""
    stalled = [job for name in queue.QUEUES for job in await app.job_manager.get_stalled_jobs(
        queue=name, seconds_since_heartbeat=settings.worker_stalled_seconds)]
    for job in stalled:
        log.warning("%s %s of %s stalled (its worker stopped): retrying it", job.task_name,
                    job.id, job.lock)
        try:
            await app.job_manager.retry_job(job)
        except Exception:  # another task of the same lock is queued already: that one will do
            await app.job_manager.finish_job_by_id_async(job.id, status=Status.FAILED,
                                                         delete_job=False)


def run_worker(settings: Settings, name: str | None = None, concurrency: int = 1,
               threads: int | None = None) -> None:
    """Run job steps until interrupted (SIGINT/SIGTERM finish the running step first),
    ``concurrency`` at a time, each in its own thread with ``threads`` torch threads
    (default ``ATIG_TORCH_THREADS``)."""
    if concurrency < 1:
        raise ValueError(f"--concurrency must be at least 1 (got {concurrency})")
    threads = settings.torch_threads if threads is None else threads
    torch_threads = apply_torch_threads(threads)
    db = Database(settings.resolved_database_url())
    db.migrate()
    queue.ensure_queue_schema(db)
    warm_up()
    announce = Announcer(db.url)
    steps = JobSteps(db, StepGuard(StepBudget.of(settings)), on_queries_changed=announce)
    evaluations = EvaluationFlags()
    app = queue.make_queue(db.url, sync=False, held=steps.sessions.held,
                           patience=settings.worker_affinity_seconds)
    name = name or f"{socket.gethostname()}-{os.getpid()}"

    async def main() -> None:
        async with app.open_async(), delivering(db, settings):  # this worker sends webhooks too
            upkeep = asyncio.create_task(_maintain(app, db, steps, settings, evaluations))
            options = dict(wait=True, additional_context={"steps": steps, "evaluations": evaluations},
                           update_heartbeat_interval=settings.worker_heartbeat_seconds,
                           stalled_worker_timeout=settings.worker_stalled_seconds,
                           delete_jobs="successful")
            # evaluations in slots of their own, beside the steps: a step never waits for one
            # (stopped with the steps' worker, which has the signal handlers)
            evaluating = asyncio.create_task(app.run_worker_async(
                queues=[queue.EVALUATION_QUEUE], name=f"{name}-evaluations",
                concurrency=settings.evaluation_slots, install_signal_handlers=False,
                **options))
            try:
                await app.run_worker_async(queues=[queue.QUEUE], name=name,
                                           concurrency=concurrency, **options)
            finally:
                evaluations.cancel_all()  # a running one stops, stays pending and is requeued
                for task in (evaluating, upkeep):
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await task
                steps.guard.stop()
                announce.close()

    if settings.worker_nice:  # background learning yields the CPU to request handling
        with contextlib.suppress(OSError):
            os.nice(settings.worker_nice)
    cores = available_cores()
    log.info("worker %s: taking job steps from %s, %d at once, torch threads %d each "
             "(%d cores available)", name, make_url(db.url).render_as_string(), concurrency,
             torch_threads, cores)
    if concurrency * torch_threads > cores:
        log.warning("worker %s: %d steps x %d torch threads is more than the %d cores this "
                    "process may use; the steps will slow each other down", name, concurrency,
                    torch_threads, cores)
    asyncio.run(main())
