"""The in-process executor: job steps run in this process (the embedded default).

One asyncio task per unfinished job calls :meth:`JobSteps.advance` in a thread, then sleeps
until an answer (or a cancel) for that job arrives — no thread is held while a demonstrator
thinks. Training runs one job at a time, so requests stay fast. Everything is re-read from the
database when the process (re)starts, so a server killed at any moment picks every unfinished
job up where it was (:mod:`server.jobs.steps`). With PostgreSQL and several processes, use
the Procrastinate workers instead (:mod:`server.jobs.workers`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading

from sqlalchemy import select

from ..db.models import Job
from ..db.session import Database
from .budget import StepBudget, StepGuard
from .state import UNFINISHED, end_job
from .steps import JobSteps, Outcome
from .wakeups import QueryWakeups

log = logging.getLogger("atig.runner")
#: no step budget given: generous enough never to stop a real job
UNBOUNDED = StepBudget(seconds=24 * 3600.0, memory_bytes=1 << 40)
#: a waiting job looks at its stored answers this often even when nobody wakes it
RECHECK_SECONDS = 30.0


class JobRunner:
    """Runs job steps in this process; the web tier tells it what happened through
    :meth:`submit`, :meth:`notify_answer` and :meth:`notify_cancel`, and long polls wait on
    :meth:`queries_event`."""

    def __init__(self, db: Database, budget: StepBudget = UNBOUNDED) -> None:
        self.db = db
        self.guard = StepGuard(budget)
        training = threading.Lock()
        self.steps = JobSteps(db, self.guard, training_slot=lambda: training,
                              on_queries_changed=self._queries_changed_threadsafe)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.tasks: dict[str, asyncio.Task] = {}
        self._wake: dict[str, asyncio.Event] = {}
        self.wakeups = QueryWakeups()

    # -- lifecycle --------------------------------------------------------------------------
    async def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        with self.db.session() as s:
            ids = s.scalars(select(Job.id).where(Job.status.in_(UNFINISHED))
                            .order_by(Job.created_at)).all()
        for job_id in ids:
            self._spawn(job_id)

    async def stop(self) -> None:
        for job_id in self.tasks:
            self.steps.cancel(job_id)
        for t in self.tasks.values():
            t.cancel()
        await asyncio.gather(*self.tasks.values(), return_exceptions=True)
        self.guard.stop()

    def _spawn(self, job_id: str) -> None:
        if job_id in self.tasks and not self.tasks[job_id].done():
            return
        self.tasks[job_id] = asyncio.create_task(self._run(job_id), name=f"job-{job_id}")

    # -- thread-safe notifications from request handlers -------------------------------------
    def submit(self, job_id: str) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._spawn, job_id)

    def notify_answer(self, job_id: str) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._wake_event(job_id).set)

    def notify_cancel(self, job_id: str) -> None:
        self.steps.cancel(job_id)
        self.notify_answer(job_id)

    def queries_event(self, job_id: str) -> asyncio.Event:
        """An event set the next time this job's open queries change (for long polls)."""
        return self.wakeups.event(job_id)

    def _wake_event(self, job_id: str) -> asyncio.Event:
        return self._wake.setdefault(job_id, asyncio.Event())

    def _queries_changed_threadsafe(self, job_id: str) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self.wakeups.changed, job_id)

    # -- the job loop -----------------------------------------------------------------------
    async def _run(self, job_id: str) -> None:
        wake = self._wake_event(job_id)
        while True:
            wake.clear()  # an answer stored while the step runs sets it again: not lost
            outcome = await asyncio.to_thread(self.steps.advance, job_id)
            if outcome is not Outcome.WAITING:
                self.wakeups.changed(job_id)
                return
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(wake.wait(), timeout=RECHECK_SECONDS)


def cancel_job(db: Database, job_id: str) -> bool:
    """Mark a job cancelled and close its open queries; False if it had already ended."""
    with db.session() as s:
        return end_job(s, job_id, "cancelled", {}, phase="cancelled", cancel_requested=True)
