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
from collections.abc import Awaitable, Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields
from functools import partial
from typing import Any

import anyio.to_thread
from sqlalchemy import (
    Connection,
    Executable,
    Select,
    Update,
    and_,
    bindparam,
    case,
    exists,
    func,
    insert,
    not_,
    or_,
    select,
    update,
)
from sqlalchemy.orm import Session

from ..db.models import AnswerRow, DemonstrationRow, HypothesisRow, Job, JobEvent, utcnow
from ..db.models import Query as QueryRow
from ..db.session import Database
from ..errors import Conflict, Invalid, NotFound
from ..learning.dfa import DFA
from ..learning.world import Replay
from ..settings import Settings
from ..vocabulary import UNFINISHED, KindSpec, QueryKind, QueryStatus, Reason
from .events import Answered, row
from .replays import GivenDemonstration, check_demonstrations
from .service import Caller, authorize, task_of, world_for
from .wakeups import QueryWakeups

#: demonstrations an answer may carry beyond those its query wants
MORE_DEMONSTRATIONS = 10


def _get_query(s: Session, query_id: str, who: Caller) -> QueryRow:
    q = s.get(QueryRow, query_id)
    if q is None:
        raise NotFound(f"no query {query_id!r}")
    authorize(who, q.job_id)
    return q


# -- leases ----------------------------------------------------------------------------------
#: the longest lease holder's name the queries table takes
HOLDER_LENGTH = 128


def holder_of(who: Caller, demonstrator: str | None) -> str:
    """The lease holder's name: the token's, and the demonstrator's behind it (a name too long
    for the column is cut, with a digest of the whole, so each name still has one holder)."""
    holder = f"{who.name}/{demonstrator or 'default'}"
    if len(holder) <= HOLDER_LENGTH:
        return holder
    tag = hashlib.sha256(holder.encode()).hexdigest()[:12]
    return f"{holder[:HOLDER_LENGTH - 13]}~{tag}"


#: a long poll looks again at least this often even when nothing wakes it (a lease handed
#: back in another web process is the one change no wake-up announces)
LEASE_RECHECK_SECONDS = 5.0
#: without a runner in this process nothing wakes a long poll: it looks this often
LEASE_POLL_SECONDS = 0.5


@dataclass(frozen=True)
class LeasedQuery:
    """A query as its lease hands it out."""

    id: str
    seq: int
    kind: str
    word: list[int] | None
    demonstrations_wanted: int
    start: list[int] | None
    hypothesis_id: int | None
    lease_expires_at: dt.datetime
    purpose: str
    reason: str | None


@dataclass(frozen=True)
class LeaseAttempt:
    """What one try at a lease found: the query leased, or why there was none."""

    query: LeasedQuery | None = None
    #: the job has ended: it will ask nothing more
    over: bool = False
    #: when the soonest lease someone else holds on one of the job's open queries runs out
    next_free: dt.datetime | None = None


def _lease_statements(gated: bool) -> tuple[Update, Select]:
    """The lease's two statements, built once (building and keying a statement each time
    cost more CPU than running it): the claim, and what to say when there was none to claim.
    Parameters: ``b_job``, ``b_holder``, ``b_now``, ``b_expires``."""
    q, j, a = QueryRow.__table__.c, Job.__table__.c, AnswerRow.__table__.c
    job, holder, now = bindparam("b_job"), bindparam("b_holder"), bindparam("b_now")
    mine = and_(q.lease_holder == holder, q.lease_expires_at > now)
    # a word asked again that needs another person's vote is not the voters' who gave one
    allowed = or_(q.not_for.is_(None), not_(q.not_for.like(bindparam("b_barred"), escape="/")))
    free = or_(q.lease_expires_at.is_(None), q.lease_expires_at <= now)
    # a query the holder handed back as "not sure" is not theirs again for a while (spelled
    # without NOT: a NULL column must read as "not handed back")
    not_unsure = or_(q.unsure_holder.is_(None), q.unsure_holder != holder,
                     q.unsure_until.is_(None), q.unsure_until <= now)
    takeable = and_(q.job_id == job, q.status == QueryStatus.OPEN, allowed,
                    or_(mine, and_(free, not_unsure)))
    runs = and_(j.id == job, j.status.in_(UNFINISHED))
    if gated:
        newest = select(func.max(a.id)).where(a.job_id == job)
        runs = and_(runs, func.coalesce(newest.scalar_subquery(), 0) <= j.answers_seen)
    # the holder's own open lease first, then the lowest seq; on PostgreSQL a query another
    # transaction holds is skipped, not waited for
    pick = (select(q.id).where(takeable, exists().where(runs))
            .order_by(case((mine, 0), else_=1), q.seq).limit(1)
            .with_for_update(of=QueryRow.__table__, skip_locked=True))
    claim = (update(QueryRow.__table__).where(q.id == pick.scalar_subquery(), takeable)
             .values(lease_holder=holder, lease_expires_at=bindparam("b_expires"))
             .returning(*(q[f.name] for f in fields(LeasedQuery))))
    soonest = select(func.min(q.lease_expires_at)).where(
        q.job_id == job, q.status == QueryStatus.OPEN, q.lease_expires_at > now)
    state = select(j.status, soonest.scalar_subquery()).where(j.id == job)
    return claim, state


_LEASE = {gated: _lease_statements(gated) for gated in (False, True)}


def barred_pattern(voter: str) -> str:
    """The LIKE pattern (escape ``/``) that finds ``voter`` in a query's ``not_for`` list."""
    quoted = json.dumps(voter)
    return "%" + quoted.replace("/", "//").replace("%", "/%").replace("_", "/_") + "%"


def not_for_of(voters: Iterable[str]) -> str | None:
    """A query's ``not_for`` column for these voters (None: anyone may answer)."""
    voters = sorted(voters)
    return json.dumps(voters) if voters else None


def barred(not_for: str | None, voter: str) -> bool:
    """Whether a query's ``not_for`` column names ``voter`` (what :func:`barred_pattern`
    finds in SQL)."""
    return not_for is not None and voter in json.loads(not_for)


def lease_once(db: Database, job_id: str, holder: str, ttl: float, gated: bool,
               voter: str = "") -> LeaseAttempt:
    """The holder's open lease, renewed, or else the next free open query ``voter`` may
    answer, claimed for ``ttl`` seconds — one conditional UPDATE, so two demonstrators never
    both win. Nothing while the job has ended or, ``gated``, while the runner has answers it
    has not acted on yet: a query open now may be implied or no longer needed once it has."""
    claim, state = _LEASE[gated]
    now = utcnow()
    args = {"b_job": job_id, "b_holder": holder, "b_now": now,
            "b_expires": now + dt.timedelta(seconds=ttl), "b_barred": barred_pattern(voter)}
    with db.engine.begin() as c:
        got = c.execute(claim, args).one_or_none()
        if got is not None:
            return LeaseAttempt(query=LeasedQuery(*got))
        row = c.execute(state, args).one_or_none()  # none to take: may one come, and when?
    if row is None:
        raise NotFound(f"no job {job_id!r}")
    status, next_free = row
    return LeaseAttempt(over=status not in UNFINISHED, next_free=next_free)


async def lease(db: Database, job_id: str, holder: str, limits: Settings, wait: float,
                wakeups: QueryWakeups | None,
                gone: Callable[[], Awaitable[bool]], voter: str = "") -> LeasedQuery | None:
    """:func:`lease_once`, retried for up to ``wait`` seconds (at most the long-poll limit)
    until a query is free; None at once for a job that has ended. ``wakeups`` are the
    runner's (None: no runner here, so poll); ``gone`` says the caller stopped waiting."""
    deadline = time.monotonic() + min(wait, limits.max_long_poll_seconds)
    timed_out = False
    while True:
        ev = wakeups.event(job_id) if wakeups is not None else None
        unacted = wakeups.unacted(job_id) if wakeups is not None else 0.0
        left = deadline - time.monotonic()
        if unacted and left > 0 and not timed_out:
            # an answer stored here is not acted on yet, so the gate is shut: wait for the
            # step's announcement a while (the database decides after a wait that heard
            # none, and whenever the caller can't wait)
            got = LeaseAttempt()
        else:
            unacted = 0.0
            got = await anyio.to_thread.run_sync(partial(
                lease_once, db, job_id, holder, limits.lease_ttl_seconds, ev is not None,
                voter))
            if got.query is not None:
                return got.query
            left = deadline - time.monotonic()
            if got.over or left <= 0:
                return None
        if await gone():
            return None
        pause = min(left, LEASE_RECHECK_SECONDS if ev is not None else LEASE_POLL_SECONDS)
        if unacted:
            pause = min(pause, unacted)
        if got.next_free is not None:  # nothing announces a lease running out: look then
            pause = min(pause, max((got.next_free - utcnow()).total_seconds(), 0.0) + 0.01)
        timed_out = False
        try:
            if ev is not None:
                await asyncio.wait_for(ev.wait(), timeout=pause)
            else:
                await asyncio.sleep(pause)
        except TimeoutError:
            timed_out = True


def release(db: Database, query_id: str, who: Caller, demonstrator: str | None,
            unsure_for: float | None = None) -> None:
    """Clear the caller's lease on an open query (nothing to do when nobody holds it);
    Conflict when the query is closed, someone else holds it, or it changed meanwhile.
    ``unsure_for``: "not sure", so the same holder isn't leased it for that many seconds."""
    with db.session() as s:
        q = _get_query(s, query_id, who)
        if q.status != QueryStatus.OPEN:
            raise Conflict(f"this query is {q.status}: there is no lease to release")
        holder, expires = q.lease_holder, q.lease_expires_at
        if holder is None or expires is None or expires <= utcnow():
            return  # nobody holds it: nothing to do
        if demonstrator is not None:
            mine = holder == holder_of(who, demonstrator)
        else:
            mine = who.admin or holder.startswith(f"{who.name}/")
        if not mine:
            raise Conflict("another demonstrator holds this query's lease")
        # only the lease read here: one answered or re-leased meanwhile is left alone
        res = s.execute(update(QueryRow).where(
            QueryRow.id == q.id, QueryRow.status == QueryStatus.OPEN, QueryRow.lease_holder == holder,
            QueryRow.lease_expires_at == expires).values(
                lease_holder=None, lease_expires_at=None,
                **({} if unsure_for is None else {
                    "unsure_holder": holder,
                    "unsure_until": utcnow() + dt.timedelta(seconds=unsure_for)})))
        if res.rowcount != 1:
            s.rollback()
            raise Conflict("the query changed meanwhile (answered, or leased again)")


# -- answers ---------------------------------------------------------------------------------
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
    #: the stored answer's id (the order the job takes its answers in); None for a repeat
    answer_id: int | None = None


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


@dataclass(frozen=True)
class _Answering:
    """What answering a query needs of it and of its job."""

    id: str
    job_id: str
    kind: str
    word: list[int] | None
    status: str
    demonstrations_wanted: int
    hypothesis_id: int | None
    job_status: str
    map_id: str
    #: the job's task given outright ("irl"; stored JSON), or None
    task: dict[str, Any] | None
    #: the voters who can't answer it (JSON list), or None
    not_for: str | None


def _answer_statements() -> dict[str, Executable]:
    """The answer's statements, built once (parameters ``b_query``, ``b_job``)."""
    q, j, a = QueryRow.__table__.c, Job.__table__.c, AnswerRow.__table__.c
    query, job = bindparam("b_query"), bindparam("b_job")
    return {
        "read": select(q.id, q.job_id, q.kind, q.word, q.status, q.demonstrations_wanted,
                       q.hypothesis_id, j.status, j.map_id, j.task, q.not_for)
        .join_from(QueryRow.__table__, Job.__table__, j.id == q.job_id).where(q.id == query),
        "previous": select(a.accepted, a.completed_at, a.digest).where(a.query_id == query),
        # of two answers racing for a query one takes it; the other waits for the row, then
        # finds it taken
        "take": update(QueryRow.__table__).where(q.id == query, q.status == QueryStatus.OPEN)
        .values(status=QueryStatus.ANSWERED),
        "store": insert(AnswerRow.__table__).returning(a.id),
        "demonstrations": insert(DemonstrationRow.__table__),
        # counted only while the job still runs: a job that the runner finished meanwhile
        # refuses the answer instead of gaining it after the end
        "count": update(Job.__table__).where(j.id == job, j.status.in_(UNFINISHED))
        .values(questions_answered=j.questions_answered + 1),
        "event": insert(JobEvent.__table__),
    }


_ANSWER = _answer_statements()


def answer(db: Database, query_id: str, body: GivenAnswer, who: Caller, demonstrator: str | None,
           limits: Settings) -> AnswerTaken:
    """Check the answer against its query and the map (each demonstration replayed), store it
    with its demonstrations and count it, all only while the job still runs. The same answer
    again is taken as it was; a different one is a Conflict."""
    d = answer_digest(body)
    n = len(body.demonstrations)
    ids = {"b_query": query_id}
    with db.engine.begin() as c:
        found = c.execute(_ANSWER["read"], ids).one_or_none()
        if found is None:
            raise NotFound(f"no query {query_id!r}")
        q = _Answering(*found)
        authorize(who, q.job_id)
        if q.status == QueryStatus.ANSWERED:
            return _answered_before(c, q, d, n)
        if q.status == QueryStatus.OBSOLETE or q.job_status not in UNFINISHED:
            raise Conflict("this query is closed: the job no longer needs it")
        if barred(q.not_for, who.name):
            raise Conflict("this word needs another person's answer (the job's "
                           "min_demonstrators): you have answered it already")
        spec = QueryKind(q.kind).spec
        word = tuple(q.word or ()) if spec.word else None  # else the demonstrator picks it
        _check_answer(q, spec, body, word)
        world = world_for(c, q.map_id)
        replays = check_demonstrations(world, body.demonstrations, word, limits,
                                       task_of(q.task, world))
        if spec.hypothesis:
            _missed_by_hypothesis(c, q, replays)
        if c.execute(_ANSWER["take"], ids).rowcount != 1:
            if c.execute(_ANSWER["read"], ids).one().status == QueryStatus.ANSWERED:
                return _answered_before(c, q, d, n)
            raise Conflict("this query is closed: the job no longer needs it")
        answer_id = c.execute(_ANSWER["store"], {
            "query_id": q.id, "job_id": q.job_id, "accepted": body.accepted,
            "completed_at": body.completed_at, "digest": d,
            # a named token is who answered, never a name the caller gives
            "demonstrator": who.name if who.demonstrator else demonstrator or who.name,
            "voter": who.name,
        }).scalar_one()
        if body.demonstrations:
            c.execute(_ANSWER["demonstrations"], [
                {"job_id": q.job_id, "answer_id": answer_id, "start_row": demo.start[0],
                 "start_col": demo.start[1], "actions": list(demo.actions),
                 "word": list(rep.word)}
                for demo, rep in zip(body.demonstrations, replays, strict=True)])
        if c.execute(_ANSWER["count"], {"b_job": q.job_id}).rowcount != 1:
            raise Conflict("this query is closed: the job has ended")  # rolls all this back
        c.execute(_ANSWER["event"], row(q.job_id, Answered(q.id, QueryKind(q.kind), q.word,
                                                           body.accepted, n)))
    return AnswerTaken(query_id=q.id, job_id=q.job_id, accepted=body.accepted,
                       completed_at=body.completed_at, demonstrations=n, new=True,
                       answer_id=answer_id)


def _answered_before(c: Connection, q: _Answering, digest: str, n: int) -> AnswerTaken:
    """The answer ``q`` holds, if it is the one given again (digest ``digest``); Conflict
    for a different one."""
    prev = c.execute(_ANSWER["previous"], {"b_query": q.id}).one_or_none()
    if prev is not None and prev.digest == digest:
        return AnswerTaken(query_id=q.id, job_id=q.job_id, accepted=prev.accepted,
                           completed_at=prev.completed_at, demonstrations=n, new=False)
    raise Conflict("this query was already answered differently")


def _check_answer(q: _Answering, spec: KindSpec, body: GivenAnswer,
                  word: tuple[int, ...] | None) -> None:
    """The answer's fields against what the query's kind takes (Invalid when they don't)."""
    n = len(body.demonstrations)
    if body.completed_at is not None:
        if word is None:
            raise Invalid(f"completed_at counts a word's subgoals, and this {spec.label!r} "
                          "query has no word")
        if not body.accepted:
            raise Invalid("completed_at goes with accepted=true only")
        if not 0 <= body.completed_at <= len(word):
            raise Invalid(f"completed_at must be between 0 and {len(word)}, the "
                          "word's length")
    if not body.accepted:
        if spec.no is None:
            raise Invalid(f"this {spec.label!r} query answers accepted=true with at least "
                          "one demonstration of the task done")
        if n:
            raise Invalid(f"accepted=false ({spec.no.lower()}) takes no demonstrations")
        return
    # the query says how many the learner needs (often none: a click is the whole answer);
    # a demonstrator may always give more, up to a few
    cap = max(q.demonstrations_wanted, MORE_DEMONSTRATIONS)
    if (q.demonstrations_wanted or spec.demonstration_required) and n < 1:
        raise Invalid(f"this query asks for {max(q.demonstrations_wanted, 1)} "
                      "demonstration(s) with a yes: give at least one")
    if n > cap:
        raise Invalid(f"at most {cap} demonstrations per answer, got {n}")
    if word == () and not body.confirmed:
        raise Invalid("a yes to the empty word says the task is complete before any "
                      "subgoal is visited, so every sequence completes it; if that is "
                      "what you mean, send the same answer with \"confirmed\": true",
                      code=Reason.CONFIRMATION_NEEDED, reason="confirmation needed")


def _missed_by_hypothesis(c: Connection, q: _Answering, replays: list[Replay]) -> None:
    """An alternative must be a way the named hypothesis misses: Invalid for one it accepts."""
    h = HypothesisRow.__table__.c
    row = None if q.hypothesis_id is None else c.execute(
        select(h.dfa, h.iteration).where(h.id == q.hypothesis_id)).one_or_none()
    if row is None:
        return
    hyp = DFA.from_json(row.dfa)
    for i, rep in enumerate(replays):
        if hyp.completes(rep.word):
            raise Invalid(f"demonstration {i}: visiting {list(rep.word)} completes the task "
                          f"in hypothesis {row.iteration} too; show a way it misses, or "
                          "answer accepted=false if there is none",
                          code=Reason.ALREADY_ACCEPTED, demonstration=i, step=-1,
                          reason="already accepted", hypothesis=row.iteration)
