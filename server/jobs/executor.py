"""What runs job work, as the web tier sees it (one per process): the in-process
:class:`~server.jobs.runner.JobRunner`, the :class:`~server.jobs.dispatcher.QueueDispatcher`
that queues steps for ``atig worker`` processes, or :class:`IdleExecutor`."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable
from typing import Any, Protocol

from ..db.session import Database
from .budget import UNBOUNDED, StepGuard
from .evaluations import EvaluationFlags, run_evaluation
from .wakeups import QueryWakeups

log = logging.getLogger("atig")


def on_loop(loop: asyncio.AbstractEventLoop | None, fn: Callable[..., Any], *args: Any) -> None:
    """``fn(*args)`` on ``loop``, from any thread; not before it ran, nor once it closed."""
    if loop is not None:
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(fn, *args)


class Executor(Protocol):
    """Started and stopped with the app; the routes tell it what happened to a job."""

    #: what long polls wait on (None: nothing here hears of query changes, so they poll,
    #: and don't wait for a step to act on answers)
    wakeups: QueryWakeups | None

    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    def submit(self, job_id: str) -> None: ...  # a new job: run its first step

    # the job has a new answer (``answer_id``, stored through this process)
    def notify_answer(self, job_id: str, answer_id: int | None = None) -> None: ...

    def notify_cancel(self, job_id: str) -> None: ...

    def submit_evaluation(self, evaluation_id: str) -> None: ...  # a stored pending one

    # stored cancelled: stop a run of it here, if one runs
    def notify_evaluation_cancel(self, evaluation_id: str) -> None: ...


class IdleExecutor(Executor):
    """Runs no job steps (``ATIG_RUN_JOBS=false``, and until the lifespan starts the
    configured executor): jobs wait, and what the protocol says of them does nothing. An
    evaluation is computed here, in a thread of its own, so that it never stays pending."""

    wakeups = None

    def __init__(self, db: Database) -> None:
        self.db = db
        self.guard = StepGuard(UNBOUNDED)  # (for prompt cancels)
        self.evaluation_flags = EvaluationFlags()

    def notify_evaluation_cancel(self, evaluation_id: str) -> None:
        self.evaluation_flags.cancel(evaluation_id)

    def submit_evaluation(self, evaluation_id: str) -> None:
        threading.Thread(target=self._evaluate, args=(evaluation_id,), daemon=True,
                         name=f"evaluation-{evaluation_id}").start()

    def _evaluate(self, evaluation_id: str) -> None:
        cancel = self.evaluation_flags.flag(evaluation_id)
        try:
            run_evaluation(self.db, evaluation_id, self.guard, cancel)
        except Exception:  # the database, most likely; the row says pending
            log.exception("evaluation %s could not be run", evaluation_id)
        finally:
            self.evaluation_flags.forget(evaluation_id)
