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
    JobEvent,
    MapRow,
    ModelRow,
    Query,
    utcnow,
)
from ..db.session import Database
from ..learning.atig import (
    AskConfirmation,
    AskDemonstration,
    AskMembership,
    AtigParams,
    AtigSession,
    Finished,
    Train,
)
from ..learning.dfa import DFA
from ..learning.knowledge import Answer
from ..learning.training import Demonstration, Trainer, TrainingParams, TrainingState
from ..learning.world import GridMap

log = logging.getLogger("atig.runner")
UNFINISHED = ("queued", "running", "waiting")


def word_key(word) -> str:
    return ",".join(str(int(a)) for a in word)


def params_from_job(job: Job) -> AtigParams:
    p = dict(job.params)
    training = {k: p.pop(k) for k in list(p) if k in TrainingParams.__dataclass_fields__}
    keep = {k: v for k, v in p.items() if k in AtigParams.__dataclass_fields__}
    return AtigParams(method=job.method, training=TrainingParams(**training), **keep)


def add_event(s, job_id: str, kind: str, data: dict[str, Any]) -> None:
    s.add(JobEvent(job_id=job_id, kind=kind, data=data))


@dataclass
class JobContext:
    job_id: str
    world: GridMap
    params: AtigParams
    session: AtigSession
    fed: set[int] = field(default_factory=set)
    confirm_round: int = 0


class JobRunner:
    def __init__(self, db: Database) -> None:
        self.db = db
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
    async def _run(self, job_id: str) -> None:
        try:
            ctx = await asyncio.to_thread(self._load, job_id)
            if ctx is None:
                return
            while True:
                if self._cancel[job_id].is_set():
                    return
                step = await asyncio.to_thread(ctx.session.next)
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
        except Exception as exc:  # a bug or a broken stored state: fail the job, keep serving
            log.exception("job %s failed", job_id)
            await asyncio.to_thread(self._fail, job_id, f"{type(exc).__name__}: {exc}")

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
            events, fed, rounds = self._events(s, job_id)
            training = {
                r.iteration: TrainingState.from_bytes(r.state)
                for r in s.scalars(select(ModelRow).where(ModelRow.job_id == job_id))
            }
            session = AtigSession.restore(world, params, job.ledger, events, training)
            if job.demonstrations_from:
                self._borrow(s, session, job.demonstrations_from)
            job.status = "running"
            job.phase = "resuming" if job.ledger else "starting"
            add_event(s, job_id, "status", {"status": "running", "phase": job.phase})
        return JobContext(job_id, world, params, session, fed, rounds)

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

    def _events(self, s, job_id: str):
        rows = self._answers(s, job_id)
        demos = self._demonstrations(s, DemonstrationRow.job_id == job_id)
        events: list[tuple[str, Any]] = []
        fed: set[int] = set()
        rounds: dict[str, list[Answer]] = {}
        open_rounds = self._round_sizes(s, job_id)
        for ans, q in rows:
            fed.add(ans.id)
            item = self._as_event(ans, q, demos.get(ans.id, []), rounds, open_rounds)
            if item is not None:
                events.append(item)
        completed = sum(1 for kind, _ in events if kind == "confirm")
        return events, fed, completed

    @staticmethod
    def _round_sizes(s, job_id: str) -> dict[str, int]:
        sizes: dict[str, int] = {}
        keys = s.scalars(select(Query.key).where(Query.job_id == job_id, Query.kind == "confirm"))
        for key in keys:
            rnd = key.split(":")[1]
            sizes[rnd] = sizes.get(rnd, 0) + 1
        return sizes

    @staticmethod
    def _as_event(ans: AnswerRow, q: Query, demos: list[Demonstration],
                  rounds: dict[str, list[Answer]], sizes: dict[str, int]):
        if q.kind == "demonstrate":
            return ("free", demos)
        answer = Answer(tuple(q.word or ()), ans.accepted, ans.completed_at)
        if q.kind == "membership":
            return ("answer", (answer, demos))
        rnd = q.key.split(":")[1]
        rounds.setdefault(rnd, []).append(answer)
        if len(rounds[rnd]) == sizes.get(rnd, 0):
            return ("confirm", rounds[rnd])
        return None

    def _borrow(self, s, session: AtigSession, source_id: str) -> None:
        """A baseline trained on another job's demonstrations, judged by its final DFA."""
        src = s.get(Job, source_id)
        events, _, _ = self._events(s, source_id)
        for kind, payload in events:
            if kind == "free":
                for d in payload:
                    session.demonstrations.append((d, ()))
            elif kind == "answer":
                answer, demos = payload
                session.knowledge.record(answer)
                if answer.accepted:
                    session.demonstrations.extend((d, answer.word) for d in demos)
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
            sizes = self._round_sizes(s, ctx.job_id)
            rounds: dict[str, list[Answer]] = {}
            # confirm answers already fed belong to their rounds too
            for a, q in rows:
                if a.id in ctx.fed and q.kind == "confirm":
                    rounds.setdefault(q.key.split(":")[1], []).append(
                        Answer(tuple(q.word or ()), a.accepted, a.completed_at))
            for a, q in new:
                ctx.fed.add(a.id)
                item = self._as_event(a, q, demos.get(a.id, []), rounds, sizes)
                if item is None:
                    continue  # a confirmation whose round is not complete yet
                kind, payload = item
                if kind == "free":
                    ctx.session.receive_free_demonstrations(payload)
                elif kind == "answer":
                    conflict = ctx.session.receive_answer(*payload)
                    if conflict is not None:
                        add_event(s, ctx.job_id, "conflict", {"reason": conflict.reason,
                                  "words": [list(w) for w in conflict.words]})
                else:
                    ctx.session.receive_confirmation(payload)
                    ctx.confirm_round += 1
            return True

    def _sync_queries(self, ctx: JobContext, step) -> bool:
        """Make the open queries exactly what ``step`` asks (none for training or the end),
        and mark every answer fed so far as acted on — in one transaction."""
        job_id = ctx.job_id
        wanted: list[tuple[str, str, list[int] | None, str, str | None, int]] = []
        if isinstance(step, AskDemonstration):
            wanted.append((f"d:{step.index}", "demonstrate", None, "free demonstration", None,
                           step.demonstrations_wanted))
            phase = "waiting for a demonstration"
        elif isinstance(step, AskMembership):
            for w in step.words:
                wanted.append((f"m:{word_key(w)}", "membership", list(w), step.purpose, None,
                               step.demonstrations_wanted))
            phase = f"waiting for answers ({step.purpose})"
        elif isinstance(step, AskConfirmation):
            rnd = ctx.confirm_round
            for w in step.conflict.words:
                wanted.append((f"c:{rnd}:{word_key(w)}", "confirm", list(w), "confirmation",
                               step.conflict.reason, ctx.params.demonstrations_per_word))
            phase = "waiting for a confirmation"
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
                    s.add(Query(job_id=job_id, seq=seq, kind=kind, key=key, word=word,
                                purpose=purpose, reason=reason, demonstrations_wanted=n))
                    add_event(s, job_id, "query", {"key": key, "kind": kind, "word": word,
                                                   "purpose": purpose})
                    changed = True
                elif q.status == "obsolete":
                    q.status = "open"
                    q.lease_holder = None
                    q.lease_expires_at = None
                    changed = True
            # open questions the session no longer needs (implied since) go away
            for key, q in existing.items():
                if q.status == "open" and key not in keys and q.kind != "confirm":
                    q.status = "obsolete"
                    changed = True
            job = s.get(Job, job_id)
            job.answers_seen = max(ctx.fed, default=0)
            if phase is not None:
                job.status = "waiting"
                job.phase = phase
                add_event(s, job_id, "status", {"status": "waiting", "phase": phase})
        return changed

    def _persist(self, ctx: JobContext, step) -> None:
        sess = ctx.session
        with self.db.session() as s:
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
                if isinstance(step.dfa, DFA) or ctx.params.method != "atig-dirl":
                    job.status = "succeeded"
                else:
                    job.status = "failed"
                    job.error = step.reason
                job.phase = "finished: " + step.reason
                job.success_ratio = step.success_ratio
                for q in s.scalars(select(Query).where(Query.job_id == ctx.job_id,
                                                       Query.status == "open")):
                    q.status = "obsolete"
                add_event(s, ctx.job_id, "finished", {"status": job.status,
                          "success_ratio": step.success_ratio, "reason": step.reason,
                          "dfa": step.dfa.to_json() if step.dfa is not None else None})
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

        def work() -> TrainingState:
            judge = ctx.session.judge(step.hypothesis)
            trainer = Trainer(ctx.world, step.memory, ctx.session.training_demonstrations(),
                              ctx.params.training, judge, state=state)

            def save(st: TrainingState) -> None:
                with self.db.session() as s:
                    row = s.scalar(select(ModelRow).where(ModelRow.job_id == job_id,
                                                          ModelRow.iteration == step.iteration))
                    blob = st.to_bytes()
                    if row is None:
                        s.add(ModelRow(job_id=job_id, iteration=step.iteration, step=st.step,
                                       done=st.done, state=blob, memory_kind=step.memory.kind))
                    else:
                        row.step, row.done, row.state = st.step, st.done, blob

            def progress(t: int, beta: float) -> None:
                with self.db.session() as s:
                    job = s.get(Job, job_id)
                    job.success_ratio = beta
                    add_event(s, job_id, "progress", {"iteration": step.iteration, "step": t,
                                                      "success_ratio": beta})

            return trainer.run(on_checkpoint=save, should_stop=cancel.is_set, on_step=progress)

        assert self.loop is not None
        st = await self.loop.run_in_executor(self.train_pool, work)
        if st.done:
            ctx.session.receive_training(step.iteration, st)

    def _checkpoint(self, job_id: str, iteration: int) -> TrainingState | None:
        with self.db.session() as s:
            row = s.scalar(select(ModelRow).where(ModelRow.job_id == job_id,
                                                  ModelRow.iteration == iteration))
            return TrainingState.from_bytes(row.state) if row is not None else None

    def _set_phase(self, job_id: str, status: str, phase: str) -> None:
        with self.db.session() as s:
            job = s.get(Job, job_id)
            job.status, job.phase = status, phase
            add_event(s, job_id, "status", {"status": status, "phase": phase})

    def _fail(self, job_id: str, error: str) -> None:
        with self.db.session() as s:
            job = s.get(Job, job_id)
            if job is None or job.status not in UNFINISHED:
                return
            job.status, job.phase, job.error = "failed", "failed", error
            s.execute(update(Query).where(Query.job_id == job_id, Query.status == "open")
                      .values(status="obsolete"))
            add_event(s, job_id, "finished", {"status": "failed", "error": error})


def cancel_job(db: Database, job_id: str) -> bool:
    """Mark a job cancelled and close its open queries; False if it had already ended."""
    with db.session() as s:
        job = s.get(Job, job_id)
        if job is None or job.status not in UNFINISHED:
            return False
        job.status, job.phase, job.cancel_requested = "cancelled", "cancelled", True
        job.updated_at = utcnow()
        s.execute(update(Query).where(Query.job_id == job_id, Query.status == "open")
                  .values(status="obsolete"))
        add_event(s, job_id, "finished", {"status": "cancelled"})
    return True
