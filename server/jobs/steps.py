"""One job step: advance a job from what is stored, as far as it goes without a person.

:meth:`JobSteps.advance` reads the job (its ledger, its answers in the order they were stored,
its training checkpoints), feeds the answers the session has not seen, and then does what it
can on its own: L* steps, a training run (checkpointed every few gradient steps), a
conjecture check. It stores each outcome as it goes — the ledger, the hypotheses, the open
queries, the events — and returns once the session asks a person something (``WAITING``) or
the job is over. Nothing it needs lives only in memory: a process killed at any moment loses
nothing, and any process may take the next step. Two executors run it, the in-process one
(:mod:`server.jobs.runner`) and Procrastinate workers (:mod:`server.jobs.workers`); steps of
one job never overlap (each executor keeps one lock per job).

The session a step restores is kept in memory for the next step of the same job, and reused
only if the job's stored revision (bumped with every write of its ledger) is still the one
this process wrote (another worker may have moved the job on meanwhile): a cache, never a
source of truth.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import func, or_, select, update

from ..db.models import (
    AnswerRow,
    DemonstrationRow,
    HypothesisRow,
    Job,
    MapRow,
    ModelRow,
    Query,
)
from ..db.session import Database
from ..learning.atig import (
    AlternativeAnswer,
    AskAgain,
    AskAlternative,
    AskDemonstration,
    AskMembership,
    AtigParams,
    AtigSession,
    Finished,
    FreeDemonstrations,
    SessionInput,
    Step,
    Train,
    Vote,
)
from ..learning.dfa import DFA
from ..learning.knowledge import Answer
from ..learning.training import Demonstration, Trainer, TrainingState
from ..learning.world import GridMap
from ..vocabulary import UNFINISHED, Doing, JobStatus, Phase, QueryKind, QueryStatus
from . import events
from .budget import BudgetExceeded, StepCancelled, StepGuard
from .service import world_of
from .state import end_job, job_effort, params_from_job, transition, word_key

log = logging.getLogger("atig.steps")


class Outcome(enum.StrEnum):
    """Where a step left its job."""

    WAITING = "waiting"  # for a person: the next step runs when an answer arrives
    FINISHED = "finished"  # succeeded or failed, by the session's own rule
    ENDED = "ended"  # cancelled, failed on a budget or an error, or gone


class JobEnded(Exception):
    """The job was finished (cancelled, most likely) by someone else; stop driving it."""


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

    @property
    def acted_on(self) -> int:
        """The newest stored answer id the session has been given (0: none)."""
        return max(self.fed, default=0)


class JobSteps:
    """Advances jobs. ``training_slot`` bounds how many training runs share this process (the
    in-process executor trains one at a time so requests stay fast; a worker runs one step
    at a time anyway). ``on_queries_changed(job_id, acted_on)`` is called after a step changed
    a job's open queries (or acted on answers: ``acted_on`` is the newest answer id it has;
    None once the job is over), from the step's thread."""

    def __init__(self, db: Database, guard: StepGuard,
                 training_slot: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext,
                 on_queries_changed: Callable[[str, int | None], None] = (
                     lambda job_id, acted_on: None),
                 ) -> None:
        self.db = db
        self.guard = guard
        self.training_slot = training_slot
        self.on_queries_changed = on_queries_changed
        self._contexts: dict[str, JobContext] = {}
        self._cancel: dict[str, threading.Event] = {}
        self._lock = threading.Lock()

    # -- cancellation -----------------------------------------------------------------------
    def cancel_flag(self, job_id: str) -> threading.Event:
        with self._lock:
            return self._cancel.setdefault(job_id, threading.Event())

    def cancel(self, job_id: str) -> None:
        """Stop the job's running step (if any) within a tick; its stored status says why."""
        self.cancel_flag(job_id).set()

    def held(self) -> dict[str, int]:
        """The jobs whose sessions this process holds, with the revision it stored of each
        (a session is current while the stored job is still at that revision)."""
        return {job_id: ctx.revision for job_id, ctx in list(self._contexts.items())}

    def active(self) -> list[str]:
        """Jobs with a step running in this process now."""
        with self._lock:
            return [j for j, ev in self._cancel.items() if not ev.is_set()]

    # -- the step ---------------------------------------------------------------------------
    def advance(self, job_id: str) -> Outcome:
        """Advance ``job_id`` as far as it goes without a person; never raises for the job's
        own failures (they fail the job, with a reason its demonstrators may read)."""
        outcome = self._advance_or_end(job_id)
        if outcome is Outcome.ENDED:  # its long polls learn at once that it asks nothing more
            self.on_queries_changed(job_id, None)
        return outcome

    def _advance_or_end(self, job_id: str) -> Outcome:
        try:
            return self._advance(job_id)
        except (StepCancelled, JobEnded):
            self._forget(job_id)
            return Outcome.ENDED  # cancelled (or ended elsewhere): its stored status says so
        except BudgetExceeded as exc:
            log.warning("job %s failed: %s", job_id, exc)
            self._forget(job_id)
            self._fail(job_id, str(exc))
            return Outcome.ENDED
        except Exception:  # a bug or a broken stored state: fail the job, keep serving
            incident = uuid.uuid4().hex[:8]
            log.exception("job %s failed (incident %s)", job_id, incident)
            self._forget(job_id)
            # the details stay in the server log: job.error is read by demonstrators too
            self._fail(job_id, "the job stopped on an internal error "
                       f"(incident {incident}; the server log has the details)")
            return Outcome.ENDED
        finally:
            with self._lock:
                ev = self._cancel.get(job_id)
                if ev is not None and not ev.is_set():
                    del self._cancel[job_id]

    def _advance(self, job_id: str) -> Outcome:
        """Two transactions per session step in the common case: the step's outcome stored
        (ledger, hypotheses, queries, status), and the answers that came meanwhile read."""
        cancel = self.cancel_flag(job_id)
        resumed = self._guarded(job_id, "restoring the job", lambda: self._resume(job_id))
        if resumed is None:
            return Outcome.ENDED
        ctx, fed, waiting = resumed
        if not fed and ctx.waiting and waiting:
            return Outcome.WAITING  # woken for nothing new: what it asks is already stored
        while True:
            if cancel.is_set():
                raise StepCancelled(job_id)
            step = self._guarded(job_id, "a learning step", ctx.session.next)
            changed, fresh = self._store(ctx, step)
            if changed:  # (a finished job's answers all count as acted on: it takes no more)
                self.on_queries_changed(job_id, None if isinstance(step, Finished)
                                        else ctx.acted_on)
            if isinstance(step, Finished):
                self._forget(job_id)
                return Outcome.FINISHED
            if isinstance(step, Train):
                self._train(ctx, step)
                continue
            if not fresh:
                ctx.waiting = True
                return Outcome.WAITING
            with self.db.session() as s:  # answers that arrived during the step come in now
                self._feed(s, ctx, fresh)

    def _guarded(self, job_id: str, label: str, fn):
        """``fn`` under the step budget, interrupted within a tick when the job is cancelled."""
        return self.guard.call(fn, label, self.cancel_flag(job_id))

    def _forget(self, job_id: str) -> None:
        self._contexts.pop(job_id, None)

    # -- restoring --------------------------------------------------------------------------
    def _resume(self, job_id: str) -> tuple[JobContext, bool, bool] | None:
        """The job's session (the one kept from this process's last step if the stored job is
        still at the revision that step wrote, else rebuilt from what is stored), fed the
        stored answers it has not seen; whether there were any; and whether the stored job
        says it waits (not so after another process's restore was cut short: its status
        must be stored again). None if the job ended."""
        with self.db.session() as s:
            now = s.execute(select(Job.status, Job.revision).where(Job.id == job_id)).one_or_none()
            if now is None or now.status not in UNFINISHED:
                self._forget(job_id)
                return None
            ctx = self._contexts.get(job_id)
            if ctx is None or ctx.revision != now.revision:
                ctx = self._restore(s, s.get(Job, job_id))
                if ctx is None:
                    return None
                log.info("job %s: restored from the database (revision %s)", job_id,
                         ctx.revision)
                self._contexts[job_id] = ctx
            return ctx, self._feed(s, ctx, self._unseen(s, ctx)), now.status == JobStatus.WAITING

    def _restore(self, s, job: Job) -> JobContext | None:
        job_id = job.id
        world = world_of(s.get(MapRow, job.map_id))
        params = params_from_job(job)
        given, fed = self._inputs(s, job_id)
        training = {
            r.iteration: TrainingState.from_bytes(r.state)
            for r in s.scalars(select(ModelRow).where(ModelRow.job_id == job_id))
        }
        session = AtigSession.restore(world, params, job.ledger, given, training)
        if job.demonstrations_from:
            self._borrow(s, session, job.demonstrations_from)
        if job.status != JobStatus.WAITING:  # new, or a step that was cut short: say so
            phase = Phase(Doing.RESUMING if job.ledger else Doing.STARTING)
            if not transition(s, job_id, status=JobStatus.RUNNING, phase=phase):
                return None  # cancelled meanwhile
            events.emit(s, job_id, events.Status(JobStatus.RUNNING, phase))
        hypotheses = dict(s.execute(select(HypothesisRow.iteration, HypothesisRow.id)
                                    .where(HypothesisRow.job_id == job_id)).all())
        return JobContext(job_id, world, params, session, fed, job.revision, hypotheses)

    @staticmethod
    def _answers(s, condition) -> list[tuple[AnswerRow, Query]]:
        """Stored answers with their queries, in the order they were given."""
        return list(s.execute(
            select(AnswerRow, Query).join(Query, Query.id == AnswerRow.query_id)
            .where(condition).order_by(AnswerRow.id)).all())

    @staticmethod
    def _demonstrations(s, condition) -> dict[int, list[Demonstration]]:
        """Stored demonstrations by answer id, in the order they were given."""
        demos: dict[int, list[Demonstration]] = {}
        for d in s.scalars(select(DemonstrationRow).where(condition).order_by(DemonstrationRow.id)):
            demos.setdefault(d.answer_id, []).append(
                Demonstration.of((d.start_row, d.start_col), d.actions))
        return demos

    def _inputs(self, s, job_id: str) -> tuple[list[SessionInput], set[int]]:
        rows = self._answers(s, AnswerRow.job_id == job_id)
        demos = self._demonstrations(s, DemonstrationRow.job_id == job_id)
        given = [self._as_input(ans, q, demos.get(ans.id, [])) for ans, q in rows]
        return given, {ans.id for ans, _ in rows}

    @staticmethod
    def _as_input(ans: AnswerRow, q: Query, demos: list[Demonstration]) -> SessionInput:
        """A stored answer as the session's input: a free demonstration, another way, or
        one more vote on a word (a membership answer, or the answer to a word asked again)."""
        if q.kind == QueryKind.DEMONSTRATE:
            return FreeDemonstrations(tuple(demos))
        if q.kind == QueryKind.ALTERNATIVE:
            return AlternativeAnswer(int(q.key.split(":")[1]), tuple(demos))
        return Vote(Answer(tuple(q.word or ()), ans.accepted, ans.completed_at), tuple(demos))

    def _borrow(self, s, session: AtigSession, source_id: str) -> None:
        """A baseline trained on another job's demonstrations, judged by its final DFA."""
        src = s.get(Job, source_id)
        given, _ = self._inputs(s, source_id)
        for g in given:
            if isinstance(g, FreeDemonstrations):
                session.borrowed.extend(g.demonstrations)
            elif isinstance(g, Vote):
                session.knowledge.record(g.answer)
                if g.answer.accepted:
                    session.borrowed.extend(g.demonstrations)
        if src is not None and src.ledger and (src.ledger.get("finished") or {}).get("dfa"):
            session.reference = DFA.from_json(src.ledger["finished"]["dfa"])

    # -- feeding ----------------------------------------------------------------------------
    @staticmethod
    def _unseen(s, ctx: JobContext) -> list[int]:
        """Ids of the stored answers the session has not been given. All ids are read: an
        answer committed late can carry a lower id than one already fed, so "ids above the
        last" would skip it."""
        ids = s.scalars(select(AnswerRow.id).where(AnswerRow.job_id == ctx.job_id)).all()
        return [i for i in ids if i not in ctx.fed]

    def _feed(self, s, ctx: JobContext, fresh: list[int]) -> bool:
        """Give the session the stored answers ``fresh`` names; True if there were any."""
        if not fresh:
            return False
        new = self._answers(s, AnswerRow.id.in_(fresh))
        demos = self._demonstrations(s, DemonstrationRow.answer_id.in_([a.id for a, _ in new]))
        for a, q in new:
            ctx.fed.add(a.id)
            for conflict in ctx.session.receive(self._as_input(a, q, demos.get(a.id, []))):
                events.emit(s, ctx.job_id, events.Conflicted(conflict.reason,
                            [list(w) for w in conflict.words]))
        events.emit(s, ctx.job_id, events.EffortSpent(job_effort(s, ctx.job_id)))
        ctx.waiting = False
        return True

    # -- storing ----------------------------------------------------------------------------
    def _store(self, ctx: JobContext, step: Step) -> tuple[bool, list[int]]:
        """Store what ``step`` leaves — the ledger, new hypotheses, and either the job's end
        or its open queries made exactly what the step asks (none for training), every answer
        fed so far marked acted on — in one transaction. Returns whether the open queries
        changed, and the answers stored meanwhile that the session has not seen."""
        job_id = ctx.job_id
        sess = ctx.session
        with self.db.session() as s:
            job = s.execute(select(Job.status, Job.phase, Job.answers_seen)
                            .where(Job.id == job_id)).one_or_none()
            if job is None or job.status not in UNFINISHED:
                raise JobEnded(job_id)
            acted_on, shown = job.answers_seen or 0, (job.status, job.phase)
            values: dict[str, Any] = {"ledger": sess.export_ledger(), "history": sess.history(),
                                      "iteration": len(sess.iterations)}
            for it in sess.iterations:
                if it.hypothesis is not None and it.index not in ctx.hypotheses:
                    row = HypothesisRow(job_id=job_id, iteration=it.index,
                                        dfa=it.hypothesis.to_json())
                    s.add(row)
                    s.flush()
                    ctx.hypotheses[it.index] = values["hypothesis_id"] = row.id
                    events.emit(s, job_id, events.Hypothesized(it.index, row.id,
                                                               it.hypothesis.n_states))
            if isinstance(step, Finished):
                verdict = events.Verdict(step.success_ratio, step.reason, step.confirmed_by,
                                         job_effort(s, job_id),
                                         step.dfa.to_json() if step.dfa is not None else None)
                status = JobStatus.SUCCEEDED if step.succeeded else JobStatus.FAILED
                if not end_job(s, job_id, events.Finished(status, verdict=verdict),
                               success_ratio=step.success_ratio, revision=Job.revision + 1,
                               **values):
                    raise JobEnded(job_id)
                return True, []
            last = sess.iterations[-1] if sess.iterations else None
            if last is not None and last.success_ratio is not None:
                values["success_ratio"] = last.success_ratio
            changed, phase = self._sync_queries(s, ctx, step)
            seen = ctx.acted_on
            values["answers_seen"] = seen
            announce = phase is not None and shown != (JobStatus.WAITING, phase.text)
            if phase is not None:
                values.update(status=JobStatus.WAITING, phase=phase)
            revision = transition(s, job_id, returning=Job.revision,
                                  revision=Job.revision + 1, **values)
            if revision is None:
                s.rollback()  # no new queries for a job that has ended
                raise JobEnded(job_id)
            ctx.revision = revision
            if announce:
                events.emit(s, job_id, events.Status(JobStatus.WAITING, phase))
            # answers acted on: a lease held back until they were is free to go
            changed |= seen != acted_on
            return changed, self._unseen(s, ctx)

    def _sync_queries(self, s, ctx: JobContext, step: Step) -> tuple[bool, Phase | None]:
        """Make the job's open queries exactly what ``step`` asks; whether they changed, and
        the job's phase while they are open (None: nothing is asked)."""
        job_id = ctx.job_id
        wanted, phase = _wanted_queries(step)
        start = list(step.start) if isinstance(step, AskDemonstration) and step.start else None
        keys = {spec.key for spec in wanted}
        # only the queries this can change: the open ones, and the wanted ones (any status)
        existing = {q.key: q for q in s.scalars(select(Query).where(
            Query.job_id == job_id, or_(Query.status == QueryStatus.OPEN, Query.key.in_(keys))))}
        changed = False
        seq: int | None = None
        for spec in wanted:
            q = existing.get(spec.key)
            if q is None:
                if seq is None:
                    seq = s.scalar(select(func.max(Query.seq)).where(Query.job_id == job_id)) or 0
                seq += 1
                s.add(Query(job_id=job_id, seq=seq, kind=spec.kind, key=spec.key,
                            word=spec.word, purpose=spec.purpose, reason=spec.reason,
                            demonstrations_wanted=spec.demonstrations_wanted,
                            start=start if spec.kind == QueryKind.DEMONSTRATE else None,
                            hypothesis_id=ctx.hypotheses.get(step.iteration)
                            if isinstance(step, AskAlternative) else None))
                events.emit(s, job_id, events.Asked(spec.key, spec.kind, spec.word, spec.purpose))
                changed = True
            elif q.status == QueryStatus.OBSOLETE:
                changed |= _move_query(s, q.id, QueryStatus.OBSOLETE, QueryStatus.OPEN)
        # open questions the session no longer needs (implied since) go away; an answer
        # may arrive meanwhile, so each move is conditional on the status read here
        for key, q in existing.items():
            if q.status == QueryStatus.OPEN and key not in keys:
                changed |= _move_query(s, q.id, QueryStatus.OPEN, QueryStatus.OBSOLETE)
        return changed, phase

    # -- training ---------------------------------------------------------------------------
    def _train(self, ctx: JobContext, step: Train) -> None:
        job_id = ctx.job_id
        self._set_phase(job_id, JobStatus.RUNNING, Phase(Doing.TRAINING, iteration=step.iteration))
        cancel = self.cancel_flag(job_id)
        guard = self.guard
        state = self._checkpoint(job_id, step.iteration)

        def should_stop() -> bool:
            guard.rearm()  # the time budget is per gradient step
            return cancel.is_set()

        def save(st: TrainingState) -> None:
            blob = st.to_bytes()
            with guard.shield(), self.db.session() as s:
                # one UPDATE (the stored blob is never read back just to be replaced)
                if s.execute(update(ModelRow).where(
                        ModelRow.job_id == job_id, ModelRow.iteration == step.iteration)
                        .values(step=st.step, done=st.done, state=blob)).rowcount == 0:
                    s.add(ModelRow(job_id=job_id, iteration=step.iteration, step=st.step,
                                   done=st.done, state=blob, memory_kind=step.memory.kind))

        def progress(t: int, beta: float) -> None:
            with guard.shield(), self.db.session() as s:
                if transition(s, job_id, success_ratio=beta):
                    events.emit(s, job_id, events.Progress(step.iteration, t, beta))

        def work() -> TrainingState:
            trainer = Trainer(ctx.world, step.memory, ctx.session.training_demonstrations(),
                              ctx.params.training, ctx.session.judge(step.hypothesis), state=state)
            return trainer.run(on_checkpoint=save, should_stop=should_stop, on_step=progress)

        with self.training_slot():
            st = self._guarded(job_id, f"training (iteration {step.iteration})", work)
        if not st.done:
            raise StepCancelled(job_id)
        ctx.session.receive_training(step.iteration, st)

    def _checkpoint(self, job_id: str, iteration: int) -> TrainingState | None:
        with self.db.session() as s:
            row = s.scalar(select(ModelRow).where(ModelRow.job_id == job_id,
                                                  ModelRow.iteration == iteration))
            return TrainingState.from_bytes(row.state) if row is not None else None

    def _set_phase(self, job_id: str, status: JobStatus, phase: Phase) -> None:
        with self.db.session() as s:
            if not transition(s, job_id, status=status, phase=phase):
                raise JobEnded(job_id)
            events.emit(s, job_id, events.Status(status, phase))

    def _fail(self, job_id: str, error: str) -> None:
        """Fail an unfinished job with ``error`` (shown to its demonstrators too)."""
        with self.db.session() as s:
            end_job(s, job_id, events.Finished(JobStatus.FAILED, error=error))


@dataclass(frozen=True)
class QuerySpec:
    """One query a step asks for, as it is stored (``key`` names it across restarts)."""

    key: str
    kind: QueryKind
    word: list[int] | None
    purpose: str
    reason: str | None
    demonstrations_wanted: int


def _wanted_queries(step: Step) -> tuple[list[QuerySpec], Phase | None]:
    """The queries ``step`` asks for, and the job's phase while they are open (None: nothing
    is asked)."""
    if isinstance(step, AskDemonstration):
        reason = None if step.start is None else (
            f"the policy fails from row {step.start[0]}, column {step.start[1]}: "
            "start there if you can")
        kind = QueryKind.DEMONSTRATE
        return ([QuerySpec(f"d:{step.index}", kind, None, kind.spec.purpose, reason,
                           step.demonstrations_wanted)], Phase.asking(kind))
    if isinstance(step, AskMembership):
        kind = QueryKind.MEMBERSHIP
        return ([QuerySpec(f"m:{word_key(w)}", kind, list(w), step.purpose, None,
                           step.demonstrations_wanted) for w in step.words],
                Phase.asking(kind, step.purpose))
    if isinstance(step, AskAlternative):
        kind = QueryKind.ALTERNATIVE
        return ([QuerySpec(f"a:{step.index}", kind, None, kind.spec.purpose,
                           "is there a way to complete the task that this hypothesis misses? "
                           "Show it, or say there is none", 1)], Phase.asking(kind))
    if isinstance(step, AskAgain):
        kind = QueryKind.CONFIRM
        return ([QuerySpec(f"c:{n}:{word_key(w)}", kind, list(w), kind.spec.purpose, reason, 0)
                 for w, n, reason in zip(step.words, step.votes, step.reasons, strict=True)],
                Phase.asking(kind))
    return [], None  # training or finished: nothing to ask


def _move_query(s, query_id: str, old: str, new: str) -> bool:
    """Change a query's status only if it still has ``old`` (one conditional UPDATE).
    Its lease stays: a query closed and reopened while a demonstrator holds it is still
    theirs, so nobody else answers it in the meantime."""
    res = s.execute(update(Query).where(Query.id == query_id, Query.status == old)
                    .values(status=new))
    return res.rowcount == 1
