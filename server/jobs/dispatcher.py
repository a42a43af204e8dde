"""The web tier's side of the job queue (:mod:`server.jobs.queue`)."""

from __future__ import annotations

import asyncio
import contextlib
import logging

from ..db.session import Database
from . import queue
from .executor import on_loop
from .wakeups import QueryWakeups

log = logging.getLogger("atig.workers")


class QueueDispatcher:
    """The :class:`~server.jobs.executor.Executor` of a web process whose jobs run on
    workers: a new job, an answer or a cancel enqueues a step, and long polls wake when a
    worker announces with ``NOTIFY atig_queries`` that a job's open queries changed."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self.app = queue.make_queue(db.url, sync=True)
        self.wakeups = QueryWakeups()
        self.loop: asyncio.AbstractEventLoop | None = None
        self._listener: asyncio.Task | None = None
        self._stack = contextlib.ExitStack()

    async def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        await asyncio.to_thread(queue.ensure_queue_schema, self.db)
        self._stack.enter_context(self.app.open())
        self._listener = asyncio.create_task(self._listen(), name="atig-listen")

    async def stop(self) -> None:
        if self._listener is not None:
            self._listener.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._listener
        self._stack.close()

    def submit(self, job_id: str) -> None:
        queue.defer(self.app, queue.TASK, job_id, job_id=job_id)

    def notify_answer(self, job_id: str, answer_id: int | None = None) -> None:
        self.submit(job_id)
        if answer_id is not None:
            on_loop(self.loop, self.wakeups.answered, job_id, answer_id)

    def notify_cancel(self, job_id: str) -> None:
        self.submit(job_id)  # stored already: a worker running a step of it stops in a sweep
        on_loop(self.loop, self.wakeups.changed, job_id)  # this process's long polls: at once

    def submit_evaluation(self, evaluation_id: str) -> None:
        queue.defer(self.app, queue.EVALUATE_TASK, queue.evaluation_lock(evaluation_id),
                    evaluation_id=evaluation_id)

    def notify_evaluation_cancel(self, evaluation_id: str) -> None:
        """Stored cancelled already: the worker running it sees that in its next sweep
        tick (a second) and stops it."""

    async def _listen(self) -> None:
        import psycopg

        while True:
            try:
                async with await psycopg.AsyncConnection.connect(queue.libpq_url(self.db.url),
                                                                 autocommit=True) as conn:
                    await conn.execute(f"LISTEN {queue.CHANNEL}")
                    self.wakeups.all_changed()  # any missed while (re)connecting: look again
                    async for note in conn.notifies():
                        self.wakeups.changed(*queue.parse_notice(note.payload))
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # the database restarted, most likely: listen again
                log.warning("listening for query changes failed (%s); retrying", exc)
                await asyncio.sleep(1.0)
