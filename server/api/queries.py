"""Queries: lease (with a TTL and a long poll) and answer (validated, idempotent)."""

from __future__ import annotations

import asyncio
import datetime as dt
import hashlib
import json
import time
import urllib.parse

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response, status
from sqlalchemy import and_, func, or_, select, update
from starlette.concurrency import run_in_threadpool

from ..db.models import AnswerRow, DemonstrationRow, HypothesisRow, Job, JobEvent, utcnow
from ..db.models import Query as QueryRow
from ..jobs.state import UNFINISHED
from ..learning.atig import accepts_permanently
from ..learning.dfa import DFA
from ..learning.world import ReplayError, check_demonstration
from ..settings import Settings
from .auth import PRINCIPAL_SCOPE_KEY, Principal, authenticate, principal
from .deps import IdPath, db_of, get_job, get_map, runner_of, settings_of, world_of
from .schemas import ERRORS, AnswerIn, AnswerOut, ErrorOut, LeaseOut

#: demonstrations an answer may carry beyond those its query wants
MORE_DEMONSTRATIONS = 10

router = APIRouter(prefix="/api", tags=["queries"], responses=ERRORS)


def _lease_once(db, job_id: str, holder: str, ttl: float, gated: bool) -> LeaseOut | None:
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
            return _lease_out(mine)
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
                return _lease_out(s.get(QueryRow, cand))
        return None


def _lease_out(q: QueryRow) -> LeaseOut:
    return LeaseOut(id=q.id, seq=q.seq, kind=q.kind, word=q.word,
                    demonstrations_wanted=q.demonstrations_wanted, start=q.start,
                    hypothesis_id=q.hypothesis_id,
                    lease_expires_at=q.lease_expires_at, purpose=q.purpose, reason=q.reason)


@router.post("/jobs/{job_id}/queries/lease", response_model=LeaseOut,
             responses={204: {"description": "no open query (after waiting up to `wait` s)"}},
             summary="Lease the next open query of a job (long-poll up to `wait` seconds)")
async def lease(job_id: IdPath, request: Request, who: Principal = Depends(principal),
                wait: float = Query(0.0, ge=0.0, le=3600.0),
                demonstrator: str | None = Query(None, min_length=1, max_length=100,
                                                 description="who leases; one open lease each"),
                ) -> LeaseOut | Response:
    who.require_job(job_id)
    settings = request.app.state.settings
    db = db_of(request)
    holder = f"{who.name}/{demonstrator or 'default'}"
    runner = runner_of(request)
    deadline = time.monotonic() + min(wait, settings.max_long_poll_seconds)
    while True:
        ev = runner.queries_event(job_id) if runner is not None else None
        got = await run_in_threadpool(_lease_once, db, job_id, holder, settings.lease_ttl_seconds,
                                      runner is not None)
        if got is not None:
            return got
        left = deadline - time.monotonic()
        if left <= 0 or await request.is_disconnected():
            return Response(status_code=status.HTTP_204_NO_CONTENT)
        try:
            if ev is not None:
                await asyncio.wait_for(ev.wait(), timeout=min(left, 1.0))
            else:
                await asyncio.sleep(min(left, 0.5))
        except TimeoutError:
            pass


def _digest(body: AnswerIn) -> str:
    fields = body.model_dump()
    if not fields["confirmed"]:
        del fields["confirmed"]  # digests of answers stored before the flag existed still match
    canon = json.dumps(fields, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canon.encode()).hexdigest()


def _unprocessable(detail) -> HTTPException:
    return HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail)


def _answer(db, query_id: str, body: AnswerIn, who: Principal, demonstrator: str | None,
            limits: Settings):
    d = _digest(body)
    with db.session() as s:
        q = s.get(QueryRow, query_id)
        if q is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no query {query_id!r}")
        who.require_job(q.job_id)
        if q.status == "answered":
            prev = s.scalar(select(AnswerRow).where(AnswerRow.query_id == q.id))
            if prev is not None and prev.digest == d:
                n = len(body.demonstrations)
                return AnswerOut(query_id=q.id, accepted=prev.accepted,
                                 completed_at=prev.completed_at, demonstrations=n,
                                 status="answered"), False, q.job_id
            raise HTTPException(status.HTTP_409_CONFLICT,
                                "this query was already answered differently")
        job = s.get(Job, q.job_id)
        if q.status == "obsolete" or job.status not in UNFINISHED:
            raise HTTPException(status.HTTP_409_CONFLICT,
                                "this query is closed: the job no longer needs it")
        free = q.kind in ("demonstrate", "alternative")  # the demonstrator picks the word
        word = None if free else tuple(q.word or ())
        if q.kind == "alternative":
            if body.completed_at is not None:
                raise _unprocessable("completed_at does not apply to an alternative")
            if not body.accepted and body.demonstrations:
                raise _unprocessable("accepted=false says there is no other way: it takes no "
                                     "demonstrations")
        if q.kind == "demonstrate":
            if not body.accepted:
                raise _unprocessable("a free demonstration answers accepted=true with at least "
                                     "one demonstration of the task done")
            if body.completed_at is not None:
                raise _unprocessable("completed_at does not apply to a free demonstration")
        if body.completed_at is not None:
            if not body.accepted:
                raise _unprocessable("completed_at goes with accepted=true only")
            if word is not None and not 0 <= body.completed_at <= len(word):
                raise _unprocessable(f"completed_at must be between 0 and {len(word)}, the "
                                     "word's length")
        n = len(body.demonstrations)
        if body.accepted:
            # the query says how many the learner needs (often none: a click is the whole
            # answer); a demonstrator may always give more, up to a few
            cap = max(q.demonstrations_wanted, MORE_DEMONSTRATIONS)
            if q.demonstrations_wanted and n < 1:
                raise _unprocessable(f"this query asks for {q.demonstrations_wanted} "
                                     "demonstration(s) with a yes: give at least one")
            if n > cap:
                raise _unprocessable(f"at most {cap} demonstrations per answer, got {n}")
        elif n:
            raise _unprocessable("a rejected word takes no demonstrations")
        if word == () and body.accepted and not body.confirmed:
            raise _unprocessable({
                "reason": "confirmation needed",
                "message": "a yes to the empty word says the task is complete before any "
                           "subgoal is visited, so every sequence completes it; if that is "
                           "what you mean, send the same answer with \"confirmed\": true"})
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
            raise HTTPException(status.HTTP_409_CONFLICT,
                                "this query is closed: the job has ended")
        s.add(JobEvent(job_id=q.job_id, kind="answer",
                       data={"query_id": q.id, "kind": q.kind, "word": q.word,
                             "accepted": body.accepted, "demonstrations": n}))
        return AnswerOut(query_id=q.id, accepted=body.accepted, completed_at=body.completed_at,
                         demonstrations=n, status="answered"), True, q.job_id


def _missed_by_hypothesis(s, q: QueryRow, replays) -> None:
    """An alternative must be a way the named hypothesis misses: 422 for one it accepts."""
    row = s.get(HypothesisRow, q.hypothesis_id) if q.hypothesis_id is not None else None
    if row is None:
        return
    hyp = DFA.from_json(row.dfa)
    for i, rep in enumerate(replays):
        if accepts_permanently(hyp, rep.word):
            raise _unprocessable({
                "demonstration": i, "step": -1, "reason": "already accepted",
                "message": f"demonstration {i}: visiting {list(rep.word)} completes the task "
                           f"in hypothesis {row.iteration} too; show a way it misses, or "
                           "answer accepted=false if there is none"})


def _replay(world, i: int, demo, word: tuple[int, ...] | None, limits: Settings):
    """Replay one demonstration within the limits; 422 naming the step where it went wrong."""
    def refuse(step: int, reason: str, message: str) -> HTTPException:
        return _unprocessable({"demonstration": i, "step": step, "reason": reason,
                               "message": f"demonstration {i}: {message}"})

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


@router.post("/queries/{query_id}/answer", response_model=AnswerOut,
             summary="Answer a query (idempotent for the same answer)")
def answer(query_id: IdPath, body: AnswerIn, request: Request,
           who: Principal = Depends(principal),
           demonstrator: str | None = Query(None, min_length=1, max_length=100)) -> AnswerOut:
    out, new, job_id = _answer(db_of(request), query_id, body, who, demonstrator,
                               settings_of(request))
    runner = runner_of(request)
    if new and runner is not None:
        runner.notify_answer(job_id)
    return out


# -- release: a page that closes hands its question back ---------------------------------------
#: what a release body may hold: the bearer token (see below) and the lease's demonstrator name
RELEASE_BODY = {
    "type": "object", "additionalProperties": False,
    "properties": {
        "token": {"type": "string", "minLength": 1, "maxLength": 512,
                  "description": "the token, when no Authorization header can be sent"},
        "demonstrator": {"type": "string", "minLength": 1, "maxLength": 100,
                         "description": "the name the lease was taken with"}},
}


def _release_fields(raw: bytes, content_type: str) -> dict[str, str]:
    """The body's fields (JSON object, or a form); 415/422 for anything else."""
    kind = content_type.split(";", 1)[0].strip().lower()
    if not raw.strip():
        return {}
    if kind == "application/json":
        try:
            data = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            raise _unprocessable("the body is not JSON") from None
        if not isinstance(data, dict):
            raise _unprocessable("the body must be a JSON object")
    elif kind in ("application/x-www-form-urlencoded", "text/plain"):
        try:
            pairs = urllib.parse.parse_qsl(raw.decode("utf-8"), keep_blank_values=True,
                                           strict_parsing=True, max_num_fields=4)
        except (ValueError, UnicodeDecodeError):
            raise _unprocessable("the body is not a form (token=...&demonstrator=...)") from None
        data = {}
        for k, v in pairs:
            if k in data:
                raise _unprocessable(f"{k!r} is given twice")
            data[k] = v
    else:
        raise HTTPException(status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
                            "send JSON or a form (application/x-www-form-urlencoded)")
    unknown = sorted(set(data) - set(RELEASE_BODY["properties"]))
    if unknown:
        raise _unprocessable(f"unknown field(s) {unknown}; the fields are: demonstrator, token")
    for key, spec in RELEASE_BODY["properties"].items():
        v = data.get(key)
        if v is not None and (not isinstance(v, str)
                              or not spec["minLength"] <= len(v) <= spec["maxLength"]):
            raise _unprocessable(f"{key!r} must be a string of {spec['minLength']} to "
                                 f"{spec['maxLength']} characters")
    return data


def _release(db, query_id: str, who: Principal, demonstrator: str | None) -> None:
    with db.session() as s:
        q = s.get(QueryRow, query_id)
        if q is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no query {query_id!r}")
        who.require_job(q.job_id)
        if q.status != "open":
            raise HTTPException(status.HTTP_409_CONFLICT, f"this query is {q.status}: there is "
                                                          "no lease to release")
        holder, expires = q.lease_holder, q.lease_expires_at
        if holder is None or expires is None or expires <= utcnow():
            return  # nobody holds it: nothing to do
        if demonstrator is not None:
            mine = holder == f"{who.name}/{demonstrator}"
        else:
            mine = who.admin or holder.startswith(f"{who.name}/")
        if not mine:
            raise HTTPException(status.HTTP_409_CONFLICT,
                                "another demonstrator holds this query's lease")
        # only the lease read here: one answered or re-leased meanwhile is left alone
        res = s.execute(update(QueryRow).where(
            QueryRow.id == q.id, QueryRow.status == "open", QueryRow.lease_holder == holder,
            QueryRow.lease_expires_at == expires).values(lease_holder=None, lease_expires_at=None))
        if res.rowcount != 1:
            s.rollback()
            raise HTTPException(status.HTTP_409_CONFLICT,
                                "the query changed meanwhile (answered, or leased again)")


@router.post("/queries/{query_id}/release", status_code=status.HTTP_204_NO_CONTENT,
             response_class=Response,
             responses={204: {"description": "released (or nobody held it)"},
                        415: {"model": ErrorOut, "description": "neither JSON nor a form"}},
             summary="Hand a leased query back at once (a page that closes or hides)",
             # the bearer token, or none (then the body's token)
             openapi_extra={"security": [{"HTTPBearer": []}, {}],
                            "requestBody": {"required": False, "content": {
                 "application/json": {"schema": RELEASE_BODY},
                 "application/x-www-form-urlencoded": {"schema": RELEASE_BODY}}}},
             description=(
                 "Clears the lease (one conditional UPDATE), so the query goes to the next "
                 "demonstrator who asks, without waiting for the lease to expire. Only the lease "
                 "holder's token may release it: the job's demonstrator token (with the "
                 "`demonstrator` name the lease was taken with, if given) or the admin token. "
                 "204 also when nobody held it; 409 when the query is closed or someone else "
                 "holds it.\n\n"
                 "The token may come in the body (`token`), for this operation only: a page "
                 "that closes can only send `navigator.sendBeacon`, which cannot set an "
                 "Authorization header, and a token in the URL would reach logs. With an "
                 "Authorization header as well, the two must be the same token."))
async def release(query_id: IdPath, request: Request) -> Response:
    raw = await request.body()
    fields = _release_fields(raw, request.headers.get("content-type", ""))
    body_token = fields.get("token")
    header = request.headers.get("authorization")
    db = db_of(request)
    if header is not None:
        scheme, _, given = header.partition(" ")
        given = given.strip()
        if body_token is not None and body_token != given:
            raise HTTPException(status.HTTP_401_UNAUTHORIZED,
                                "the body's token is not the bearer token",
                                headers={"WWW-Authenticate": "Bearer"})
        found = request.scope.get(PRINCIPAL_SCOPE_KEY)
        who = found if isinstance(found, Principal) else None
        if who is None and scheme.lower() == "bearer" and given:
            who = await run_in_threadpool(authenticate, db, given)
    elif body_token is not None:
        who = await run_in_threadpool(authenticate, db, body_token)
    else:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED,
                            "missing token (an Authorization header, or `token` in the body)",
                            headers={"WWW-Authenticate": "Bearer"})
    if who is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "unknown token",
                            headers={"WWW-Authenticate": "Bearer"})
    await run_in_threadpool(_release, db, query_id, who, fields.get("demonstrator"))
    return Response(status_code=status.HTTP_204_NO_CONTENT)
