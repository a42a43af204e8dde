"""Queries: lease (with a TTL and a long poll), answer (validated, idempotent) and release.
The rules are in ``server.jobs.queries``; these routes parse, call it and shape the answer."""

from __future__ import annotations

import contextlib
import json
import urllib.parse

from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from starlette.concurrency import run_in_threadpool

from ..errors import Invalid
from ..jobs import queries, withdrawals
from ..jobs.queries import GivenAnswer, GivenDemonstration
from ..jobs.repeats import repeat_of
from ..vocabulary import QueryKind, QueryStatus
from .auth import CallerDep, JobCallerDep, header_or_body_caller
from .deps import DbDep, ExecutorDep, IdPath, SettingsDep
from .schemas import (
    ERRORS,
    AnswerIn,
    AnswerOut,
    EarlierAnswerOut,
    ErrorOut,
    LeaseOut,
    RepeatOut,
    WithdrawnOut,
)

router = APIRouter(prefix="/api", tags=["queries"], responses=ERRORS)


@router.post("/jobs/{job_id}/queries/lease", response_model=LeaseOut,
             responses={204: {"description": "no open query (after waiting up to `wait` s)"}},
             summary="Lease the next open query of a job (long-poll up to `wait` seconds)")
async def lease(job_id: IdPath, request: Request, who: JobCallerDep, db: DbDep,
                settings: SettingsDep, executor: ExecutorDep,
                wait: float = Query(0.0, ge=0.0, le=3600.0),
                demonstrator: str | None = Query(None, min_length=1, max_length=100,
                                                 description="who leases; one open lease each"),
                ) -> LeaseOut | Response:
    polls = request.app.state.long_polls
    with (polls.hold(who.name, settings.max_long_polls_per_token, "long polls") if wait > 0
          else contextlib.nullcontext()):
        got = await queries.lease(db, job_id, queries.holder_of(who, demonstrator), settings,
                                  wait, executor.wakeups, request.is_disconnected, who.name)
    if got is None:
        return Response(status_code=status.HTTP_204_NO_CONTENT)
    out = LeaseOut.model_validate(got, from_attributes=True)
    if got.kind == QueryKind.CONFIRM:
        r = await run_in_threadpool(repeat_of, db, got.id)
        if r is not None:
            out.repeat = RepeatOut(earlier=[EarlierAnswerOut(seq=e.seq, accepted=e.accepted)
                                            for e in r.earlier],
                                   vote=r.vote, max_votes=r.max_votes, at_most_left=r.at_most_left)
    return out


@router.post("/queries/{query_id}/answer", response_model=AnswerOut,
             summary="Answer a query (idempotent for the same answer)")
def answer(query_id: IdPath, body: AnswerIn, who: CallerDep, db: DbDep, settings: SettingsDep,
           executor: ExecutorDep,
           demonstrator: str | None = Query(None, min_length=1, max_length=100)) -> AnswerOut:
    given = GivenAnswer(accepted=body.accepted, completed_at=body.completed_at,
                        demonstrations=[GivenDemonstration(d.start, d.actions)
                                        for d in body.demonstrations],
                        confirmed=body.confirmed)
    taken = queries.answer(db, query_id, given, who, demonstrator, settings)
    if taken.new:
        executor.notify_answer(taken.job_id, taken.answer_id)
    return AnswerOut(query_id=taken.query_id, accepted=taken.accepted,
                     completed_at=taken.completed_at, demonstrations=taken.demonstrations,
                     status=QueryStatus.ANSWERED)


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
            raise Invalid("the body is not JSON") from None
        if not isinstance(data, dict):
            raise Invalid("the body must be a JSON object")
    elif kind in ("application/x-www-form-urlencoded", "text/plain"):
        try:
            pairs = urllib.parse.parse_qsl(raw.decode("utf-8"), keep_blank_values=True,
                                           strict_parsing=True, max_num_fields=4)
        except (ValueError, UnicodeDecodeError):
            raise Invalid("the body is not a form (token=...&demonstrator=...)") from None
        data = {}
        for k, v in pairs:
            if k in data:
                raise Invalid(f"{k!r} is given twice")
            data[k] = v
    else:
        raise HTTPException(status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
                            "send JSON or a form (application/x-www-form-urlencoded)")
    unknown = sorted(set(data) - set(RELEASE_BODY["properties"]))
    if unknown:
        raise Invalid(f"unknown field(s) {unknown}; the fields are: demonstrator, token")
    for key, spec in RELEASE_BODY["properties"].items():
        v = data.get(key)
        if v is not None and (not isinstance(v, str)
                              or not spec["minLength"] <= len(v) <= spec["maxLength"]):
            raise Invalid(f"{key!r} must be a string of {spec['minLength']} to "
                          f"{spec['maxLength']} characters")
    return data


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
async def release(query_id: IdPath, request: Request, db: DbDep, settings: SettingsDep,
                  unsure: bool = Query(False, description=(
                      "\"not sure\": the same demonstrator is not leased this query again for "
                      "`ATIG_UNSURE_HOLD_SECONDS`; anyone else may take it at once"))) -> Response:
    raw = await request.body()
    fields = _release_fields(raw, request.headers.get("content-type", ""))
    who = await header_or_body_caller(request, db, fields.get("token"))
    await run_in_threadpool(queries.release, db, query_id, who, fields.get("demonstrator"),
                            settings.unsure_hold_seconds if unsure else None)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post("/queries/{query_id}/withdraw", response_model=WithdrawnOut,
             summary="Take back your answer to a query",
             description=(
                 "Only the token that gave the answer, and only while the job runs. The vote "
                 "leaves the ballot without counting as an error (a demonstration's "
                 "demonstrations leave the training data), the session goes on from the "
                 "ballot as it is then, and what the query asked may be asked again. The "
                 "answer stays stored, marked withdrawn. The same request again: 200, "
                 "nothing changes. 403 for another token; 409 for a query with no answer, or "
                 "a job that has ended."))
def withdraw(query_id: IdPath, who: CallerDep, db: DbDep, executor: ExecutorDep) -> WithdrawnOut:
    got = withdrawals.withdraw(db, query_id, who)
    if got.new:
        executor.notify_answer(got.job_id)  # its next step takes the withdrawal
    return WithdrawnOut(query_id=got.query_id)
