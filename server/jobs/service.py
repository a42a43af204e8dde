"""Jobs as the API offers them: create, read, cancel (the list by pages and deletion are in
:mod:`server.jobs.retention`), and what a job has produced
(queries, demonstrations, hypotheses, its model; evaluations on other maps are in
:mod:`server.jobs.evaluations`).

Functions take the database and plain arguments and raise :mod:`server.errors`; the routers
in ``server.api.jobs`` only parse, call these and shape the answer.
"""

from __future__ import annotations

import base64
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import Connection, Row, func, insert, select, update
from sqlalchemy.orm import Session

from ..db.models import (
    AnswerRow,
    DemonstrationRow,
    HypothesisRow,
    Job,
    MapRow,
    ModelRow,
    UploadRow,
    utcnow,
)
from ..db.models import Query as QueryRow
from ..db.session import Database
from ..errors import Conflict, Forbidden, Invalid, NotFound
from ..learning.bundle import WEIGHTS_FILE, Bundle, make_bundle
from ..learning.dfa import DFA, DFAFormatError
from ..learning.effort import Effort
from ..learning.product import dfa_memory, memoryless, visited_bits
from ..learning.training import TrainingState
from ..learning.world import NO_LABEL, GridMap, Replay, World
from ..settings import Settings
from ..vocabulary import UNFINISHED, Doing, JobStatus, Phase, QueryStatus
from .events import EffortSpent, Finished, Status, emit
from .replays import GivenDemonstration, check_demonstrations
from .state import FINISHED, end_job, job_effort, job_efforts, params_from_job

#: given a new job's id: the demonstrator token to hand out, and the digest stored for it
TokenIssuer = Callable[[str], tuple[str, str]]


# -- lookups ---------------------------------------------------------------------------------
def get_job(s: Session, job_id: str) -> Job:
    job = s.get(Job, job_id)
    if job is None:
        raise NotFound(f"no job {job_id!r}")
    return job


def get_map(s: Session, map_id: str) -> MapRow:
    m = s.get(MapRow, map_id)
    if m is None:
        raise NotFound(f"no map {map_id!r}")
    return m


def world_of(m: MapRow | Row) -> GridMap:
    """A stored map (its row, or a row of its ``grid``, ``slip``, ``world`` and ``labels``) as
    a grid world of its world (the paper's where none is stored)."""
    labels = None
    if m.labels is not None:
        labels = np.asarray([[NO_LABEL if k is None else k for k in row] for row in m.labels])
    return GridMap(np.asarray(m.grid), slip=m.slip, world=World.from_json(m.world),
                   given_labels=labels)


def job_world(db: Database, job_id: str) -> World:
    """The world of the job's map (NotFound for an unknown job)."""
    with db.session() as s:
        return World.from_json(get_map(s, get_job(s, job_id).map_id).world)


class _Worlds:
    """Maps as grid worlds, kept by id: a stored map never changes, and every answer
    replays its demonstrations on one (no need to read and parse its grid and find its
    regions again each time)."""

    def __init__(self, size: int = 64) -> None:
        self.size = size
        self._worlds: OrderedDict[str, GridMap] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, s: Session | Connection, map_id: str) -> GridMap:
        with self._lock:
            world = self._worlds.get(map_id)
            if world is not None:
                self._worlds.move_to_end(map_id)
                return world
        m = MapRow.__table__.c
        row = s.execute(select(m.grid, m.slip, m.world, m.labels)
                        .where(m.id == map_id)).one_or_none()
        if row is None:
            raise NotFound(f"no map {map_id!r}")
        world = world_of(row)
        world.labels  # noqa: B018 - found once, here, not on the first replay of each answer
        with self._lock:
            self._worlds[map_id] = world
            while len(self._worlds) > self.size:
                self._worlds.popitem(last=False)
        return world


#: the world of a stored map (NotFound for an unknown id)
world_for = _Worlds().get


def require_job(db: Database, job_id: str) -> None:
    """NotFound unless the job exists."""
    with db.session() as s:
        get_job(s, job_id)


# -- who may act on what ---------------------------------------------------------------------
@dataclass(frozen=True)
class Caller:
    """Who acts: the admin, or a job's demonstrator token (what ``server.api.auth`` finds)."""

    admin: bool
    job_id: str | None = None
    #: a named demonstrator token's name (None: the job creator's token)
    demonstrator: str | None = None

    @property
    def name(self) -> str:
        if self.admin:
            return "admin"
        return f"job:{self.job_id}" + (f"~{self.demonstrator}" if self.demonstrator else "")


def voter_label(voter: str, job_id: str) -> str:
    """How a person reads a voter (a :attr:`Caller.name`): a named demonstrator's name, "job
    creator" for the job's own token, "admin"; as it is for anything else."""
    own = f"job:{job_id}"
    if voter == own or voter == "":
        return "job creator"
    return voter.removeprefix(own + "~") if voter.startswith(own + "~") else voter


ANOTHER_JOB = "this token is for another job"


def authorize(who: Caller, job_id: str) -> None:
    """Forbidden unless ``who`` may act on the job: the admin, or the job's own token."""
    if not who.admin and who.job_id != job_id:
        raise Forbidden(ANOTHER_JOB)


def authorize_map(db: Database, who: Caller, map_id: str) -> None:
    """Forbidden unless ``who`` is the admin or the token of a job on the map."""
    if not who.admin:
        with db.session() as s:
            if s.scalar(select(Job.map_id).where(Job.id == who.job_id)) != map_id:
                raise Forbidden(ANOTHER_JOB)


# -- jobs ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class JobView:
    """A job with what is counted from its queries and answers."""

    job: Job
    questions_asked: int
    questions_answered: int
    effort: Effort
    #: what a finished job's DFA rests on (None before it finished)
    confirmed_by: str | None = None


#: job ids per IN list (a database takes at most 32,767 or 65,535 bound values)
VIEW_CHUNK = 2000


def views_of(s: Session, jobs: Sequence[Job]) -> list[JobView]:
    """The jobs with what is counted from their queries and answers (a few queries per
    thousands of jobs: a listing is read every second by a watching client)."""
    return [v for i in range(0, len(jobs), VIEW_CHUNK)
            for v in _views_of(s, jobs[i:i + VIEW_CHUNK])]


def _views_of(s: Session, jobs: Sequence[Job]) -> list[JobView]:
    ids = [j.id for j in jobs]
    counts: dict[str, dict[str, int]] = {}
    for job_id, status, n in s.execute(
            select(QueryRow.job_id, QueryRow.status, func.count())
            .where(QueryRow.job_id.in_(ids)).group_by(QueryRow.job_id, QueryRow.status)):
        counts.setdefault(job_id, {})[status] = n
    efforts = job_efforts(s, ids)
    # of the ledger (the largest column) only the one field, and only of finished jobs
    finished = [j.id for j in jobs if j.status in FINISHED]
    confirmed_by = dict(s.execute(
        select(Job.id, Job.ledger[("finished", "confirmed_by")].as_string())
        .where(Job.id.in_(finished))).all()) if finished else {}
    views = []
    for job in jobs:
        c = counts.get(job.id, {})
        answered = c.get(QueryStatus.ANSWERED, 0)
        views.append(JobView(job=job, questions_asked=answered + c.get(QueryStatus.OPEN, 0),
                             questions_answered=answered, effort=efforts[job.id],
                             confirmed_by=confirmed_by.get(job.id) or None))
    return views


def view_of(s: Session, job: Job) -> JobView:
    return views_of(s, [job])[0]


def parse_task(method: str, task: Any, world: GridMap) -> dict[str, Any] | None:
    """A new job's task as stored (task-file JSON, symbols by index): required for method
    "irl", refused for the others; Invalid saying what is wrong with one that doesn't parse
    (its symbols by index or by the map's region names)."""
    if method != "irl":
        if task is not None:
            raise Invalid(f"a task is given only to method 'irl' (this job's is {method!r}: "
                          "it infers the task)")
        return None
    if task is None:
        raise Invalid("method 'irl' learns the reward for a known task: give it as 'task' "
                      "(task-file JSON)")
    try:
        dfa = DFA.from_json(task, symbols=world.world.region_names)
    except DFAFormatError as exc:
        raise Invalid(f"task: {exc}") from None
    if dfa.completes(()):
        raise Invalid("task: its initial state accepts, so it is complete before anything "
                      "is done; there is nothing to learn")
    return dfa.to_json()


def task_of(stored: dict[str, Any] | None, world: GridMap) -> DFA | None:
    """A job's stored task (None: it infers its task)."""
    return None if stored is None else DFA.from_json(stored, n_symbols=world.n_symbols)


def create_job(db: Database, map_id: str, method: str, params: dict[str, Any],
               demonstrations_from: str | None, issue_token: TokenIssuer,
               webhooks: list[str] | None = None, task: Any = None,
               demonstrations: Sequence[GivenDemonstration] = (),
               instructions: str | None = None,
               limits: Settings | None = None) -> tuple[JobView, str]:
    """Store a queued job on ``map_id`` (borrowing ``demonstrations_from``'s, a job on the
    same map; told of its events at ``webhooks``; given its ``task`` for method "irl", and
    recorded ``demonstrations``, checked as every demonstration is: Invalid, and nothing
    stored, for a bad one); returns it and its demonstrator token."""
    with db.session() as s:
        world = world_for(s, map_id)
        stored_task = parse_task(method, task, world)
        replays = check_demonstrations(world, demonstrations, None, limits or Settings(),
                                       task_of(stored_task, world))
        if demonstrations_from is not None:
            src = get_job(s, demonstrations_from)
            if src.map_id != map_id:
                raise Invalid("demonstrations_from must be a job on the same map")
        job = Job(map_id=map_id, method=method, params=params,
                  demonstrations_from=demonstrations_from, token_hash="", history=[],
                  webhooks=webhooks, task=stored_task, instructions=instructions)
        s.add(job)
        s.flush()
        token, job.token_hash = issue_token(job.id)
        if demonstrations:
            store_recorded(s, job.id, demonstrations, replays, "admin", after_answer=0)
        emit(s, job.id, Status(JobStatus.QUEUED, Phase(Doing.QUEUED)))
        s.flush()
        return view_of(s, job), token


def store_recorded(s: Session, job_id: str, demos: Sequence[GivenDemonstration],
                   replays: Sequence[Replay], by: str, after_answer: int) -> int:
    """Store checked recorded demonstrations as one upload (their source); its id."""
    upload_id = s.scalar(insert(UploadRow).values(
        job_id=job_id, uploaded_by=by, after_answer=after_answer).returning(UploadRow.id))
    s.execute(insert(DemonstrationRow), [
        {"job_id": job_id, "upload_id": upload_id, "start_row": d.start[0],
         "start_col": d.start[1], "actions": list(d.actions), "word": list(rep.word)}
        for d, rep in zip(demos, replays, strict=True)])
    return upload_id


ENDED = "the job has ended: it takes no more demonstrations"


def upload(db: Database, job_id: str, demos: Sequence[GivenDemonstration], who: Caller,
           limits: Settings) -> int:
    """Recorded demonstrations handed in for a running job, checked as every demonstration
    is (Invalid naming the first bad one and its step: nothing of the batch is stored);
    Conflict once the job has ended. Returns the upload's id."""
    with db.session() as s:
        job = get_job(s, job_id)
        authorize(who, job_id)
        if job.status not in UNFINISHED:
            raise Conflict(ENDED)
        world = world_for(s, job.map_id)
        replays = check_demonstrations(world, demos, None, limits, task_of(job.task, world))
        # taken only while the job still runs (the job's row, locked by this UPDATE, orders
        # the upload against a step that ends it)
        if s.execute(update(Job).where(Job.id == job_id, Job.status.in_(UNFINISHED))
                     .values(updated_at=utcnow())
                     .execution_options(synchronize_session=False)).rowcount != 1:
            s.rollback()
            raise Conflict(ENDED)
        newest = s.scalar(select(func.max(AnswerRow.id)).where(AnswerRow.job_id == job_id))
        upload_id = store_recorded(s, job_id, demos, replays, who.name, newest or 0)
        emit(s, job_id, EffortSpent(job_effort(s, job_id)))
        return upload_id


def read_job(db: Database, job_id: str) -> JobView:
    with db.session() as s:
        return view_of(s, get_job(s, job_id))


def cancel_job(db: Database, job_id: str) -> bool:
    """Mark a job cancelled and close its open queries; False if it had already ended."""
    with db.session() as s:
        return end_job(s, job_id, Finished(JobStatus.CANCELLED), cancel_requested=True)


def cancel(db: Database, job_id: str) -> None:
    """Cancel the job at any phase (one conditional update: never races the runner);
    Conflict if it had already ended."""
    if not cancel_job(db, job_id):
        with db.session() as s:
            job = get_job(s, job_id)
            raise Conflict(f"the job has already {job.status}")


# -- what a job produced ---------------------------------------------------------------------
def queries_of(db: Database, job_id: str,
               status: str | None = None) -> list[tuple[QueryRow, bool | None]]:
    """The job's queries in the order asked (only those in ``status``, if given), each with
    its answer's ``accepted`` (None while unanswered)."""
    with db.session() as s:
        get_job(s, job_id)
        stmt = select(QueryRow, AnswerRow.accepted).outerjoin(
            AnswerRow, AnswerRow.query_id == QueryRow.id).where(QueryRow.job_id == job_id)
        if status is not None:
            stmt = stmt.where(QueryRow.status == status)
        return [(q, acc) for q, acc in s.execute(stmt.order_by(QueryRow.seq))]


def demonstrations_of(db: Database, job_id: str) -> list[DemonstrationRow]:
    with db.session() as s:
        get_job(s, job_id)
        return list(s.scalars(select(DemonstrationRow).where(DemonstrationRow.job_id == job_id)
                              .order_by(DemonstrationRow.id)))


def hypotheses_of(db: Database, job_id: str) -> list[HypothesisRow]:
    with db.session() as s:
        get_job(s, job_id)
        return list(s.scalars(select(HypothesisRow).where(HypothesisRow.job_id == job_id)
                              .order_by(HypothesisRow.iteration)))


def hypothesis(db: Database, job_id: str, iteration: int) -> DFA:
    """The job's hypothesis of ``iteration``; NotFound until it exists."""
    with db.session() as s:
        get_job(s, job_id)
        h = s.scalar(select(HypothesisRow).where(HypothesisRow.job_id == job_id,
                                                  HypothesisRow.iteration == iteration))
        if h is None:
            raise NotFound(f"no hypothesis {iteration} yet")
        return DFA.from_json(h.dfa)


def final_model(s: Session, job: Job) -> tuple[ModelRow, DFA | None]:
    """The job's newest finished training checkpoint and the DFA it was trained for (None
    for a memoryless job); Conflict before one is trained."""
    row = s.scalar(select(ModelRow).where(ModelRow.job_id == job.id, ModelRow.done)
                   .order_by(ModelRow.iteration.desc()))
    if row is None:
        raise Conflict("the job has no trained model yet")
    dfa = None
    h = s.scalar(select(HypothesisRow).where(HypothesisRow.job_id == job.id,
                                              HypothesisRow.iteration == row.iteration))
    if h is not None:
        dfa = DFA.from_json(h.dfa)
    return row, dfa


def model_bundle(db: Database, job_id: str) -> Bundle:
    """The job's reward bundle (:mod:`server.learning.bundle`): its final network, the memory
    it was trained with, and where it came from."""
    with db.session() as s:
        job = get_job(s, job_id)
        row, dfa = final_model(s, job)
        state = TrainingState.from_bytes(row.state)
        world = world_of(get_map(s, job.map_id))
        effort = job_efforts(s, [job.id])[job.id]
        kind = row.memory_kind
        if kind == "dfa" and dfa is None:
            raise Conflict("the job's model has no DFA stored with it")
        memory = (dfa_memory(dfa) if kind == "dfa" else visited_bits(world.n_symbols)
                  if kind == "irl-ib" else memoryless(world.n_symbols))
        provenance = {
            "job_id": job.id, "method": job.method, "status": job.status, "map_id": job.map_id,
            "iteration": row.iteration, "training_steps": state.step,
            "success_ratio_training_map": state.success_ratio,
            "success_curve": [list(p) for p in state.curve],
            "answers": effort.answers, "demonstrations": effort.demonstrations,
            "demonstrated_actions": effort.actions,
        }
        gamma = params_from_job(job).training.gamma
    return make_bundle(world, memory, dfa, state.net_state, gamma, provenance)


def model_export(db: Database, job_id: str) -> dict[str, Any]:
    """The bundle as ``GET /api/jobs/{id}/model`` serves it: the card, and the weights file
    in base64 (docs/bundle.md says why one JSON document and not a zip)."""
    bundle = model_bundle(db, job_id)
    return {"card": bundle.card, "weights_file": WEIGHTS_FILE,
            "weights_safetensors_base64": base64.b64encode(bundle.weights).decode()}
