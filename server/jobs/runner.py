"""The background job runner: drives each job's learning session from stored state.

One asyncio task per unfinished job. The session itself never blocks; the task turns what
it asks for into stored queries and sleeps until answers arrive (no thread is held while a
demonstrator thinks). Training runs in a single worker thread so requests stay fast, and
checkpoints every few steps. Everything is re-read from the database when a job (re)starts,
so a server killed at any moment picks every unfinished job up where it was: answers are
replayed into the session, training resumes from its last checkpoint, and queries are keyed
by word so none is asked twice.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import func, select, update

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
    AskAgain,
    AskAlternative,
    AskDemonstration,
    AskMembership,
    AtigParams,
    AtigSession,
    Finished,
    Train,
)
from ..learning.dfa import DFA
from ..learning.knowledge import Answer
from ..learning.training import Demonstration, Trainer, TrainingState
from ..learning.world import GridMap
from .budget import BudgetExceeded, StepBudget, StepCancelled, StepGuard
from .state import (
    UNFINISHED,
    add_event,
    end_job,
    job_effort,
    params_from_job,
    transition,
    word_key,
)

log = logging.getLogger("atig.runner")
#: no step budget given: generous enough never to stop a real job
UNBOUNDED = StepBudget(seconds=24 * 3600.0, memory_bytes=1 << 40)


class JobEnded(Exception):
    """The job was finished (cancelled, most likely) by someone else; stop driving it."""


@dataclass
class JobContext:
    job_id: str
    world: GridMap
    params: AtigParams
    session: AtigSession
    fed: set[int] = field(default_factory=set)


class JobRunner:
    def __init__(self, db: Database, budget: StepBudget = UNBOUNDED) -> None:
        self.db = db
        self.guard = StepGuard(budget)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.tasks: dict[str, asyncio.Task] = {}
        self._wake: dict[str, asyncio.Event] = {}
        self._queries: dict[str, asyncio.Event] = {}
        self._cancel: dict[str, threading.Event] = {}
        self.train_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="atig-train")

    # -- lifecycle --------------------------------------------------------------------------
    async def start(self) -> None:
        self.loop = asyncio.get_running_loop()
        with self.db.session() as s:
            ids = s.scalars(select(Job.id).where(Job.status.in_(UNFINISHED))
                            .order_by(Job.created_at)).all()
        for job_id in ids:
            self._spawn(job_id)

    async def stop(self) -> None:
        for ev in self._cancel.values():
            ev.set()
        for t in self.tasks.values():
            t.cancel()
        await asyncio.gather(*self.tasks.values(), return_exceptions=True)
        self.train_pool.shutdown(wait=True, cancel_futures=True)
        self.guard.stop()

    def _spawn(self, job_id: str) -> None:
        if job_id in self.tasks and not self.tasks[job_id].done():
            return
        self._cancel.setdefault(job_id, threading.Event())
        self.tasks[job_id] = asyncio.create_task(self._run(job_id), name=f"job-{job_id}")

    # -- thread-safe notifications from request handlers -------------------------------------
    def submit(self, job_id: str) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._spawn, job_id)

    def notify_answer(self, job_id: str) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._wake_event(job_id).set)

    def notify_cancel(self, job_id: str) -> None:
        self._cancel.setdefault(job_id, threading.Event()).set()
        self.notify_answer(job_id)

    def _wake_event(self, job_id: str) -> asyncio.Event:
        return self._wake.setdefault(job_id, asyncio.Event())

    def queries_event(self, job_id: str) -> asyncio.Event:
        """An event set the next time this job's open queries change (for long polls)."""
        return self._queries.setdefault(job_id, asyncio.Event())

    def _queries_changed(self, job_id: str) -> None:
        ev = self._queries.pop(job_id, None)
        if ev is not None:
            ev.set()

    # -- the job loop -----------------------------------------------------------------------
    def _guarded(self, job_id: str, label: str, fn):
        """``fn`` under the step budget, interrupted within a tick when the job is cancelled."""
        return self.guard.call(fn, label, self._cancel[job_id])

    async def _run(self, job_id: str) -> None:
        try:
            ctx = await asyncio.to_thread(self._guarded, job_id, "restoring the job",
                                          lambda: self._load(job_id))
            if ctx is None:
                return
            while True:
                if self._cancel[job_id].is_set():
                    return
                step = await asyncio.to_thread(self._guarded, job_id, "a learning step",
                                               ctx.session.next)
                await asyncio.to_thread(self._persist, ctx, step)
                await asyncio.to_thread(self._sync_queries, ctx, step)
                self._queries_changed(job_id)  # new queries, or answers acted on: wake leases
                if isinstance(step, Finished):
                    return
                if isinstance(step, Train):
                    await self._train(ctx, step)
                    continue
                await self._wait_for_answers(ctx)
        except asyncio.CancelledError:
            raise
        except (StepCancelled, JobEnded):
            return  # cancelled (or ended elsewhere): its stored status already says so
        except BudgetExceeded as exc:
            log.warning("job %s failed: %s", job_id, exc)
            await asyncio.to_thread(self._fail, job_id, str(exc))
        except Exception:  # a bug or a broken stored state: fail the job, keep serving
            incident = uuid.uuid4().hex[:8]
            log.exception("job %s failed (incident %s)", job_id, incident)
            # the details stay in the server log: job.error is read by demonstrators too
            await asyncio.to_thread(self._fail, job_id, "the job stopped on an internal error "
                                    f"(incident {incident}; the server log has the details)")

    async def _wait_for_answers(self, ctx: JobContext) -> None:
        ev = self._wake_event(ctx.job_id)
        while True:
            ev.clear()
            if await asyncio.to_thread(self._feed, ctx):
                return
            if self._cancel[ctx.job_id].is_set():
                return
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(ev.wait(), timeout=10.0)

    # -- database work (in threads) ---------------------------------------------------------
    def _load(self, job_id: str) -> JobContext | None:
        with self.db.session() as s:
            job = s.get(Job, job_id)
            if job is None or job.status not in UNFINISHED:
                return None
            m = s.get(MapRow, job.map_id)
            world = GridMap(np.asarray(m.grid), slip=m.slip)
            params = params_from_job(job)
            events, fed = self._events(s, job_id)
            training = {
                r.iteration: TrainingState.from_bytes(r.state)
                for r in s.scalars(select(ModelRow).where(ModelRow.job_id == job_id))
            }
            session = AtigSession.restore(world, params, job.ledger, events, training)
            if job.demonstrations_from:
                self._borrow(s, session, job.demonstrations_from)
            phase = "resuming" if job.ledger else "starting"
            if not transition(s, job_id, status="running", phase=phase):
                return None  # cancelled meanwhile
            add_event(s, job_id, "status", {"status": "running", "phase": phase})
        return JobContext(job_id, world, params, session, fed)

    @staticmethod
    def _answers(s, job_id: str) -> list[tuple[AnswerRow, Query]]:
        return list(s.execute(
            select(AnswerRow, Query).join(Query, Query.id == AnswerRow.query_id)
            .where(AnswerRow.job_id == job_id).order_by(AnswerRow.id)).all())

    @staticmethod
    def _demonstrations(s, condition) -> dict[int, list[Demonstration]]:
        """Stored demonstrations by answer id, in the order they were given."""
        demos: dict[int, list[Demonstration]] = {}
        for d in s.scalars(select(DemonstrationRow).where(condition).order_by(DemonstrationRow.id)):
            demos.setdefault(d.answer_id, []).append(
                Demonstration.of((d.start_row, d.start_col), d.actions))
        return demos

    def _events(self, s, job_id: str) -> tuple[list[tuple[str, Any]], set[int]]:
        rows = self._answers(s, job_id)
        demos = self._demonstrations(s, DemonstrationRow.job_id == job_id)
        events = [self._as_event(ans, q, demos.get(ans.id, [])) for ans, q in rows]
        return events, {ans.id for ans, _ in rows}

    @staticmethod
    def _as_event(ans: AnswerRow, q: Query, demos: list[Demonstration]) -> tuple[str, Any]:
        """A stored answer as the session's input: a free demonstration, or one more vote on
        a word (a membership answer, or the answer to a word asked again)."""
        if q.kind == "demonstrate":
            return ("free", demos)
        if q.kind == "alternative":
            return ("alternative", (int(q.key.split(":")[1]), demos))
        return ("answer", (Answer(tuple(q.word or ()), ans.accepted, ans.completed_at), demos))

    def _borrow(self, s, session: AtigSession, source_id: str) -> None:
        """A baseline trained on another job's demonstrations, judged by its final DFA."""
        src = s.get(Job, source_id)
        events, _ = self._events(s, source_id)
        for kind, payload in events:
            if kind == "free":
                session.borrowed.extend(payload)
            elif kind == "answer":
                answer, demos = payload
                session.knowledge.record(answer)
                if answer.accepted:
                    session.borrowed.extend(demos)
        if src is not None and src.ledger and (src.ledger.get("finished") or {}).get("dfa"):
            session.reference = DFA.from_json(src.ledger["finished"]["dfa"])

    def _feed(self, ctx: JobContext) -> bool:
        """Feed answers not yet seen into the session; True if there were any."""
        with self.db.session() as s:
            rows = self._answers(s, ctx.job_id)
            new = [(a, q) for a, q in rows if a.id not in ctx.fed]
            if not new:
                return False
            demos = self._demonstrations(s, DemonstrationRow.answer_id.in_([a.id for a, _ in new]))
            for a, q in new:
                ctx.fed.add(a.id)
                kind, payload = self._as_event(a, q, demos.get(a.id, []))
                if kind == "free":
                    ctx.session.receive_free_demonstrations(payload)
                    continue
                if kind == "alternative":
                    ctx.session.receive_alternative(*payload)
                    continue
                for conflict in ctx.session.receive_answer(*payload):
                    add_event(s, ctx.job_id, "conflict", {"reason": conflict.reason,
                              "words": [list(w) for w in conflict.words]})
            add_event(s, ctx.job_id, "effort", job_effort(s, ctx.job_id).to_dict())
            return True

    def _sync_queries(self, ctx: JobContext, step) -> bool:
        """Make the open queries exactly what ``step`` asks (none for training or the end),
        and mark every answer fed so far as acted on — in one transaction."""
        job_id = ctx.job_id
        wanted: list[tuple[str, str, list[int] | None, str, str | None, int]] = []
        start = None
        if isinstance(step, AskDemonstration):
            start = list(step.start) if step.start is not None else None
            reason = None if start is None else (
                f"the policy fails from row {start[0]}, column {start[1]}: start there if you can")
            wanted.append((f"d:{step.index}", "demonstrate", None, "free demonstration", reason,
                           step.demonstrations_wanted))
            phase = "waiting for a demonstration"
        elif isinstance(step, AskMembership):
            for w in step.words:
                wanted.append((f"m:{word_key(w)}", "membership", list(w), step.purpose, None,
                               step.demonstrations_wanted))
            phase = f"waiting for answers ({step.purpose})"
        elif isinstance(step, AskAlternative):
            wanted.append((f"a:{step.index}", "alternative", None, "another way?",
                           "is there a way to complete the task that this hypothesis misses? "
                           "Show it, or say there is none", 1))
            phase = "waiting for an answer (another way?)"
        elif isinstance(step, AskAgain):
            for w, n, reason in zip(step.words, step.votes, step.reasons, strict=True):
                wanted.append((f"c:{n}:{word_key(w)}", "confirm", list(w), "asked again", reason,
                               0))
            phase = "waiting for answers (asked again)"
        else:
            phase = None  # training or finished: nothing to ask
        changed = False
        with self.db.session() as s:
            existing = {q.key: q for q in s.scalars(select(Query).where(Query.job_id == job_id))}
            seq = (s.scalar(select(func.max(Query.seq)).where(Query.job_id == job_id)) or 0)
            keys = set()
            for key, kind, word, purpose, reason, n in wanted:
                keys.add(key)
                q = existing.get(key)
                if q is None:
                    seq += 1
                    hyp_id = None
                    if isinstance(step, AskAlternative):
                        hyp_id = s.scalar(select(HypothesisRow.id).where(
                            HypothesisRow.job_id == job_id,
                            HypothesisRow.iteration == step.iteration))
                    s.add(Query(job_id=job_id, seq=seq, kind=kind, key=key, word=word,
                                purpose=purpose, reason=reason, demonstrations_wanted=n,
                                start=start if kind == "demonstrate" else None,
                                hypothesis_id=hyp_id))
                    add_event(s, job_id, "query", {"key": key, "kind": kind, "word": word,
                                                   "purpose": purpose})
                    changed = True
                elif q.status == "obsolete":
                    changed |= self._move_query(s, q.id, "obsolete", "open")
            # open questions the session no longer needs (implied since) go away; an answer
            # may arrive meanwhile, so each move is conditional on the status read here
            for key, q in existing.items():
                if q.status == "open" and key not in keys:
                    changed |= self._move_query(s, q.id, "open", "obsolete")
            values: dict[str, Any] = {"answers_seen": max(ctx.fed, default=0)}
            if phase is not None:
                values.update(status="waiting", phase=phase)
            if not transition(s, job_id, **values):
                s.rollback()  # no new queries for a job that has ended
                raise JobEnded(job_id)
            if phase is not None:
                add_event(s, job_id, "status", {"status": "waiting", "phase": phase})
        return changed

    @staticmethod
    def _move_query(s, query_id: str, old: str, new: str) -> bool:
        """Change a query's status only if it still has ``old`` (one conditional UPDATE).
        Its lease stays: a query closed and reopened while a demonstrator holds it is still
        theirs, so nobody else answers it in the meantime."""
        res = s.execute(update(Query).where(Query.id == query_id, Query.status == old)
                        .values(status=new))
        return res.rowcount == 1

    def _persist(self, ctx: JobContext, step) -> None:
        sess = ctx.session
        with self.db.session() as s:
            if not transition(s, ctx.job_id):  # takes the write lock: no cancel in between
                raise JobEnded(ctx.job_id)
            job = s.get(Job, ctx.job_id)
            job.ledger = sess.export_ledger()
            job.history = sess.history()
            job.iteration = len(sess.iterations)
            for it in sess.iterations:
                if it.hypothesis is not None and s.scalar(select(HypothesisRow.id).where(
                        HypothesisRow.job_id == ctx.job_id,
                        HypothesisRow.iteration == it.index)) is None:
                    row = HypothesisRow(job_id=ctx.job_id, iteration=it.index,
                                        dfa=it.hypothesis.to_json())
                    s.add(row)
                    s.flush()
                    job.hypothesis_id = row.id
                    add_event(s, ctx.job_id, "hypothesis", {"iteration": it.index,
                              "id": row.id, "states": it.hypothesis.n_states})
            if isinstance(step, Finished):
                ok = step.succeeded
                end_job(s, ctx.job_id, "succeeded" if ok else "failed", {
                    "success_ratio": step.success_ratio, "reason": step.reason,
                    "confirmed_by": step.confirmed_by,
                    "effort": job_effort(s, ctx.job_id).to_dict(),
                    "dfa": step.dfa.to_json() if step.dfa is not None else None},
                    error=None if ok else step.reason, phase="finished: " + step.reason,
                    success_ratio=step.success_ratio)
            else:
                last = sess.iterations[-1] if sess.iterations else None
                if last is not None and last.success_ratio is not None:
                    job.success_ratio = last.success_ratio

    async def _train(self, ctx: JobContext, step: Train) -> None:
        job_id = ctx.job_id
        await asyncio.to_thread(self._set_phase, job_id, "running",
                                f"training the reward network (iteration {step.iteration})")
        cancel = self._cancel[job_id]
        state = await asyncio.to_thread(self._checkpoint, job_id, step.iteration)
        guard = self.guard

        def should_stop() -> bool:
            guard.rearm()  # the time budget is per gradient step
            return cancel.is_set()

        def work() -> TrainingState:
            judge = ctx.session.judge(step.hypothesis)
            trainer = Trainer(ctx.world, step.memory, ctx.session.training_demonstrations(),
                              ctx.params.training, judge, state=state)

            def save(st: TrainingState) -> None:
                with guard.shield(), self.db.session() as s:
                    row = s.scalar(select(ModelRow).where(ModelRow.job_id == job_id,
                                                          ModelRow.iteration == step.iteration))
                    blob = st.to_bytes()
                    if row is None:
                        s.add(ModelRow(job_id=job_id, iteration=step.iteration, step=st.step,
                                       done=st.done, state=blob, memory_kind=step.memory.kind))
                    else:
                        row.step, row.done, row.state = st.step, st.done, blob

            def progress(t: int, beta: float) -> None:
                with guard.shield(), self.db.session() as s:
                    if transition(s, job_id, success_ratio=beta):
                        add_event(s, job_id, "progress", {"iteration": step.iteration,
                                                          "step": t, "success_ratio": beta})

            return trainer.run(on_checkpoint=save, should_stop=should_stop, on_step=progress)

        assert self.loop is not None
        st = await self.loop.run_in_executor(
            self.train_pool, self._guarded, job_id,
            f"training (iteration {step.iteration})", work)
        if st.done:
            ctx.session.receive_training(step.iteration, st)

    def _checkpoint(self, job_id: str, iteration: int) -> TrainingState | None:
        with self.db.session() as s:
            row = s.scalar(select(ModelRow).where(ModelRow.job_id == job_id,
                                                  ModelRow.iteration == iteration))
            return TrainingState.from_bytes(row.state) if row is not None else None

    def _set_phase(self, job_id: str, status: str, phase: str) -> None:
        with self.db.session() as s:
            if not transition(s, job_id, status=status, phase=phase):
                raise JobEnded(job_id)
            add_event(s, job_id, "status", {"status": status, "phase": phase})

    def _fail(self, job_id: str, error: str) -> None:
        """Fail an unfinished job with ``error`` (shown to its demonstrators too)."""
        with self.db.session() as s:
            end_job(s, job_id, "failed", {"error": error}, phase="failed", error=error)


def cancel_job(db: Database, job_id: str) -> bool:
    """Mark a job cancelled and close its open queries; False if it had already ended."""
    with db.session() as s:
        return end_job(s, job_id, "cancelled", {}, phase="cancelled", cancel_requested=True)
