"""Job event streams: one shared poller for all of them, and a per-token limit.

Every open stream of a job reads from one in-memory *topic*: a single background task
polls the database every ``interval`` seconds for the new events of each job that has at
least one open stream (one query per job and poll, however many streams watch it) and
wakes that job's streams. A stream that starts further back than the topic's window (a
reconnect with an old ``Last-Event-ID``) catches up from the database in pages first.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import func, select
from starlette.concurrency import run_in_threadpool

from ..db.models import Job, JobEvent
from ..db.session import Database
from ..vocabulary import UNFINISHED

Event = tuple[int, str, dict[str, Any]]  # (id, kind, data): a stored ``server.jobs.events`` one

PAGE = 500


@dataclass
class _Topic:
    #: every event of the job with ``floor < id <= latest`` is in ``rows`` (ascending ids)
    floor: int
    latest: int
    ended: bool
    rows: list[Event] = field(default_factory=list)
    streams: int = 0
    changed: asyncio.Event = field(default_factory=asyncio.Event)


class StreamLimitReached(Exception):
    """The token already holds its quota of open streams."""


class EventHub:
    def __init__(self, db: Database, interval: float, window: int = 1000) -> None:
        self.db = db
        self.interval = interval
        self.window = window
        self._topics: dict[str, _Topic] = {}
        self._held: dict[str, int] = {}
        self._poller: asyncio.Task | None = None

    # -- per-token quota ------------------------------------------------------------------
    def acquire(self, holder: str, limit: int) -> None:
        """Take one of ``holder``'s ``limit`` stream slots, or raise StreamLimitReached."""
        n = self._held.get(holder, 0)
        if n >= limit:
            raise StreamLimitReached(holder)
        self._held[holder] = n + 1

    def release(self, holder: str) -> None:
        n = self._held.get(holder, 0) - 1
        if n > 0:
            self._held[holder] = n
        else:
            self._held.pop(holder, None)

    # -- database reads (in threads) ------------------------------------------------------
    def _head(self, job_id: str) -> tuple[int, bool]:
        with self.db.session() as s:
            job = s.get(Job, job_id)
            ended = job is None or job.status not in UNFINISHED
            top = s.scalar(select(func.max(JobEvent.id)).where(JobEvent.job_id == job_id))
            return int(top or 0), ended

    def _fetch(self, job_id: str, after: int, upto: int | None = None) -> tuple[list[Event], bool]:
        """Events after ``after`` (up to ``upto``), one page; and whether the job had ended
        when they were read (read first, so no event committed with the end is missed)."""
        with self.db.session() as s:
            job = s.get(Job, job_id)
            ended = job is None or job.status not in UNFINISHED
            stmt = select(JobEvent.id, JobEvent.kind, JobEvent.data).where(
                JobEvent.job_id == job_id, JobEvent.id > after)
            if upto is not None:
                stmt = stmt.where(JobEvent.id <= upto)
            rows = [(int(i), k, d) for i, k, d in s.execute(stmt.order_by(JobEvent.id).limit(PAGE))]
            return rows, ended

    # -- the shared poller ----------------------------------------------------------------
    async def _poll(self) -> None:
        while self._topics:
            for job_id, t in list(self._topics.items()):
                try:
                    rows, ended = await run_in_threadpool(self._fetch, job_id, t.latest)
                except Exception:  # a database hiccup: try again next round
                    continue
                if rows:
                    t.rows.extend(rows)
                    t.latest = rows[-1][0]
                    if len(t.rows) > self.window:
                        drop = len(t.rows) - self.window
                        t.floor = t.rows[drop - 1][0]
                        del t.rows[:drop]
                t_ended = ended and len(rows) < PAGE
                if rows or t_ended != t.ended:
                    t.ended = t_ended
                    t.changed.set()
                    t.changed = asyncio.Event()
            await asyncio.sleep(self.interval)
        self._poller = None

    async def _subscribe(self, job_id: str) -> _Topic:
        t = self._topics.get(job_id)
        if t is None:
            top, ended = await run_in_threadpool(self._head, job_id)
            t = self._topics.get(job_id)  # another stream may have made it meanwhile
            if t is None:
                t = self._topics[job_id] = _Topic(floor=top, latest=top, ended=ended)
        t.streams += 1
        if self._poller is None or self._poller.done():
            self._poller = asyncio.create_task(self._poll(), name="atig-event-poller")
        return t

    def _unsubscribe(self, job_id: str, t: _Topic) -> None:
        t.streams -= 1
        if t.streams <= 0 and self._topics.get(job_id) is t:
            del self._topics[job_id]

    async def follow(self, job_id: str, since: int) -> AsyncIterator[Event]:
        """The job's events after ``since``, as they come; ends once the job has ended and
        every event was sent."""
        t = await self._subscribe(job_id)
        try:
            cursor = since
            while True:
                if cursor < t.floor:  # behind the shared window: catch up from the database
                    rows, _ = await run_in_threadpool(self._fetch, job_id, cursor, t.floor)
                    for r in rows:
                        cursor = r[0]
                        yield r
                    if len(rows) < PAGE:
                        cursor = max(cursor, t.floor)
                    continue
                waiter = t.changed
                i = bisect.bisect_right(t.rows, cursor, key=lambda r: r[0])
                new = t.rows[i:]
                for r in new:
                    cursor = r[0]
                    yield r
                if new:
                    continue
                if t.ended and cursor >= t.latest:
                    return
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(waiter.wait(), timeout=5.0)
        finally:
            self._unsubscribe(job_id, t)

    async def close(self) -> None:
        if self._poller is not None:
            self._poller.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._poller
