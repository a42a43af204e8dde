"""A job's queries as demonstrators see them: leased (with a TTL, renewed by asking again),
released, and answered (validated, replayed, idempotent for the same answer).

Every move of a query or a job here is one conditional UPDATE, so two demonstrators, or a
demonstrator and the runner, never both win. Functions take the database and plain
arguments and raise :mod:`server.errors`.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import hashlib
import json
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Protocol

import anyio.to_thread
from sqlalchemy import and_, func, or_, select, update
from sqlalchemy.orm import Session

from ..db.models import AnswerRow, DemonstrationRow, HypothesisRow, Job, JobEvent, utcnow
from ..db.models import Query as QueryRow
from ..db.session import Database
from ..errors import Conflict, Forbidden, Invalid, NotFound
from ..learning.atig import accepts_permanently
from ..learning.dfa import DFA
from ..learning.world import GridMap, Replay, ReplayError, check_demonstration
from ..settings import Settings
from .service import get_job, get_map, world_of
from .state import UNFINISHED

#: demonstrations an answer may carry beyond those its query wants
MORE_DEMONSTRATIONS = 10


class Caller(Protocol):
    """Who acts: the admin, or a job's demonstrator token (``server.api.auth.Principal``)."""

    @property
    def admin(self) -> bool: ...

    @property
    def job_id(self) -> str | None: ...

    @property
    def name(self) -> str: ...


def _require_job(who: Caller, job_id: str) -> None:
    if not who.admin and who.job_id != job_id:
        raise Forbidden("this token is for another job")


def _get_query(s: Session, query_id: str, who: Caller) -> QueryRow:
    q = s.get(QueryRow, query_id)
    if q is None:
        raise NotFound(f"no query {query_id!r}")
    _require_job(who, q.job_id)
    return q


# -- leases ----------------------------------------------------------------------------------
def holder_of(who: Caller, demonstrator: str | None) -> str:
    """The lease holder's name: the token's, and the demonstrator's behind it."""
    return f"{who.name}/{demonstrator or 'default'}"


def lease_once(db: Database, job_id: str, holder: str, ttl: float,
               gated: bool) -> QueryRow | None:
    """The holder's open lease, renewed, or the next free open query, claimed for ``ttl``
    seconds; None when there is none (or, ``gated``, while the runner has answers it has
    not acted on yet)."""
    now = utcnow()
    expires = now + dt.timedelta(seconds=ttl)
    with db.session() as s:
        job = get_job(s, job_id)
        if job.status not in UNFINISHED:
            return None
        if gated:
            # Hand out nothing while the runner has answers it hasn't acted on: a query open
            # now may be implied or no longer needed once it has.
            newest = s.scalar(select(func.max(AnswerRow.id)).where(AnswerRow.job_id == job_id))
            if newest is not None and newest > job.answers_seen:
                return None
        mine = s.scalar(select(QueryRow).where(
            QueryRow.job_id == job_id, QueryRow.status == "open",
            QueryRow.lease_holder == holder, QueryRow.lease_expires_at > now)
            .order_by(QueryRow.seq).limit(1))
        if mine is not None:
            mine.lease_expires_at = expires  # asking again renews the lease
            s.flush()
            return mine
        free = or_(QueryRow.lease_expires_at.is_(None), QueryRow.lease_expires_at <= now)
        for _ in range(5):
            cand = s.scalar(select(QueryRow.id).where(QueryRow.job_id == job_id,
                                                      QueryRow.status == "open", free)
                            .order_by(QueryRow.seq).limit(1))
            if cand is None:
                return None
            # claim it only if nobody else did in between (one statement, atomic)
            res = s.execute(update(QueryRow).where(and_(QueryRow.id == cand,
                                                        QueryRow.status == "open", free))
                            .values(lease_holder=holder, lease_expires_at=expires))
            if res.rowcount == 1:
                s.commit()
                return s.get(QueryRow, cand)
        return None


async def lease(db: Database, job_id: str, holder: str, limits: Settings, wait: float,
                changed: Callable[[str], asyncio.Event] | None,
                gone: Callable[[], Awaitable[bool]]) -> QueryRow | None:
    """:func:`lease_once`, retried for up to ``wait`` seconds (at most the long-poll limit)
    until a query is free. ``changed`` gives the runner's event set when the job's queries
    change (None: no runner here, so poll); ``gone`` says the caller stopped waiting."""
    deadline = time.monotonic() + min(wait, limits.max_long_poll_seconds)
    while True:
        ev = changed(job_id) if changed is not None else None
        got = await anyio.to_thread.run_sync(partial(
            lease_once, db, job_id, holder, limits.lease_ttl_seconds, changed is not None))
        if got is not None:
            return got
        left = deadline - time.monotonic()
        if left <= 0 or await gone():
            return None
        try:
            if ev is not None:
                await asyncio.wait_for(ev.wait(), timeout=min(left, 1.0))
            else:
                await asyncio.sleep(min(left, 0.5))
        except TimeoutError:
            pass


def release(db: Database, query_id: str, who: Caller, demonstrator: str | None) -> None:
    """Clear the caller's lease on an open query (nothing to do when nobody holds it);
    Conflict when the query is closed, someone else holds it, or it changed meanwhile."""
    with db.session() as s:
        q = _get_query(s, query_id, who)
        if q.status != "open":
            raise Conflict(f"this query is {q.status}: there is no lease to release")
        holder, expires = q.lease_holder, q.lease_expires_at
        if holder is None or expires is None or expires <= utcnow():
            return  # nobody holds it: nothing to do
        if demonstrator is not None:
            mine = holder == f"{who.name}/{demonstrator}"
        else:
            mine = who.admin or holder.startswith(f"{who.name}/")
        if not mine:
            raise Conflict("another demonstrator holds this query's lease")
        # only the lease read here: one answered or re-leased meanwhile is left alone
        res = s.execute(update(QueryRow).where(
            QueryRow.id == q.id, QueryRow.status == "open", QueryRow.lease_holder == holder,
            QueryRow.lease_expires_at == expires).values(lease_holder=None, lease_expires_at=None))
        if res.rowcount != 1:
            s.rollback()
            raise Conflict("the query changed meanwhile (answered, or leased again)")


# -- answers ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class GivenDemonstration:
    """A demonstration as sent: its start cell and its actions' names."""

    start: Sequence[int]
    actions: Sequence[str]


@dataclass(frozen=True)
class GivenAnswer:
    """An answer as sent (see ``server.api.schemas.AnswerIn``)."""

    accepted: bool
    completed_at: int | None = None
    demonstrations: Sequence[GivenDemonstration] = field(default_factory=tuple)
    confirmed: bool = False


@dataclass(frozen=True)
class AnswerTaken:
    """The answer the query holds now; ``new`` is False for a repeat of it."""

    query_id: str
    job_id: str
    accepted: bool
    completed_at: int | None
    demonstrations: int
    new: bool


def answer_digest(body: GivenAnswer) -> str:
    """What makes a repeated answer the same answer: the canonical JSON of its fields."""
    fields: dict[str, Any] = {
        "accepted": body.accepted, "completed_at": body.completed_at, "confirmed": body.confirmed,
        "demonstrations": [{"start": list(d.start), "actions": list(d.actions)}
                           for d in body.demonstrations]}
    if not fields["confirmed"]:
        del fields["confirmed"]  # digests of answers stored before the flag existed still match
    canon = json.dumps(fields, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canon.encode()).hexdigest()


def answer(db: Database, query_id: str, body: GivenAnswer, who: Caller, demonstrator: str | None,
           limits: Settings) -> AnswerTaken:
    """Check the answer against its query and the map (each demonstration replayed), store it
    with its demonstrations and count it, all only while the job still runs. The same answer
    again is taken as it was; a different one is a Conflict."""
    d = answer_digest(body)
    n = len(body.demonstrations)
    with db.session() as s:
        q = _get_query(s, query_id, who)
        if q.status == "answered":
            prev = s.scalar(select(AnswerRow).where(AnswerRow.query_id == q.id))
            if prev is not None and prev.digest == d:
                return AnswerTaken(query_id=q.id, job_id=q.job_id, accepted=prev.accepted,
                                   completed_at=prev.completed_at, demonstrations=n, new=False)
            raise Conflict("this query was already answered differently")
        job = s.get(Job, q.job_id)
        if q.status == "obsolete" or job is None or job.status not in UNFINISHED:
            raise Conflict("this query is closed: the job no longer needs it")
        free = q.kind in ("demonstrate", "alternative")  # the demonstrator picks the word
        word = None if free else tuple(q.word or ())
        _check_answer(q, body, word)
        world = world_of(get_map(s, job.map_id))
        replays = [_replay(world, i, demo, word, limits)
                   for i, demo in enumerate(body.demonstrations)]
        if q.kind == "alternative":
            _missed_by_hypothesis(s, q, replays)
        ans = AnswerRow(query_id=q.id, job_id=q.job_id, accepted=body.accepted,
                        completed_at=body.completed_at, digest=d,
                        demonstrator=demonstrator or who.name)
        s.add(ans)
        s.flush()
        for demo, rep in zip(body.demonstrations, replays, strict=True):
            s.add(DemonstrationRow(job_id=q.job_id, answer_id=ans.id, start_row=demo.start[0],
                                   start_col=demo.start[1],
                                   actions=list(demo.actions),
                                   word=list(rep.word)))
        q.status = "answered"
        # count the answer only while the job still runs, in one statement: a job that the
        # runner finished meanwhile refuses the answer instead of gaining it after the end
        res = s.execute(update(Job).where(Job.id == job.id, Job.status.in_(UNFINISHED))
                        .values(questions_answered=Job.questions_answered + 1))
        if res.rowcount != 1:
            s.rollback()
            raise Conflict("this query is closed: the job has ended")
        s.add(JobEvent(job_id=q.job_id, kind="answer",
                       data={"query_id": q.id, "kind": q.kind, "word": q.word,
                             "accepted": body.accepted, "demonstrations": n}))
        return AnswerTaken(query_id=q.id, job_id=q.job_id, accepted=body.accepted,
                           completed_at=body.completed_at, demonstrations=n, new=True)


def _check_answer(q: QueryRow, body: GivenAnswer, word: tuple[int, ...] | None) -> None:
    """The answer's fields against what the query's kind takes (Invalid when they don't)."""
    if q.kind == "alternative":
        if body.completed_at is not None:
            raise Invalid("completed_at does not apply to an alternative")
        if not body.accepted and body.demonstrations:
            raise Invalid("accepted=false says there is no other way: it takes no "
                          "demonstrations")
    if q.kind == "demonstrate":
        if not body.accepted:
            raise Invalid("a free demonstration answers accepted=true with at least "
                          "one demonstration of the task done")
        if body.completed_at is not None:
            raise Invalid("completed_at does not apply to a free demonstration")
    if body.completed_at is not None:
        if not body.accepted:
            raise Invalid("completed_at goes with accepted=true only")
        if word is not None and not 0 <= body.completed_at <= len(word):
            raise Invalid(f"completed_at must be between 0 and {len(word)}, the "
                          "word's length")
    n = len(body.demonstrations)
    if body.accepted:
        # the query says how many the learner needs (often none: a click is the whole
        # answer); a demonstrator may always give more, up to a few
        cap = max(q.demonstrations_wanted, MORE_DEMONSTRATIONS)
        if q.demonstrations_wanted and n < 1:
            raise Invalid(f"this query asks for {q.demonstrations_wanted} "
                          "demonstration(s) with a yes: give at least one")
        if n > cap:
            raise Invalid(f"at most {cap} demonstrations per answer, got {n}")
    elif n:
        raise Invalid("a rejected word takes no demonstrations")
    if word == () and body.accepted and not body.confirmed:
        raise Invalid("a yes to the empty word says the task is complete before any "
                      "subgoal is visited, so every sequence completes it; if that is "
                      "what you mean, send the same answer with \"confirmed\": true",
                      reason="confirmation needed")


def _missed_by_hypothesis(s: Session, q: QueryRow, replays: list[Replay]) -> None:
    """An alternative must be a way the named hypothesis misses: Invalid for one it accepts."""
    row = s.get(HypothesisRow, q.hypothesis_id) if q.hypothesis_id is not None else None
    if row is None:
        return
    hyp = DFA.from_json(row.dfa)
    for i, rep in enumerate(replays):
        if accepts_permanently(hyp, rep.word):
            raise Invalid(f"demonstration {i}: visiting {list(rep.word)} completes the task "
                          f"in hypothesis {row.iteration} too; show a way it misses, or "
                          "answer accepted=false if there is none",
                          demonstration=i, step=-1, reason="already accepted")


def _replay(world: GridMap, i: int, demo: GivenDemonstration, word: tuple[int, ...] | None,
            limits: Settings) -> Replay:
    """Replay one demonstration within the limits; Invalid naming the step where it went
    wrong."""
    def refuse(step: int, reason: str, message: str) -> Invalid:
        return Invalid(f"demonstration {i}: {message}", demonstration=i, step=step,
                       reason=reason)

    most = limits.max_actions(world.height, world.width)
    if len(demo.actions) > most:
        raise refuse(most, "too many actions",
                     f"{len(demo.actions)} actions; at most {most} are taken on this "
                     f"{world.height}x{world.width} map")
    try:
        rep = check_demonstration(world, demo.start, demo.actions, word)
    except ReplayError as exc:
        raise refuse(exc.step, exc.reason, str(exc)) from None
    if word is None:  # a free demonstration: its word is the demonstrator's choice
        if not rep.word:
            raise refuse(max(len(demo.actions) - 1, -1), "no subgoal",
                         "it visits no region, so it completes no subgoal (a free "
                         "demonstration shows the task done)")
        if len(rep.word) > limits.max_word_length:
            # the step where the word passed the limit
            step = rep.step_events.index(limits.max_word_length) \
                if limits.max_word_length in rep.step_events else -1
            raise refuse(step, "too many subgoals",
                         f"it produces {len(rep.word)} subgoal events; at most "
                         f"{limits.max_word_length} are taken")
    return rep

