"""A job's learning session, restored from what is stored and kept for the job's next step.

The session a step restores is kept in memory for the next step of the same job, and reused
only if the job's stored revision (bumped with every write of its ledger) is still the one
this process wrote (another worker may have moved the job on meanwhile): a cache, never a
source of truth.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from sqlalchemy import select

from ..db.models import (
    AnswerRow,
    DemonstrationRow,
    HypothesisRow,
    Job,
    MapRow,
    ModelRow,
    Query,
    UploadRow,
)
from ..db.session import Database
from ..learning.atig import AtigSession
from ..learning.dfa import DFA
from ..learning.knowledge import Answer
from ..learning.params import AtigParams
from ..learning.protocol import (
    AlternativeAnswer,
    FreeDemonstrations,
    Recorded,
    SessionInput,
    Vote,
    Withdrawal,
)
from ..learning.training import Demonstration, TrainingState
from ..learning.world import GridMap, World, replay
from ..vocabulary import Doing, JobStatus, Phase, QueryKind
from . import events
from .service import task_of, world_of
from .state import hold, job_effort, lost, params_from_job, take_claim, transition
from .withdrawals import asked_key

log = logging.getLogger("atig.steps")


@dataclass(frozen=True, order=True)
class InputKey:
    """A stored input's place in the order its session is given them (the same on every
    restore): an answer by its id; an upload, or an answer's withdrawal, right after the
    newest answer when it came."""

    #: the answer's id; for an upload, its ``after_answer``; for a withdrawal, the answer's
    #: ``withdrawn_after``
    position: int
    #: 0 for an answer; the upload's id
    upload: int = 0
    #: the id of the answer withdrawn (0: not a withdrawal)
    withdrawal: int = 0


@dataclass
class JobContext:
    job_id: str
    world: GridMap
    params: AtigParams
    session: AtigSession
    #: ids of the stored answers the session has been given
    fed: set[int] = field(default_factory=set)
    #: the job's revision as this process last stored it (the cache's validity check)
    revision: int = 0
    #: stored hypothesis rows by iteration
    hypotheses: dict[int, int] = field(default_factory=dict)
    #: the session's last step asked a person, and nothing has been fed since
    waiting: bool = False
    #: the job's claim taken by the running step: every write it makes is conditioned on it
    claim: int = 0
    #: ids of the stored uploads the session has been given
    uploads: set[int] = field(default_factory=set)
    #: ids of the withdrawn answers whose withdrawal the session has been given
    withdrawn: set[int] = field(default_factory=set)

    @property
    def acted_on(self) -> int:
        """The newest stored answer id the session has been given (0: none)."""
        return max(self.fed, default=0)


class JobSessions:
    """The sessions this process holds, by job (:attr:`JobContext.revision` says whether one
    is still current), and the feeding of stored answers to them."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self._contexts: dict[str, JobContext] = {}
        #: the claim each job's running step took as it started (:func:`.state.take_claim`)
        self.claims: dict[str, int] = {}

    def held(self) -> dict[str, int]:
        """The jobs whose sessions this process holds, with the revision it stored of each
        (a session is current while the stored job is still at that revision)."""
        return {job_id: ctx.revision for job_id, ctx in list(self._contexts.items())}

    def forget(self, job_id: str) -> None:
        self._contexts.pop(job_id, None)

    def resume(self, job_id: str) -> tuple[JobContext, bool, bool] | None:
        """The job's session (the one kept from this process's last step if the stored job is
        still at the revision that step wrote, else rebuilt from what is stored), fed the
        stored answers it has not seen; whether there were any; and whether the stored job
        says it waits (not so after another process's restore was cut short: its status
        must be stored again). None if the job ended."""
        with self.db.session() as s:  # a transaction of its own: the job's row isn't held
            now = take_claim(s, job_id)
        if now is None:
            self.forget(job_id)
            return None
        self.claims[job_id] = now.claim
        with self.db.session() as s:
            ctx = self._contexts.get(job_id)
            if ctx is None or ctx.revision != now.revision:
                self.forget(job_id)
                ctx = self._restore(s, s.get(Job, job_id), now.claim)
                if ctx is None:
                    return None
                log.info("job %s: restored from the database (revision %s)", job_id,
                         ctx.revision)
            ctx.claim = now.claim
            fed = self.feed(s, ctx, self.unseen(s, ctx))
            if not hold(s, job_id, ctx.claim):
                self.forget(job_id)
                return None
            self._contexts[job_id] = ctx
            return ctx, fed, now.status == JobStatus.WAITING

    def _restore(self, s, job: Job, claim: int) -> JobContext | None:
        job_id = job.id
        world = world_of(s.get(MapRow, job.map_id))
        params = params_from_job(job)
        given, fed, uploads, withdrawn = _inputs(s, job_id, world.world)
        training = {
            r.iteration: TrainingState.from_bytes(r.state)
            for r in s.scalars(select(ModelRow).where(ModelRow.job_id == job_id))
        }
        session = AtigSession.restore(world, params, job.ledger, given, training,
                                      task_of(job.task, world))
        if job.demonstrations_from:
            self._borrow(s, session, job.demonstrations_from)
        if job.status != JobStatus.WAITING:  # new, or a step that was cut short: say so
            phase = Phase(Doing.RESUMING if job.ledger else Doing.STARTING)
            if not transition(s, job_id, status=JobStatus.RUNNING, phase=phase, claim=claim):
                lost(s, job_id)
                return None  # cancelled meanwhile
            events.emit(s, job_id, events.Status(JobStatus.RUNNING, phase))
        hypotheses = dict(s.execute(select(HypothesisRow.iteration, HypothesisRow.id)
                                    .where(HypothesisRow.job_id == job_id)).all())
        return JobContext(job_id, world, params, session, fed, job.revision, hypotheses,
                          claim=claim, uploads=uploads, withdrawn=withdrawn)

    def _borrow(self, s, session: AtigSession, source_id: str) -> None:
        """A baseline trained on another job's demonstrations, judged by its final DFA (and,
        once it has one, only on those whose word that DFA completes: a slip the other job
        voted out is not training data here either)."""
        src = s.get(Job, source_id)
        given, _, _, withdrawn = _inputs(s, source_id, session.world.world)
        for g in given:
            if getattr(g, "ref", None) in withdrawn:
                continue  # taken back
            if isinstance(g, FreeDemonstrations | Recorded):
                session.borrowed.extend(g.demonstrations)
            elif isinstance(g, Vote):
                session.knowledge.record(g.answer)
                if g.answer.accepted:
                    session.borrowed.extend(g.demonstrations)
        if src is not None and src.ledger and (src.ledger.get("finished") or {}).get("dfa"):
            session.reference = DFA.from_json(src.ledger["finished"]["dfa"])
            world = session.world
            session.borrowed = [d for d in session.borrowed if session.reference.completes(
                replay(world, d.start, list(d.actions)).word)]

    @staticmethod
    def unseen(s, ctx: JobContext) -> list[InputKey]:
        """The stored answers and uploads the session has not been given, in its order. All
        ids are read: an answer committed late can carry a lower id than one already fed, so
        "ids above the last" would skip it."""
        rows = s.execute(select(AnswerRow.id, AnswerRow.withdrawn_after)
                         .where(AnswerRow.job_id == ctx.job_id)).all()
        ups = s.execute(select(UploadRow.id, UploadRow.after_answer)
                        .where(UploadRow.job_id == ctx.job_id)).all()
        return sorted([InputKey(i) for i, _ in rows if i not in ctx.fed]
                      + [InputKey(after, u) for u, after in ups if u not in ctx.uploads]
                      + [InputKey(after, 0, i) for i, after in rows
                         if after is not None and i not in ctx.withdrawn])

    def feed(self, s, ctx: JobContext, fresh: list[InputKey]) -> bool:
        """Give the session the stored inputs ``fresh`` names; True if there were any."""
        if not fresh:
            return False
        new = _answers(s, AnswerRow.id.in_([k.position for k in fresh
                                            if not k.upload and not k.withdrawal]))
        demos = _demonstrations(s, DemonstrationRow.answer_id.in_([a.id for a, _ in new]),
                               ctx.world.world)
        recorded = _recorded(s, UploadRow.id.in_([k.upload for k in fresh if k.upload]),
                             ctx.world.world)
        inputs = sorted([(InputKey(a.id), _as_input(a, q, demos.get(a.id, [])))
                         for a, q in new] + recorded
                        + [(k, Withdrawal(k.withdrawal)) for k in fresh if k.withdrawal],
                        key=lambda kv: kv[0])
        for key, given in inputs:
            if key.upload:
                ctx.uploads.add(key.upload)
            elif key.withdrawal:
                ctx.withdrawn.add(key.withdrawal)
            else:
                ctx.fed.add(key.position)
            for conflict in ctx.session.receive(given):
                events.emit(s, ctx.job_id, events.Conflicted(conflict.reason,
                            [list(w) for w in conflict.words]))
        events.emit(s, ctx.job_id, events.EffortSpent(job_effort(s, ctx.job_id)))
        ctx.waiting = False
        return True


def _answers(s, condition) -> list[tuple[AnswerRow, Query]]:
    """Stored answers with their queries, in the order they were given."""
    return list(s.execute(
        select(AnswerRow, Query).join(Query, Query.id == AnswerRow.query_id)
        .where(condition).order_by(AnswerRow.id)).all())


def _demonstrations(s, condition, world: World,
                    source: str = "answer_id") -> dict[int, list[Demonstration]]:
    """Stored demonstrations by their source's id (``source``: the answer's, or the
    upload's), in the order they were given (moves named as in the job's world)."""
    demos: dict[int, list[Demonstration]] = {}
    for d in s.scalars(select(DemonstrationRow).where(condition).order_by(DemonstrationRow.id)):
        demos.setdefault(getattr(d, source), []).append(
            Demonstration.of((d.start_row, d.start_col), d.actions, world))
    return demos


def _recorded(s, condition, world: World) -> list[tuple[InputKey, SessionInput]]:
    """Stored uploads as the session's inputs, each with its place in their order."""
    ups = s.execute(select(UploadRow.id, UploadRow.after_answer, UploadRow.uploaded_by)
                    .where(condition)).all()
    if not ups:
        return []
    demos = _demonstrations(s, DemonstrationRow.upload_id.in_([u for u, _, _ in ups]), world,
                            source="upload_id")
    # (an upload's ref is its id, negated: answers' ids are positive)
    return [(InputKey(after, u), Recorded(tuple(demos.get(u, [])), by, -u))
            for u, after, by in ups]


def _inputs(s, job_id: str, world: World
            ) -> tuple[list[SessionInput], set[int], set[int], set[int]]:
    """Everything the job's session was given, in its order; the answers' ids, the
    uploads', and the withdrawn answers'."""
    rows = _answers(s, AnswerRow.job_id == job_id)
    demos = _demonstrations(s, (DemonstrationRow.job_id == job_id)
                            & DemonstrationRow.answer_id.is_not(None), world)
    recorded = _recorded(s, UploadRow.job_id == job_id, world)
    withdrawals = [(InputKey(ans.withdrawn_after, 0, ans.id), Withdrawal(ans.id))
                   for ans, _ in rows if ans.withdrawn_after is not None]
    inputs = sorted([(InputKey(ans.id), _as_input(ans, q, demos.get(ans.id, [])))
                     for ans, q in rows] + recorded + withdrawals, key=lambda kv: kv[0])
    return ([g for _, g in inputs], {ans.id for ans, _ in rows},
            {k.upload for k, _ in recorded}, {k.withdrawal for k, _ in withdrawals})


def _as_input(ans: AnswerRow, q: Query, demos: list[Demonstration]) -> SessionInput:
    """A stored answer as the session's input: a free demonstration, another way, or
    one more vote on a word (a membership answer, or the answer to a word asked again)."""
    voter = ans.voter or ""  # (answers from before voters were kept: one voter)
    if q.kind == QueryKind.DEMONSTRATE:
        return FreeDemonstrations(tuple(demos), voter, ans.id)
    if q.kind == QueryKind.ALTERNATIVE:
        index = int(asked_key(q.key).split(":")[1])
        return AlternativeAnswer(index, tuple(demos), voter, ans.id)
    return Vote(Answer(tuple(q.word or ()), ans.accepted, ans.completed_at), tuple(demos), voter,
                ans.id)
