"""The in-process executor: job steps run in this process (the embedded default).

One asyncio task per unfinished job calls :meth:`JobSteps.advance` in a thread, then sleeps
until an answer (or a cancel) for that job arrives — no thread is held while a demonstrator
thinks. Training runs one job at a time, so requests stay fast. Everything is re-read from the
database when the process (re)starts, so a server killed at any moment picks every unfinished
job up where it was (:mod:`server.jobs.steps`). With PostgreSQL and several processes, use
the Procrastinate workers instead (:mod:`server.jobs.worker`).

Evaluations (:mod:`server.jobs.evaluations`) are heavy CPU too, and one may take a minute:
they run in slots of their own (``evaluation_slots``, 1), each a thread at a lower CPU
priority (:data:`EVALUATION_NICE`), never under the training lock, so a job's training never
waits for one and wins the CPU from it; those left pending by a server that was killed run
again at start.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor

from sqlalchemy import select

from ..db.models import Job
from ..db.session import Database
from .budget import UNBOUNDED, StepBudget, StepGuard
from .evaluations import EvaluationFlags, pending_evaluations, run_evaluation
from .executor import on_loop
from .state import UNFINISHED
from .steps import JobSteps, Outcome
from .wakeups import QueryWakeups

log = logging.getLogger("atig.runner")
__all__ = ["UNBOUNDED", "JobRunner"]
#: how much nicer than the process an evaluation's thread runs (Linux: a thread's own nice)
EVALUATION_NICE = 10
#: a waiting job looks at its stored answers this often even when nobody wakes it
RECHECK_SECONDS = 30.0
#: a step deferred by a database that kept failing is tried again this soon
RETRY_SECONDS = 5.0


class JobRunner:
    """The :class:`~server.jobs.executor.Executor` that runs job steps in this process."""

    def __init__(self, db: Database, budget: StepBudget = UNBOUNDED,
                 evaluation_slots: int = 1) -> None:
        self.db = db
        self.guard = StepGuard(budget)
        #: one training run at a time (evaluations have slots of their own)
        self.training = threading.Lock()
        self.steps = JobSteps(db, self.guard, training_slot=lambda: self.training,
                              on_queries_changed=lambda job_id, acted_on: on_loop(
                                  self.loop, self.wakeups.changed, job_id, acted_on))
        self.loop: asyncio.AbstractEventLoop | None = None
        self.tasks: dict[str, asyncio.Task] = {}
        self._wake: dict[str, asyncio.Event] = {}
        self.wakeups = QueryWakeups()
        # evaluations: ids waiting (None: stop), those queued, the tasks that run them (one
        # per slot) and their threads
        self._evaluations: asyncio.Queue[str | None] = asyncio.Queue()
        self._queued: set[str] = set()
        self._slots = evaluation_slots
        self._evaluators: list[asyncio.Task] = []
        self._evaluation_threads = ThreadPoolExecutor(
            evaluation_slots, thread_name_prefix="atig-evaluation", initializer=_lower_priority)
        self._stopping = threading.Event()
        #: the running evaluation's cancel flag (a cancel, or this runner stopping)
        self.evaluation_flags = EvaluationFlags()

    # -- lifecycle --------------------------------------------------------------------------
    async def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        with self.db.session() as s:
            ids = s.scalars(select(Job.id).where(Job.status.in_(UNFINISHED))
                            .order_by(Job.created_at)).all()
        for job_id in ids:
            self._spawn(job_id)
        self._evaluators = [asyncio.create_task(self._run_evaluations(), name=f"evaluations-{i}")
                            for i in range(self._slots)]
        for evaluation_id in pending_evaluations(self.db):  # left by a server that was killed
            self._queue_evaluation(evaluation_id)

    async def stop(self) -> None:
        self._stopping.set()  # a running evaluation is interrupted and stays pending
        self.evaluation_flags.cancel_all()
        if self._evaluators:
            for _ in self._evaluators:
                self._evaluations.put_nowait(None)
            await asyncio.wait(self._evaluators, timeout=10)
            for t in self._evaluators:
                t.cancel()
            await asyncio.gather(*self._evaluators, return_exceptions=True)
        self._evaluation_threads.shutdown(wait=False)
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
        on_loop(self.loop, self._spawn, job_id)

    def notify_answer(self, job_id: str, answer_id: int | None = None) -> None:
        if answer_id is not None:
            on_loop(self.loop, self.wakeups.answered, job_id, answer_id)
        on_loop(self.loop, self._wake_event(job_id).set)

    def notify_cancel(self, job_id: str) -> None:
        self.steps.cancel(job_id)
        self.notify_answer(job_id)

    def submit_evaluation(self, evaluation_id: str) -> None:
        """Run a stored pending evaluation (after those submitted before it)."""
        on_loop(self.loop, self._queue_evaluation, evaluation_id)

    def notify_evaluation_cancel(self, evaluation_id: str) -> None:
        """Stored cancelled already: a run of it here stops within a tick."""
        self.evaluation_flags.cancel(evaluation_id)

    def _wake_event(self, job_id: str) -> asyncio.Event:
        return self._wake.setdefault(job_id, asyncio.Event())

    # -- the job loop -----------------------------------------------------------------------
    async def _run(self, job_id: str) -> None:
        wake = self._wake_event(job_id)
        while True:
            wake.clear()  # an answer stored while the step runs sets it again: not lost
            # (a step that ends the job tells the long polls itself, as on a worker)
            outcome = await asyncio.to_thread(self.steps.advance, job_id)
            if outcome not in (Outcome.WAITING, Outcome.DEFERRED):
                return
            # the database kept failing: the job goes on once it answers again
            recheck = RETRY_SECONDS if outcome is Outcome.DEFERRED else RECHECK_SECONDS
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(wake.wait(), timeout=recheck)

    # -- evaluations ------------------------------------------------------------------------
    def _queue_evaluation(self, evaluation_id: str) -> None:
        if evaluation_id not in self._queued:
            self._queued.add(evaluation_id)
            self._evaluations.put_nowait(evaluation_id)

    async def _run_evaluations(self) -> None:
        """One slot: the queued evaluations one at a time, each in the slot's thread."""
        loop = asyncio.get_running_loop()
        while (evaluation_id := await self._evaluations.get()) is not None:
            self._queued.discard(evaluation_id)
            try:
                await loop.run_in_executor(self._evaluation_threads, self._evaluate, evaluation_id)
            except Exception:  # the database, most likely: it stays pending until a restart
                log.exception("evaluation %s could not be run", evaluation_id)

    def _evaluate(self, evaluation_id: str) -> None:
        cancel = self.evaluation_flags.flag(evaluation_id)  # (before the row is read)
        try:
            if not cancel.is_set():
                status = run_evaluation(self.db, evaluation_id, self.guard, cancel)
                log.info("evaluation %s: %s", evaluation_id, status)
        finally:
            self.evaluation_flags.forget(evaluation_id)


def _lower_priority() -> None:
    """An evaluation thread yields the CPU to training and requests (where threads have a
    nice value of their own: Linux)."""
    with contextlib.suppress(OSError, AttributeError):
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid)
                       + EVALUATION_NICE)
