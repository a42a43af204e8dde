"""Jobs: start, monitor (REST and Server-Sent Events), cancel, results."""

from __future__ import annotations

import base64
import io
import logging
import re
from collections.abc import AsyncIterator
from typing import Annotated, Literal

import numpy as np
import torch
from fastapi import APIRouter, Depends, Header, HTTPException, Path, Query, Request, status
from fastapi.responses import Response
from fastapi.sse import EventSourceResponse, ServerSentEvent
from sqlalchemy import func, select
from starlette.concurrency import run_in_threadpool

from ..db.models import (
    AnswerRow,
    DemonstrationRow,
    HypothesisRow,
    Job,
    JobEvent,
    ModelRow,
)
from ..db.models import Query as QueryRow
from ..jobs.runner import cancel_job
from ..jobs.state import job_effort, params_from_job
from ..learning.atig import memory_for
from ..learning.describe import describe
from ..learning.dfa import DFA
from ..learning.evaluate import policy_on, score, task_judge
from ..learning.mapgen import generate_map
from ..learning.svg import dfa_svg
from ..learning.training import TrainingState
from .auth import Principal, digest, new_token, principal
from .deps import MAX_DB_INT, IdPath, db_of, get_job, get_map, runner_of, settings_of, world_of
from .schemas import (
    ERRORS,
    ERRORS_AS_JSON,
    DemonstrationOut,
    DescriptionOut,
    EvaluationIn,
    EvaluationOut,
    HypothesisOut,
    JobCreate,
    JobCreated,
    JobOut,
    JobParams,
    QueryOut,
)
from .streams import EventHub, StreamLimitReached

log = logging.getLogger("atig")
router = APIRouter(prefix="/api/jobs", tags=["jobs"], responses=ERRORS)
#: what a Last-Event-ID may hold (the id of an event: its digits)
EVENT_ID = r"^[0-9]{1,19}$"
#: routes about jobs in general that don't sit under /api/jobs/{job_id}
defaults_router = APIRouter(prefix="/api", tags=["jobs"], responses=ERRORS)


@defaults_router.get("/params", response_model=JobParams,
                     summary="The parameters a job starts with when it names none")
def default_params(who: Principal = Depends(principal)) -> JobParams:
    return JobParams()


def job_out(s, job: Job) -> JobOut:
    counts = dict(s.execute(select(QueryRow.status, func.count()).where(
        QueryRow.job_id == job.id).group_by(QueryRow.status)).all())
    answered = counts.get("answered", 0)
    return JobOut(
        id=job.id, map_id=job.map_id, method=job.method, status=job.status, phase=job.phase,
        iteration=job.iteration, success_ratio=job.success_ratio, history=job.history or [],
        hypothesis_id=job.hypothesis_id, questions_asked=answered + counts.get("open", 0),
        questions_answered=answered, effort=job_effort(s, job.id).to_dict(),
        confirmed_by=((job.ledger or {}).get("finished") or {}).get("confirmed_by") or None,
        error=job.error, params=job.params,
        demonstrations_from=job.demonstrations_from, created_at=job.created_at,
        updated_at=job.updated_at)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=JobCreated,
             summary="Start a job; the response carries its demonstrator token")
def create_job(body: JobCreate, request: Request, who: Principal = Depends(principal)) -> JobCreated:
    who.require_admin()
    with db_of(request).session() as s:
        get_map(s, body.map_id)
        if body.demonstrations_from is not None:
            src = get_job(s, body.demonstrations_from)
            if src.map_id != body.map_id:
                raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT,
                                    "demonstrations_from must be a job on the same map")
        job = Job(map_id=body.map_id, method=body.method, params=body.params.model_dump(),
                  demonstrations_from=body.demonstrations_from, token_hash="", history=[])
        s.add(job)
        s.flush()
        token = f"{job.id}.{new_token()}"
        job.token_hash = digest(token)
        s.add(JobEvent(job_id=job.id, kind="status", data={"status": "queued", "phase": "queued"}))
        s.flush()
        out = job_out(s, job)
    runner = runner_of(request)
    if runner is not None:
        runner.submit(out.id)
    return JobCreated(**out.model_dump(), demonstrator_token=token,
                      answer_url=f"{public_base(request)}/answer/{out.id}#token={token}")


def public_base(request: Request) -> str:
    """Where demonstrators reach this server: the configured ``public_base_url``, else the
    address the request arrived on (never the client-supplied ``Host`` header)."""
    configured = settings_of(request).public_base_url
    if configured:
        return configured.rstrip("/")
    server = request.scope.get("server")
    if not server or server[1] is None:
        return ""  # no address known: a link relative to wherever the caller is
    host, port = server
    host = f"[{host}]" if ":" in host else host
    scheme = "https" if request.scope.get("scheme") == "https" else "http"
    return f"{scheme}://{host}:{port}"


@router.get("", response_model=list[JobOut], summary="All jobs, newest first")
def list_jobs(request: Request, who: Principal = Depends(principal)) -> list[JobOut]:
    who.require_admin()
    with db_of(request).session() as s:
        return [job_out(s, j) for j in s.scalars(select(Job).order_by(Job.created_at.desc()))]


@router.get("/{job_id}", response_model=JobOut, summary="A job's status and history")
def read_job(job_id: IdPath, request: Request, who: Principal = Depends(principal)) -> JobOut:
    who.require_job(job_id)
    with db_of(request).session() as s:
        return job_out(s, get_job(s, job_id))


@router.post("/{job_id}/cancel", response_model=JobOut, summary="Cancel a job at any phase")
def cancel(job_id: IdPath, request: Request, who: Principal = Depends(principal)) -> JobOut:
    who.require_admin()
    db = db_of(request)
    if not cancel_job(db, job_id):  # one conditional update: never races the runner
        with db.session() as s:
            job = get_job(s, job_id)
            raise HTTPException(status.HTTP_409_CONFLICT, f"the job has already {job.status}")
    runner = runner_of(request)
    if runner is not None:
        runner.notify_cancel(job_id)
    with db.session() as s:
        return job_out(s, get_job(s, job_id))


@router.get("/{job_id}/queries", response_model=list[QueryOut], summary="A job's queries")
def list_queries(job_id: IdPath, request: Request, who: Principal = Depends(principal),
                 status_: str | None = Query(None, alias="status")) -> list[QueryOut]:
    who.require_job(job_id)
    with db_of(request).session() as s:
        get_job(s, job_id)
        stmt = select(QueryRow, AnswerRow.accepted).outerjoin(
            AnswerRow, AnswerRow.query_id == QueryRow.id).where(QueryRow.job_id == job_id)
        if status_ is not None:
            stmt = stmt.where(QueryRow.status == status_)
        return [QueryOut(id=q.id, kind=q.kind, word=q.word, status=q.status, purpose=q.purpose,
                         demonstrations_wanted=q.demonstrations_wanted,
                         lease_holder=q.lease_holder, lease_expires_at=q.lease_expires_at,
                         accepted=acc)
                for q, acc in s.execute(stmt.order_by(QueryRow.seq))]


@router.get("/{job_id}/demonstrations", response_model=list[DemonstrationOut],
            summary="Every demonstration the job received")
def list_demonstrations(job_id: IdPath, request: Request,
                        who: Principal = Depends(principal)) -> list[DemonstrationOut]:
    who.require_job(job_id)
    with db_of(request).session() as s:
        get_job(s, job_id)
        rows = s.scalars(select(DemonstrationRow).where(DemonstrationRow.job_id == job_id)
                         .order_by(DemonstrationRow.id))
        return [DemonstrationOut(id=d.id, start=[d.start_row, d.start_col], actions=d.actions,
                                 word=d.word) for d in rows]


@router.get("/{job_id}/hypotheses", response_model=list[HypothesisOut],
            summary="Every hypothesis DFA, by iteration (task-file JSON)")
def list_hypotheses(job_id: IdPath, request: Request,
                    who: Principal = Depends(principal)) -> list[HypothesisOut]:
    who.require_job(job_id)
    with db_of(request).session() as s:
        get_job(s, job_id)
        rows = s.scalars(select(HypothesisRow).where(HypothesisRow.job_id == job_id)
                         .order_by(HypothesisRow.iteration))
        return [HypothesisOut(id=h.id, iteration=h.iteration, dfa=h.dfa,
                              description=_description(h.dfa)) for h in rows]


def _description(dfa_json: dict) -> DescriptionOut | None:
    """The hypothesis in words; None (logged) if it can't be read, so the list still comes."""
    try:
        return DescriptionOut(**describe(DFA.from_json(dfa_json)).to_dict())
    except Exception:  # a description is a courtesy: never a 500 for the whole list
        log.exception("could not describe a hypothesis")
        return None


@router.get("/{job_id}/hypotheses/{iteration}.svg", summary="One hypothesis drawn as SVG",
            response_class=Response,
            responses={200: {"content": {"image/svg+xml": {}}}, **ERRORS_AS_JSON})
def hypothesis_svg(job_id: IdPath, iteration: Annotated[int, Path(ge=0, le=MAX_DB_INT)],
                   request: Request,
                   who: Principal = Depends(principal),
                   direction: Literal["LR", "TB"] = Query(
                       "LR", description="left to right, or top to bottom (narrow screens)"),
                   ) -> Response:
    who.require_job(job_id)
    with db_of(request).session() as s:
        get_job(s, job_id)
        h = s.scalar(select(HypothesisRow).where(HypothesisRow.job_id == job_id,
                                                  HypothesisRow.iteration == iteration))
        if h is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no hypothesis {iteration} yet")
        dfa = DFA.from_json(h.dfa)
    # laid out by Graphviz where it is installed (outside the database session: it may take
    # a moment), else by the built-in layout
    return Response(dfa_svg(dfa, direction=direction), media_type="image/svg+xml")


def _final_model(s, job: Job) -> tuple[ModelRow, DFA | None]:
    row = s.scalar(select(ModelRow).where(ModelRow.job_id == job.id, ModelRow.done)
                   .order_by(ModelRow.iteration.desc()))
    if row is None:
        raise HTTPException(status.HTTP_409_CONFLICT, "the job has no trained model yet")
    dfa = None
    h = s.scalar(select(HypothesisRow).where(HypothesisRow.job_id == job.id,
                                              HypothesisRow.iteration == row.iteration))
    if h is not None:
        dfa = DFA.from_json(h.dfa)
    return row, dfa


@router.get("/{job_id}/model", summary="The trained reward network and its DFA")
def read_model(job_id: IdPath, request: Request, who: Principal = Depends(principal)) -> dict:
    who.require_job(job_id)
    with db_of(request).session() as s:
        job = get_job(s, job_id)
        row, dfa = _final_model(s, job)
        state = TrainingState.from_bytes(row.state)
        buf = io.BytesIO()
        torch.save(state.net_state, buf)
        return {
            "job_id": job.id, "method": job.method, "iteration": row.iteration,
            "memory": row.memory_kind, "dfa": dfa.to_json() if dfa is not None else None,
            "gamma": params_from_job(job).training.gamma, "training_steps": state.step,
            "success_curve": [list(p) for p in state.curve],
            "architecture": "7x7x6 one-hot -> conv6 2x2 -> conv8 2x2 -> [200 | memory | action4]"
                            " -> 214 -> 50 -> 1 (server.learning.reward_net.RewardNet)",
            "state_dict_pt_base64": base64.b64encode(buf.getvalue()).decode(),
        }


@router.post("/{job_id}/evaluations", response_model=EvaluationOut,
             summary="Success ratio of the job's policy on other maps")
def evaluate(job_id: IdPath, body: EvaluationIn, request: Request,
             who: Principal = Depends(principal)) -> EvaluationOut:
    who.require_admin()
    with db_of(request).session() as s:
        job = get_job(s, job_id)
        row, dfa = _final_model(s, job)
        state = TrainingState.from_bytes(row.state)
        params = params_from_job(job)
        judge_dfa = dfa
        if judge_dfa is None and job.demonstrations_from:
            src = s.scalar(select(HypothesisRow).where(HypothesisRow.job_id == job.demonstrations_from)
                           .order_by(HypothesisRow.iteration.desc()))
            judge_dfa = DFA.from_json(src.dfa) if src is not None else None
        if judge_dfa is None:
            raise HTTPException(status.HTTP_409_CONFLICT, "no learned DFA to judge success by")
        worlds = [(m, world_of(get_map(s, m))) for m in body.maps]
    if body.generate is not None:
        g = body.generate
        worlds += [(f"generated:{g.height}x{g.width}:seed={g.seed + i}",
                    generate_map(g.height, g.width, g.seed + i)) for i in range(body.count)]
    memory = memory_for(job.method, dfa)
    judge = task_judge(judge_dfa)
    results = []
    for name, world in worlds:
        mdp, pol = policy_on(world, memory, state.net_state, params.training.gamma)
        beta = score(mdp, pol, judge, body.rollouts, np.random.default_rng(params.seed)).success_ratio
        results.append({"map": name, "success_ratio": beta})
    mean = float(np.mean([r["success_ratio"] for r in results]))
    return EvaluationOut(judged_by="the job's learned DFA" if dfa is not None else
                         "the source job's learned DFA", results=results, mean=mean)


async def _events_from(job_id: IdPath, request: Request, who: Principal = Depends(principal),
                       last_event_id: str = Header(
                           "", alias="Last-Event-ID", json_schema_extra={"pattern": EVENT_ID},
                           description="resume after this event id (what the last event "
                                       "carried)"),
                       after: int = Query(0, ge=0, le=MAX_DB_INT,
                                          description="resume after this event id"),
                       ) -> AsyncIterator[int]:
    """Checks made before the stream starts (so they can still answer 4xx), and one of the
    token's stream slots, held until the stream ends (taken first: a token over its quota
    costs no database work)."""
    who.require_job(job_id)
    start = after
    if last_event_id.strip():  # empty: no id yet
        if not re.fullmatch(EVENT_ID, last_event_id.strip()):
            raise HTTPException(status.HTTP_400_BAD_REQUEST,
                                "Last-Event-ID must be an event id (digits, at most 19)")
        # an id past every stored one resumes after all of them
        start = max(start, min(int(last_event_id), MAX_DB_INT))
    hub: EventHub = request.app.state.events
    limit = settings_of(request).max_streams_per_token
    try:
        hub.acquire(who.name, limit)
    except StreamLimitReached:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                            f"this token already holds {limit} open event streams (the limit); "
                            "close one first", headers={"Retry-After": "5"}) from None
    try:
        await run_in_threadpool(_job_exists, db_of(request), job_id)
        yield start
    finally:
        hub.release(who.name)


def _job_exists(db, job_id: str) -> None:
    with db.session() as s:
        get_job(s, job_id)


@router.get("/{job_id}/events", summary="Server-Sent Events of the job's progress",
            response_class=EventSourceResponse,
            responses={**ERRORS_AS_JSON, 429: {
                "description": "the token holds its quota of open streams",
                "content": {"application/json": {
                    "schema": {"$ref": "#/components/schemas/ErrorOut"}}}}},
            description="Every change to the job as an event (status, query, answer, progress, "
                        "hypothesis, conflict, finished), each with its id; reconnect with "
                        "`Last-Event-ID` (or `?after=`) to resume. The stream ends after the job "
                        "has ended and every event was sent. A token may hold a few streams "
                        "open at once (setting `max_streams_per_token`); more get 429.")
async def events(job_id: IdPath, request: Request,
                 start: int = Depends(_events_from)) -> AsyncIterator[ServerSentEvent]:
    hub: EventHub = request.app.state.events
    async for event_id, kind, data in hub.follow(job_id, start):
        yield ServerSentEvent(id=str(event_id), event=kind, data=data)
