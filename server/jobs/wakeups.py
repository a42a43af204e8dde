"""What long polls wait on: an event per job, set the next time its open queries change, and
what this process knows of the answers a job has acted on.

Each executor (in-process or queue) owns one and sets it from what tells it of a change (its
own step, or a worker's ``NOTIFY``); the lease route waits on :meth:`QueryWakeups.event`.
Lives on the event loop: call its methods from it.

A job's queries can't be leased while it has answers it has not acted on (the lease's gate),
and the step that acts on them announces it, with the newest answer id acted on. So a long
poll right after an answer this process stored (a demonstrator answers, then leases the next
question at once) can wait for that announcement instead of asking the database first, which
would only find the gate shut. Only for a while: an announcement can be lost (the database
restarted as the step sent it), and after :data:`UNACTED_SECONDS` the database decides again.
"""

from __future__ import annotations

import asyncio
import time
from collections import OrderedDict

#: how many jobs a process remembers answers and announcements of
REMEMBERED_JOBS = 10_000
#: how long an answer stored here counts as not acted on without an announcement saying so
UNACTED_SECONDS = 1.0


class QueryWakeups:
    def __init__(self) -> None:
        self._events: dict[str, asyncio.Event] = {}
        #: job -> the newest answer id stored through this process and not known acted on,
        #: and when (monotonic seconds)
        self._stored: OrderedDict[str, tuple[int, float]] = OrderedDict()
        #: job -> the newest answer id announced as acted on
        self._acted: OrderedDict[str, int] = OrderedDict()

    def event(self, job_id: str) -> asyncio.Event:
        """An event set the next time ``job_id``'s open queries change."""
        return self._events.setdefault(job_id, asyncio.Event())

    def answered(self, job_id: str, answer_id: int) -> None:
        """This process stored answer ``answer_id`` of the job."""
        if self._acted.get(job_id, 0) < answer_id:
            before = self._stored.pop(job_id, (0, 0.0))[0]
            self._stored[job_id] = (max(answer_id, before), time.monotonic())
            while len(self._stored) > REMEMBERED_JOBS:
                self._stored.popitem(last=False)

    def unacted(self, job_id: str) -> float:
        """How much longer the job's newest answer stored here counts as not acted on (0:
        none does: no such answer, an announcement covered it, or it has waited long
        enough)."""
        stored = self._stored.get(job_id)
        if stored is None:
            return 0.0
        left = stored[1] + UNACTED_SECONDS - time.monotonic()
        if left <= 0:
            del self._stored[job_id]
            return 0.0
        return left

    def changed(self, job_id: str, acted_on: int | None = None) -> None:
        """The job's queries changed; ``acted_on``: the newest answer id its step had acted
        on (None: not said, so nothing stored here is taken to wait any more)."""
        if acted_on is None:
            self._stored.pop(job_id, None)
        else:
            self._acted[job_id] = max(acted_on, self._acted.get(job_id, 0))
            self._acted.move_to_end(job_id)
            while len(self._acted) > REMEMBERED_JOBS:
                self._acted.popitem(last=False)
            if self._stored.get(job_id, (0, 0.0))[0] <= acted_on:
                self._stored.pop(job_id, None)
        ev = self._events.pop(job_id, None)
        if ev is not None:
            ev.set()

    def all_changed(self) -> None:
        """Wake every waiter (a change may have been missed)."""
        self._stored.clear()
        for job_id in list(self._events):
            self.changed(job_id)
