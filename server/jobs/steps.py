"""One job step: advance a job from what is stored, as far as it goes without a person.

:meth:`JobSteps.advance` reads the job (its ledger, its answers in the order they were stored,
its training checkpoints), feeds the answers the session has not seen, and then does what it
can on its own: L* steps, a training run (checkpointed every few gradient steps), a
conjecture check. It stores each outcome as it goes — the ledger, the hypotheses, the open
queries, the events — and returns once the session asks a person something (``WAITING``) or
the job is over. Nothing it needs lives only in memory: a process killed at any moment loses
nothing, and any process may take the next step. Two executors run it, the in-process one
(:mod:`server.jobs.runner`) and Procrastinate workers (:mod:`server.jobs.worker`); steps of
one job never overlap (each executor keeps one lock per job).

The session a step restores is kept for the job's next step (:mod:`server.jobs.sessions`).
"""

from __future__ import annotations

import contextlib
import enum
import logging
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, or_, select, update

from ..db.models import HypothesisRow, Job, ModelRow, Query
from ..db.session import Database
from ..learning.protocol import (
    AskAgain,
    AskAlternative,
    AskDemonstration,
    AskMembership,
    Finished,
    Step,
    Train,
)
from ..learning.training import Trainer, TrainingState
from ..vocabulary import UNFINISHED, Doing, JobStatus, Phase, QueryKind, QueryStatus
from . import events
from .budget import BudgetExceeded, StepCancelled, StepGuard
from .queries import not_for_of
from .sessions import InputKey, JobContext, JobSessions
from .state import ClaimLost, end_job, hold, job_effort, lost, transition, word_key
from .transient import BACKOFF, is_transient

log = logging.getLogger("atig.steps")


class Outcome(enum.StrEnum):
    """Where a step left its job."""

    WAITING = "waiting"  # for a person: the next step runs when an answer arrives
    FINISHED = "finished"  # succeeded or failed, by the session's own rule
    ENDED = "ended"  # cancelled, failed on a budget or an error, or gone
    #: another step took the job over while this one stalled: this one wrote nothing more
    SUPERSEDED = "superseded"
    #: the database kept failing (a long outage): nothing was lost, the next step goes on
    DEFERRED = "deferred"


class JobEnded(Exception):
    """The job was finished (cancelled, most likely) by someone else; stop driving it."""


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
        self.sessions = JobSessions(db)
        self._cancel: dict[str, threading.Event] = {}
        self._lock = threading.Lock()

    # -- cancellation -----------------------------------------------------------------------
    def cancel_flag(self, job_id: str) -> threading.Event:
        with self._lock:
            return self._cancel.setdefault(job_id, threading.Event())

    def cancel(self, job_id: str) -> None:
        """Stop the job's running step (if any) within a tick; its stored status says why."""
        self.cancel_flag(job_id).set()

    def active(self) -> list[str]:
        """Jobs with a step running in this process now."""
        with self._lock:
            return [j for j, ev in self._cancel.items() if not ev.is_set()]

    # -- the step ---------------------------------------------------------------------------
    def advance(self, job_id: str) -> Outcome:
        """Advance ``job_id`` as far as it goes without a person; never raises for the job's
        own failures (they fail the job, with a reason its demonstrators may read). The
        database's own errors (:mod:`.transient`) never fail it: the step runs again, after
        a pause, up to :data:`~.transient.BACKOFF`'s length, then returns ``DEFERRED``."""
        for pause in (*BACKOFF, None):
            outcome = self._advance_or_end(job_id)
            if outcome is not Outcome.DEFERRED:
                break
            if pause is None or self.cancel_flag(job_id).wait(pause):  # (a cancel: at once)
                break
        if outcome is Outcome.ENDED:  # its long polls learn at once that it asks nothing more
            self.on_queries_changed(job_id, None)
        return outcome

    def _advance_or_end(self, job_id: str) -> Outcome:
        try:
            return self._advance(job_id)
        except (StepCancelled, JobEnded):
            self.sessions.forget(job_id)
            return Outcome.ENDED  # cancelled (or ended elsewhere): its stored status says so
        except ClaimLost:
            log.warning("job %s: another step took it over while this one stalled; this one "
                        "stops and writes nothing more", job_id)
            self.sessions.forget(job_id)
            return Outcome.SUPERSEDED
        except BudgetExceeded as exc:
            log.warning("job %s failed: %s", job_id, exc)
            self.sessions.forget(job_id)
            return self._fail(job_id, str(exc))
        except Exception as exc:  # a bug or a broken stored state: fail the job, keep serving
            self.sessions.forget(job_id)  # (a session cut short is restored from the database)
            if is_transient(exc):
                log.warning("job %s: the database failed during the step (%s); trying it "
                            "again", job_id, exc)
                return Outcome.DEFERRED
            incident = uuid.uuid4().hex[:8]
            log.exception("job %s failed (incident %s)", job_id, incident)
            # the details stay in the server log: job.error is read by demonstrators too
            return self._fail(job_id, "the job stopped on an internal error "
                              f"(incident {incident}; the server log has the details)")
        finally:
            with self._lock:
                ev = self._cancel.get(job_id)
                if ev is not None and not ev.is_set():
                    del self._cancel[job_id]

    def _advance(self, job_id: str) -> Outcome:
        """Two transactions per session step in the common case: the step's outcome stored
        (ledger, hypotheses, queries, status), and the answers that came meanwhile read."""
        cancel = self.cancel_flag(job_id)
        resumed = self._guarded(job_id, "restoring the job", lambda: self.sessions.resume(job_id))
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
                self.sessions.forget(job_id)
                return Outcome.FINISHED
            if isinstance(step, Train):
                self._train(ctx, step)
                continue
            if not fresh:
                ctx.waiting = True
                return Outcome.WAITING
            with self.db.session() as s:  # answers that arrived during the step come in now
                self.sessions.feed(s, ctx, fresh)
                if not hold(s, job_id, ctx.claim):
                    raise JobEnded(job_id)

    def _guarded(self, job_id: str, label: str, fn):
        """``fn`` under the step budget, interrupted within a tick when the job is cancelled."""
        return self.guard.call(fn, label, self.cancel_flag(job_id))

    # -- storing ----------------------------------------------------------------------------
    def _store(self, ctx: JobContext, step: Step) -> tuple[bool, list[InputKey]]:
        """Store what ``step`` leaves — the ledger, new hypotheses, and either the job's end
        or its open queries made exactly what the step asks (none for training), every answer
        fed so far marked acted on — in one transaction. Returns whether the open queries
        changed, and the answers and uploads stored meanwhile that the session has not seen."""
        job_id = ctx.job_id
        sess = ctx.session
        with self.db.session() as s:
            job = s.execute(select(Job.status, Job.phase, Job.answers_seen, Job.claim)
                            .where(Job.id == job_id)).one_or_none()
            if job is None or job.status not in UNFINISHED:
                raise JobEnded(job_id)
            if job.claim != ctx.claim:  # (checked again by the UPDATE that ends this)
                raise ClaimLost(job_id)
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
                               claim=ctx.claim, success_ratio=step.success_ratio,
                               revision=Job.revision + 1, **values):
                    lost(s, job_id)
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
            revision = transition(s, job_id, returning=Job.revision, claim=ctx.claim,
                                  revision=Job.revision + 1, **values)
            if revision is None:
                lost(s, job_id)  # no new queries for a job that has ended
                raise JobEnded(job_id)
            ctx.revision = revision
            if announce:
                events.emit(s, job_id, events.Status(JobStatus.WAITING, phase))
            # answers acted on: a lease held back until they were is free to go
            changed |= seen != acted_on
            return changed, self.sessions.unseen(s, ctx)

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
                            not_for=not_for_of(spec.not_for),
                            start=start if spec.kind == QueryKind.DEMONSTRATE else None,
                            hypothesis_id=ctx.hypotheses.get(step.iteration)
                            if isinstance(step, AskAlternative) else None))
                events.emit(s, job_id, events.Asked(spec.key, spec.kind, spec.word, spec.purpose))
                changed = True
            elif q.status == QueryStatus.OBSOLETE:
                changed |= _move_query(s, q.id, QueryStatus.OBSOLETE, QueryStatus.OPEN)
            elif q.status == QueryStatus.OPEN and q.reason != spec.reason:
                q.reason = spec.reason  # why it is asked changed (an answer was taken back)
        # open questions the session no longer needs (implied since) go away; an answer
        # may arrive meanwhile, so each move is conditional on the status read here
        for key, q in existing.items():
            if q.status == QueryStatus.OPEN and key not in keys:
                changed |= _move_query(s, q.id, QueryStatus.OPEN, QueryStatus.OBSOLETE)
        return changed, phase

    # -- training ---------------------------------------------------------------------------
    def _train(self, ctx: JobContext, step: Train) -> None:
        job_id = ctx.job_id
        self._set_phase(ctx, JobStatus.RUNNING, Phase(Doing.TRAINING, iteration=step.iteration))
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
                s.flush()
                if not hold(s, job_id, ctx.claim):
                    raise JobEnded(job_id)

        def progress(t: int, beta: float) -> None:
            with guard.shield(), self.db.session() as s:
                if transition(s, job_id, success_ratio=beta, claim=ctx.claim):
                    events.emit(s, job_id, events.Progress(step.iteration, t, beta))
                else:
                    lost(s, job_id)  # (ended: the cancel flag stops the training)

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

    def _set_phase(self, ctx: JobContext, status: JobStatus, phase: Phase) -> None:
        with self.db.session() as s:
            if not transition(s, ctx.job_id, status=status, phase=phase, claim=ctx.claim):
                lost(s, ctx.job_id)
                raise JobEnded(ctx.job_id)
            events.emit(s, ctx.job_id, events.Status(status, phase))

    def _fail(self, job_id: str, error: str) -> Outcome:
        """Fail an unfinished job with ``error`` (shown to its demonstrators too), unless
        another step has claimed it since this one started (then this one's failure is
        moot: ``SUPERSEDED``)."""
        claim = self.sessions.claims.get(job_id)
        if claim is None:  # the step failed before it claimed the job: it wrote nothing
            return Outcome.DEFERRED
        try:
            with self.db.session() as s:
                if end_job(s, job_id, events.Finished(JobStatus.FAILED, error=error),
                           claim=claim):
                    return Outcome.ENDED
                lost(s, job_id)
                return Outcome.ENDED  # it had ended already
        except ClaimLost:
            log.warning("job %s: the failure above is moot, another step holds the job",
                        job_id)
            return Outcome.SUPERSEDED
        except Exception as exc:
            if is_transient(exc):
                return Outcome.DEFERRED
            raise


@dataclass(frozen=True)
class QuerySpec:
    """One query a step asks for, as it is stored (``key`` names it across restarts)."""

    key: str
    kind: QueryKind
    word: list[int] | None
    purpose: str
    reason: str | None
    demonstrations_wanted: int
    #: the voters who can't answer it (it needs another person's vote)
    not_for: tuple[str, ...] = ()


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
        barred = step.not_for or ((),) * len(step.words)
        return ([QuerySpec(f"c:{n}:{word_key(w)}", kind, list(w), kind.spec.purpose, reason, 0,
                           voters)
                 for w, n, reason, voters in zip(step.words, step.votes, step.reasons, barred,
                                                 strict=True)],
                Phase.asking(kind))
    return [], None  # training or finished: nothing to ask


def _move_query(s, query_id: str, old: str, new: str) -> bool:
    """Change a query's status only if it still has ``old`` (one conditional UPDATE).
    Its lease stays: a query closed and reopened while a demonstrator holds it is still
    theirs, so nobody else answers it in the meantime."""
    res = s.execute(update(Query).where(Query.id == query_id, Query.status == old)
                    .values(status=new))
    return res.rowcount == 1
