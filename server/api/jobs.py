"""Jobs: start, monitor (REST and Server-Sent Events), cancel, results, evaluations. The rules
are in ``server.jobs.service`` and ``server.jobs.evaluations``; these routes parse, call them
and shape the answer."""

from __future__ import annotations

import asyncio
import logging
import re
from collections.abc import AsyncIterator
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Header, HTTPException, Path, Query, Request, status
from fastapi.responses import Response
from fastapi.sse import EventSourceResponse, ServerSentEvent
from starlette.concurrency import run_in_threadpool

from ..db.models import EvaluationRow, HypothesisRow
from ..errors import Invalid
from ..jobs import evaluations, queries, retention, service
from ..jobs.evaluations import Generated
from ..jobs.replays import GivenDemonstration
from ..jobs.service import JobView
from ..jobs.webhooks import job_webhooks
from ..learning.describe import describe
from ..learning.dfa import DFA
from ..learning.svg import dfa_svg
from ..learning.world import World
from ..settings import Settings
from ..vocabulary import JobStatus
from .auth import AdminDep, CallerDep, JobCallerDep, digest, new_token
from .deps import MAX_DB_INT, DbDep, ExecutorDep, IdPath, SettingsDep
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
    JobPage,
    JobParams,
    JobSummary,
    QueryOut,
    RecordedIn,
    RecordedOut,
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
def default_params(who: CallerDep) -> JobParams:
    return JobParams()


def job_out(v: JobView) -> JobOut:
    return JobOut(**job_summary(v).model_dump(exclude={"stage"}), history=v.job.history or [],
                  instructions=v.job.instructions)


def job_summary(v: JobView) -> JobSummary:
    job = v.job
    return JobSummary(
        id=job.id, map_id=job.map_id, method=job.method, status=job.status, phase=job.phase,
        iteration=job.iteration, success_ratio=job.success_ratio,
        hypothesis_id=job.hypothesis_id, questions_asked=v.questions_asked,
        questions_answered=v.questions_answered, effort=v.effort.to_dict(),
        confirmed_by=v.confirmed_by,
        error=job.error, params=job.params,
        demonstrations_from=job.demonstrations_from, task=job.task, created_at=job.created_at,
        updated_at=job.updated_at)


def _issue_token(job_id: str) -> tuple[str, str]:
    """A new job's demonstrator token, and its digest (what is stored)."""
    token = f"{job_id}.{new_token()}"
    return token, digest(token)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=JobCreated,
             summary="Start a job; the response carries its demonstrator token")
def create_job(body: JobCreate, request: Request, who: AdminDep, db: DbDep,
               executor: ExecutorDep, settings: SettingsDep) -> JobCreated:
    view, token = service.create_job(db, body.map_id, body.method, body.params.model_dump(),
                                     body.demonstrations_from, _issue_token,
                                     job_webhooks(body.webhooks, settings.webhooks),
                                     task=body.task, demonstrations=given(body.demonstrations),
                                     instructions=body.instructions, limits=settings)
    out = job_out(view)
    executor.submit(out.id)
    return JobCreated(**out.model_dump(), demonstrator_token=token,
                      answer_url=f"{public_base(request, settings)}/answer/{out.id}#token={token}")


def given(demonstrations) -> list[GivenDemonstration]:
    return [GivenDemonstration(d.start, d.actions) for d in demonstrations]


def public_base(request: Request, settings: Settings) -> str:
    """Where demonstrators reach this server: the configured ``public_base_url``, else the
    address the request arrived on (never the client-supplied ``Host`` header)."""
    configured = settings.public_base_url
    if configured:
        return configured.rstrip("/")
    server = request.scope.get("server")
    if not server or server[1] is None:
        return ""  # no address known: a link relative to wherever the caller is
    host, port = server
    host = f"[{host}]" if ":" in host else host
    scheme = "https" if request.scope.get("scheme") == "https" else "http"
    return f"{scheme}://{host}:{port}"


def _only_page_params(request: Request) -> None:
    """A parameter the list doesn't know (``?stauts=``) is a 422, not a silently whole list."""
    unknown = sorted(set(request.query_params) - {"status", "limit", "cursor"})
    if unknown:
        raise Invalid(f"unknown query parameter(s) {', '.join(map(repr, unknown))}: the job "
                      "list takes status, limit and cursor")


@router.get("", response_model=JobPage, summary="The jobs by pages, newest first")
def list_jobs(who: AdminDep, db: DbDep, request: Request,
              statuses: Annotated[list[JobStatus] | None, Query(
                  alias="status", description="only jobs in this status (repeat for several)")
              ] = None,
              limit: Annotated[int, Query(ge=1, le=retention.MAX_PAGE)] = retention.DEFAULT_PAGE,
              cursor: Annotated[str | None, Query(
                  max_length=200, description="a page's next_cursor: the page after it")
              ] = None) -> JobPage:
    _only_page_params(request)  # after the token's check: a stranger learns no parameter
    views, after = retention.list_page(db, statuses or (), limit, cursor)
    return JobPage(jobs=[job_summary(v) for v in views], next_cursor=after)


@router.delete("/{job_id}", status_code=status.HTTP_204_NO_CONTENT,
               summary="Delete a finished or cancelled job and everything it stored")
def delete_job(job_id: IdPath, who: AdminDep, db: DbDep) -> Response:
    retention.delete_job(db, job_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{job_id}", response_model=JobOut, summary="A job's status and history")
def read_job(job_id: IdPath, who: JobCallerDep, db: DbDep) -> JobOut:
    return job_out(service.read_job(db, job_id))


@router.post("/{job_id}/cancel", response_model=JobOut, summary="Cancel a job at any phase")
def cancel(job_id: IdPath, who: AdminDep, db: DbDep, executor: ExecutorDep) -> JobOut:
    service.cancel(db, job_id)
    executor.notify_cancel(job_id)
    return job_out(service.read_job(db, job_id))


@router.get("/{job_id}/queries", response_model=list[QueryOut], summary="A job's queries")
def list_queries(job_id: IdPath, who: JobCallerDep, db: DbDep,
                 status_: str | None = Query(None, alias="status")) -> list[QueryOut]:
    return [QueryOut(id=q.id, kind=q.kind, word=q.word, status=q.status, purpose=q.purpose,
                     demonstrations_wanted=q.demonstrations_wanted,
                     lease_holder=q.lease_holder, lease_expires_at=q.lease_expires_at,
                     accepted=acc, seq=q.seq,
                     needs_someone_else=queries.barred(q.not_for, who.name),
                     waits_for_another=q.not_for is not None)
            for q, acc in service.queries_of(db, job_id, status_)]


@router.get("/{job_id}/demonstrations", response_model=list[DemonstrationOut],
            summary="Every demonstration the job received")
def list_demonstrations(job_id: IdPath, who: JobCallerDep,
                        db: DbDep) -> list[DemonstrationOut]:
    return [DemonstrationOut(id=d.id, start=[d.start_row, d.start_col], actions=d.actions,
                             word=d.word, source="answer" if d.answer_id is not None else "upload")
            for d in service.demonstrations_of(db, job_id)]


@router.post("/{job_id}/demonstrations", response_model=RecordedOut,
             status_code=status.HTTP_201_CREATED,
             summary="Hand in demonstrations recorded elsewhere, in bulk",
             description="Each is replayed on the job's map and checked like any other "
                         "demonstration (for an `irl` job: its word must complete the task); "
                         "one bad one refuses the whole batch with 422 naming it "
                         "(`demonstration`) and the `step`, and nothing is stored. Taken by a "
                         "job that has not ended (409 after), from the admin or the job's "
                         "token; they are evidence like the job's other demonstrations.")
def hand_in(job_id: IdPath, body: RecordedIn, who: JobCallerDep, db: DbDep,
            executor: ExecutorDep, settings: SettingsDep) -> RecordedOut:
    upload_id = service.upload(db, job_id, given(body.demonstrations), who, settings)
    executor.notify_answer(job_id)  # its next step takes them
    return RecordedOut(upload_id=upload_id, demonstrations=len(body.demonstrations))


@router.get("/{job_id}/hypotheses", response_model=list[HypothesisOut],
            summary="Every hypothesis DFA, by iteration (task-file JSON)")
def list_hypotheses(job_id: IdPath, who: JobCallerDep, db: DbDep) -> list[HypothesisOut]:
    world = service.job_world(db, job_id)
    return [_hypothesis_out(h, world) for h in service.hypotheses_of(db, job_id)]


def _hypothesis_out(h: HypothesisRow, world: World) -> HypothesisOut:
    return HypothesisOut(id=h.id, iteration=h.iteration, dfa=h.dfa,
                         description=_description(h.dfa, world))


def _description(dfa_json: dict, world: World) -> DescriptionOut | None:
    """The hypothesis in words; None (logged) if it can't be read, so the list still comes."""
    try:
        return DescriptionOut(**describe(DFA.from_json(dfa_json), world=world).to_dict())
    except Exception:  # a description is a courtesy: never a 500 for the whole list
        log.exception("could not describe a hypothesis")
        return None


@router.get("/{job_id}/hypotheses/{iteration}.svg", summary="One hypothesis drawn as SVG",
            response_class=Response,
            responses={200: {"content": {"image/svg+xml": {}}}, **ERRORS_AS_JSON})
def hypothesis_svg(job_id: IdPath, iteration: Annotated[int, Path(ge=0, le=MAX_DB_INT)],
                   who: JobCallerDep, db: DbDep,
                   direction: Literal["LR", "TB"] = Query(
                       "LR", description="left to right, or top to bottom (narrow screens)"),
                   ) -> Response:
    dfa = service.hypothesis(db, job_id, iteration)
    names = list(service.job_world(db, job_id).short_names)
    # laid out by Graphviz where it is installed (outside the database session: it may take
    # a moment), else by the built-in layout
    return Response(dfa_svg(dfa, names, direction=direction), media_type="image/svg+xml")


@router.get("/{job_id}/model", summary="The job's reward bundle: the card and the weights",
            description="`card`: the bundle's JSON card (format version, world, feature layout, "
                        "DFA, gamma, reward range, provenance; docs/bundle.md); "
                        "`weights_safetensors_base64`: the network's weights, the file "
                        "`weights_file` in base64. 409 before a model is trained.")
def read_model(job_id: IdPath, who: JobCallerDep, db: DbDep) -> dict:
    return service.model_export(db, job_id)


#: how often a POST of an evaluation looks at it while it waits
EVALUATION_POLL_SECONDS = 0.2
def evaluation_out(row: EvaluationRow) -> EvaluationOut:
    return EvaluationOut.model_validate(row, from_attributes=True)


def evaluation_path(job_id: str, evaluation_id: str) -> str:
    return f"/api/jobs/{job_id}/evaluations/{evaluation_id}"


@router.post("/{job_id}/evaluations", response_model=EvaluationOut,
             summary="Success ratio of the job's policy on other maps",
             responses={202: {"model": EvaluationOut,
                              "description": "still running after `wait` s: the evaluation, "
                                             "`pending`; its `Location` says where to read it"}},
             description="Stores the evaluation and hands it to whatever runs job work (a "
                         "worker, or this server's runner), then waits up to `wait` seconds: "
                         "200 with it `done` (or `failed`, with `error`), else 202 with it "
                         "`pending` and a `Location` to poll "
                         "(`GET /api/jobs/{job_id}/evaluations/{evaluation_id}`).")
async def evaluate(job_id: IdPath, body: EvaluationIn, request: Request, response: Response,
                   who: AdminDep, db: DbDep, executor: ExecutorDep, settings: SettingsDep,
                   wait: float = Query(60.0, ge=0.0, le=300.0,
                                       description="seconds to wait for the result"),
                   ) -> EvaluationOut:
    g = body.generate
    generated = None if g is None else Generated(g.height, g.width, g.seed, body.count)
    evaluation_id = await run_in_threadpool(evaluations.request_evaluation, db, job_id,
                                            body.maps, generated, body.rollouts,
                                            settings.max_pending_evaluations,
                                            settings.max_pending_evaluations_total)
    try:
        await run_in_threadpool(executor.submit_evaluation, evaluation_id)
    except Exception:  # stored pending: a worker's sweep enqueues it after all
        log.exception("could not enqueue evaluation %s", evaluation_id)
    loop = asyncio.get_running_loop()
    deadline = loop.time() + wait
    while True:
        row = await run_in_threadpool(evaluations.read_evaluation, db, job_id, evaluation_id)
        left = deadline - loop.time()
        if row.status != "pending" or left <= 0 or await request.is_disconnected():
            break
        await asyncio.sleep(min(EVALUATION_POLL_SECONDS, left))
    if row.status == "pending":
        response.status_code = status.HTTP_202_ACCEPTED
        response.headers["Location"] = evaluation_path(job_id, evaluation_id)
        response.headers["Retry-After"] = "1"
    return evaluation_out(row)


@router.get("/{job_id}/evaluations", response_model=list[EvaluationOut],
            summary="The job's evaluations, newest first")
def list_evaluations(job_id: IdPath, who: AdminDep, db: DbDep) -> list[EvaluationOut]:
    return [evaluation_out(r) for r in evaluations.list_evaluations(db, job_id)]


@router.get("/{job_id}/evaluations/{evaluation_id}", response_model=EvaluationOut,
            summary="One evaluation (poll it while it is pending)")
def read_evaluation(job_id: IdPath, evaluation_id: IdPath, who: AdminDep,
                    db: DbDep) -> EvaluationOut:
    return evaluation_out(evaluations.read_evaluation(db, job_id, evaluation_id))


@router.post("/{job_id}/evaluations/{evaluation_id}/cancel", response_model=EvaluationOut,
             summary="Cancel a pending evaluation (a running one stops within a second)",
             description="Stores it `cancelled` and stops its run wherever it runs; 409 for one "
                         "that is `done`, `failed` or `cancelled` already.")
def cancel_evaluation(job_id: IdPath, evaluation_id: IdPath, who: AdminDep, db: DbDep,
                      executor: ExecutorDep) -> EvaluationOut:
    row = evaluations.cancel_evaluation(db, job_id, evaluation_id)
    executor.notify_evaluation_cancel(evaluation_id)
    return evaluation_out(row)


async def _events_from(job_id: IdPath, request: Request, who: JobCallerDep, db: DbDep,
                       settings: SettingsDep,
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
    start = after
    if last_event_id.strip():  # empty: no id yet
        if not re.fullmatch(EVENT_ID, last_event_id.strip()):
            raise HTTPException(status.HTTP_400_BAD_REQUEST,
                                "Last-Event-ID must be an event id (digits, at most 19)")
        # an id past every stored one resumes after all of them
        start = max(start, min(int(last_event_id), MAX_DB_INT))
    hub: EventHub = request.app.state.events
    limit = settings.max_streams_per_token
    try:
        hub.acquire(who.name, limit)
    except StreamLimitReached:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                            f"this token already holds {limit} open event streams (the limit); "
                            "close one first", headers={"Retry-After": "5"}) from None
    try:
        await run_in_threadpool(service.require_job, db, job_id)
        yield start
    finally:
        hub.release(who.name)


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
