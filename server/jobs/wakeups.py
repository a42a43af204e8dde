"""What long polls wait on: an event per job, set the next time its open queries change.

Each executor (in-process or queue) owns one and sets it from what tells it of a change (its
own step, or a worker's ``NOTIFY``); the lease route waits on :meth:`QueryWakeups.event`.
Lives on the event loop: call :meth:`changed` from it.
"""

from __future__ import annotations

import asyncio


class QueryWakeups:
    def __init__(self) -> None:
        self._events: dict[str, asyncio.Event] = {}

    def event(self, job_id: str) -> asyncio.Event:
        """An event set the next time ``job_id``'s open queries change."""
        return self._events.setdefault(job_id, asyncio.Event())

    def changed(self, job_id: str) -> None:
        ev = self._events.pop(job_id, None)
        if ev is not None:
            ev.set()

    def all_changed(self) -> None:
        """Wake every waiter (a change may have been missed)."""
        for job_id in list(self._events):
            self.changed(job_id)
