"""Evaluations: a job's trained policy measured on other maps, run as job work.

The web tier stores what was asked (:func:`request_evaluation`, which checks in the request
everything that can fail cheaply) and hands the id to the executor; whatever runs job work —
the in-process runner (:mod:`server.jobs.runner`) or a Procrastinate worker
(:mod:`server.jobs.worker`) — computes it (:func:`run_evaluation`: soft value iteration
and rollouts on every map, seconds of CPU each on a large one) and stores the outcome. The
web tier only reads the stored row (:func:`read_evaluation`), so it never plans or rolls out.

A pending evaluation can be cancelled (:func:`cancel_evaluation`): the row is stored
``cancelled`` at once, and a run of it stops, writing nothing. Whatever runs it looks at the
row between two maps, and an executor that holds the run's :class:`EvaluationFlags` flag (set
by the same process, or by a worker's sweep that saw the row change) stops it within a tick
of the step guard, in the middle of a map's planning or rollouts.
"""

from __future__ import annotations

import itertools
import logging
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from ..db.models import EvaluationRow, HypothesisRow, Job, MapRow, utcnow
from ..db.session import Database
from ..errors import Busy, Conflict, DomainError, Invalid, NotFound
from ..learning.atig import memory_for
from ..learning.dfa import DFA
from ..learning.evaluate import success_on, task_judge
from ..learning.mapgen import GenerationError, generate_map
from ..learning.training import TrainingState
from ..learning.world import GridMap, World
from .budget import BudgetExceeded, StepCancelled, StepGuard
from .service import final_model, get_job, get_map, world_of
from .state import params_from_job

log = logging.getLogger("atig.evaluations")
EvaluationStatus = Literal["pending", "done", "failed", "cancelled"]
#: the longest error message stored on a failed evaluation
MAX_ERROR = 500


@dataclass(frozen=True)
class Generated:
    """``count`` generated maps of one size, seeds ``seed``, ``seed + 1``, ..."""

    height: int
    width: int
    seed: int
    count: int


# -- the web tier's side ---------------------------------------------------------------------
def request_evaluation(db: Database, job_id: str, maps: Sequence[str], generated: Generated | None,
                       rollouts: int, max_pending: int | None = None,
                       max_pending_total: int | None = None) -> str:
    """Store a pending evaluation of the job's final policy on ``maps`` (ids) and the
    ``generated`` ones; returns its id. NotFound for an unknown job or map, Conflict while the
    job has no trained model or no DFA to judge by, Busy while ``max_pending`` of the job's
    evaluations wait already, or ``max_pending_total`` of all jobs' (each is seconds of CPU
    on whatever runs job work)."""
    if not maps and (generated is None or generated.count < 1):
        raise Invalid("nothing to evaluate on: give map ids or a count of generated maps")
    with db.session() as s:
        job = get_job(s, job_id)
        pending = EvaluationRow.status == "pending"
        if max_pending is not None and s.scalar(select(func.count()).where(
                EvaluationRow.job_id == job.id, pending)) >= max_pending:
            raise Busy(f"{max_pending} evaluations of this job are still pending: ask again "
                       "once one is done")
        if max_pending_total is not None and s.scalar(
                select(func.count()).where(pending)) >= max_pending_total:
            raise Busy(f"{max_pending_total} evaluations are still pending on this server (of "
                       "all jobs): ask again once one is done")
        known = {r.id: r for r in s.scalars(select(MapRow).where(MapRow.id.in_(list(maps))))}
        missing = next((m for m in maps if m not in known), None)
        if missing is not None:
            raise NotFound(f"no map {missing!r}")
        own = World.from_json(get_map(s, job.map_id).world)
        for m in maps:
            other = World.from_json(known[m].world)
            if other.fingerprint != own.fingerprint:
                raise Invalid(f"map {m!r} is of another world (fingerprint {other.fingerprint}) "
                              f"than the job's map ({own.fingerprint}); a policy is evaluated "
                              "on maps of its own world")
        _, dfa = final_model(s, job)
        _judge_dfa(s, job, dfa)
        g = generated
        row = EvaluationRow(job_id=job.id, status="pending", request={
            "maps": list(maps), "generate": None if g is None else
            {"height": g.height, "width": g.width, "seed": g.seed},
            "count": 0 if g is None else g.count, "rollouts": rollouts})
        s.add(row)
        s.flush()
        return row.id


def read_evaluation(db: Database, job_id: str, evaluation_id: str) -> EvaluationRow:
    """One evaluation of the job; NotFound if there is none of that id for this job."""
    with db.session() as s:
        get_job(s, job_id)
        row = s.get(EvaluationRow, evaluation_id)
        if row is None or row.job_id != job_id:
            raise NotFound(f"no evaluation {evaluation_id!r} of job {job_id!r}")
        return row


def cancel_evaluation(db: Database, job_id: str, evaluation_id: str) -> EvaluationRow:
    """Store a pending evaluation ``cancelled`` (a run of it then stops and writes nothing);
    NotFound as :func:`read_evaluation`, Conflict for one that is finished already."""
    with db.session() as s:
        get_job(s, job_id)
        row = s.get(EvaluationRow, evaluation_id)
        if row is None or row.job_id != job_id:
            raise NotFound(f"no evaluation {evaluation_id!r} of job {job_id!r}")
        # conditional: a run that stores its outcome meanwhile wins, and this one says so
        done = s.execute(update(EvaluationRow).where(EvaluationRow.id == evaluation_id,
                                                     EvaluationRow.status == "pending")
                         .values(status="cancelled", finished_at=utcnow(),
                                 error="cancelled before it was done")).rowcount
        s.refresh(row)
        if not done:
            raise Conflict(f"evaluation {evaluation_id!r} is {row.status} already: only a "
                           "pending one can be cancelled")
        return row


class EvaluationFlags:
    """The cancel flags of the evaluations running in this process (thread-safe): a run
    takes its flag (:meth:`flag`) and hands it to the step guard; :meth:`cancel` stops it."""

    def __init__(self) -> None:
        self._flags: dict[str, threading.Event] = {}
        self._lock = threading.Lock()

    def flag(self, evaluation_id: str) -> threading.Event:
        with self._lock:
            return self._flags.setdefault(evaluation_id, threading.Event())

    def cancel(self, evaluation_id: str) -> None:
        """Stop the evaluation's run here, if one runs (else nothing)."""
        with self._lock:
            ev = self._flags.get(evaluation_id)
        if ev is not None:
            ev.set()

    def cancel_all(self) -> None:
        with self._lock:
            for ev in self._flags.values():
                ev.set()

    def forget(self, evaluation_id: str) -> None:
        with self._lock:
            self._flags.pop(evaluation_id, None)

    def running(self) -> list[str]:
        """Evaluations running here and not told to stop yet."""
        with self._lock:
            return [e for e, ev in self._flags.items() if not ev.is_set()]


def no_longer_pending(db: Database, evaluation_ids: Sequence[str]) -> list[str]:
    """Those of ``evaluation_ids`` that are not pending any more (cancelled, most likely)."""
    if not evaluation_ids:
        return []
    with db.session() as s:
        still = set(s.scalars(select(EvaluationRow.id).where(
            EvaluationRow.id.in_(list(evaluation_ids)), EvaluationRow.status == "pending")))
    return [e for e in evaluation_ids if e not in still]


def list_evaluations(db: Database, job_id: str) -> list[EvaluationRow]:
    """The job's evaluations, newest first."""
    with db.session() as s:
        get_job(s, job_id)
        return list(s.scalars(select(EvaluationRow).where(EvaluationRow.job_id == job_id)
                              .order_by(EvaluationRow.created_at.desc(),
                                        EvaluationRow.id.desc())))


def pending_evaluations(db: Database, *where: Any) -> list[str]:
    """Every evaluation not run yet (and meeting ``where``), oldest first (an executor at
    start runs them)."""
    with db.session() as s:
        return list(s.scalars(select(EvaluationRow.id)
                              .where(EvaluationRow.status == "pending", *where)
                              .order_by(EvaluationRow.created_at)))


# -- the executor's side ---------------------------------------------------------------------
@dataclass(frozen=True)
class _Plan:
    """What one evaluation needs, read from the database before the compute starts."""

    names: list[str]
    worlds: list[GridMap]
    #: the job's world: generated maps are of it
    world: World
    generate: dict[str, int] | None
    count: int
    rollouts: int
    method: str
    dfa: DFA | None
    judge_dfa: DFA
    judged_by: str
    state: TrainingState
    gamma: float
    seed: int

    def _generated(self) -> list[tuple[int, int, int]]:
        """(height, width, seed) of each generated map, in order."""
        g = self.generate
        return [] if g is None else [(g["height"], g["width"], g["seed"] + i)
                                     for i in range(self.count)]

    def all_worlds(self) -> Iterator[GridMap]:
        """The stored maps, then the generated ones, each generated when it is reached."""
        return itertools.chain(self.worlds, (generate_map(*hws, world=self.world)
                                             for hws in self._generated()))

    def all_names(self) -> list[str]:
        """What each of :meth:`all_worlds` is called in the results."""
        return [*self.names, *(f"generated:{h}x{w}:seed={seed}"
                               for h, w, seed in self._generated())]


def run_evaluation(db: Database, evaluation_id: str, guard: StepGuard | None = None,
                   cancel: threading.Event | None = None) -> EvaluationStatus | None:
    """Compute a pending evaluation and store it ``done`` (results, mean) or ``failed`` (a
    short error); a row that is not pending (or not there) is left alone, and a run whose
    row stops being pending (cancelled) stops at the next map. With ``guard`` each map runs
    under the step budget and a ``cancel`` (a ``threading.Event``) set meanwhile stops it
    within a tick, leaving the row as it is: ``cancelled``, or ``pending`` for the next
    executor when this one is stopping. Returns the stored status."""
    try:
        plan = _plan(db, evaluation_id)
        if plan is None:
            return _status(db, evaluation_id)

        def measure() -> list[dict[str, Any]]:
            memory = memory_for(plan.method, plan.dfa, plan.world.n_symbols)
            figures = success_on(plan.all_worlds(), memory, plan.state.net_state, plan.gamma,
                                 task_judge(plan.judge_dfa), plan.rollouts, plan.seed)
            names, results = plan.all_names(), []
            for name, beta in zip(names, figures, strict=True):
                results.append({"map": name, "success_ratio": beta})
                if guard is not None:
                    guard.rearm()  # the budget is per map
                if len(results) < len(names) and _status(db, evaluation_id) != "pending":
                    raise StepCancelled(evaluation_id)  # cancelled: the next map isn't wanted
            return results

        results = (guard.call(measure, f"evaluation {evaluation_id}", cancel)
                   if guard is not None else measure())
    except StepCancelled:
        now = _status(db, evaluation_id)
        log.info("evaluation %s interrupted; it stays %s", evaluation_id, now)
        return now
    except (DomainError, BudgetExceeded, GenerationError) as exc:
        return _finish(db, evaluation_id, "failed", error=_message(exc))
    except Exception as exc:
        log.exception("evaluation %s failed", evaluation_id)
        return _finish(db, evaluation_id, "failed",
                       error=f"the evaluation failed ({type(exc).__name__}); "
                             "the server's log has the details")
    mean = float(np.mean([r["success_ratio"] for r in results]))
    return _finish(db, evaluation_id, "done", judged_by=plan.judged_by, results=results,
                   mean=mean)


def _plan(db: Database, evaluation_id: str) -> _Plan | None:
    """What the pending evaluation needs (None if it is not pending); raises a domain error
    if it can no longer run (its job's model, DFA or a map went away)."""
    with db.session() as s:
        row = s.get(EvaluationRow, evaluation_id)
        if row is None or row.status != "pending":
            return None
        req = row.request
        job = get_job(s, row.job_id)
        model, dfa = final_model(s, job)
        judge_dfa, judged_by = _judge_dfa(s, job, dfa)
        params = params_from_job(job)
        maps = [str(m) for m in req.get("maps") or []]
        return _Plan(names=maps, worlds=[world_of(get_map(s, m)) for m in maps],
                     world=World.from_json(get_map(s, job.map_id).world),
                     generate=req.get("generate"), count=int(req.get("count") or 0),
                     rollouts=int(req["rollouts"]), method=job.method, dfa=dfa,
                     judge_dfa=judge_dfa, judged_by=judged_by,
                     state=TrainingState.from_bytes(model.state),
                     gamma=params.training.gamma, seed=params.seed)


def _judge_dfa(s: Session, job: Job, dfa: DFA | None) -> tuple[DFA, str]:
    """The DFA that judges success, and what it is: the job's own learned one, else (a
    memoryless job's) its source job's newest. Conflict if there is none."""
    if dfa is not None:
        return dfa, "the job's learned DFA"
    if job.demonstrations_from and job.method != "atig-dirl":  # its model needs its own DFA
        src = s.scalar(select(HypothesisRow).where(HypothesisRow.job_id == job.demonstrations_from)
                       .order_by(HypothesisRow.iteration.desc()))
        if src is not None:
            return DFA.from_json(src.dfa), "the source job's learned DFA"
    raise Conflict("no learned DFA to judge success by")


def _status(db: Database, evaluation_id: str) -> EvaluationStatus | None:
    with db.session() as s:
        return s.scalar(select(EvaluationRow.status)  # type: ignore[return-value]
                        .where(EvaluationRow.id == evaluation_id))


def _message(exc: Exception) -> str:
    text = exc.message if isinstance(exc, DomainError) else str(exc)
    return text if len(text) <= MAX_ERROR else text[: MAX_ERROR - 3] + "..."


def _finish(db: Database, evaluation_id: str, status: EvaluationStatus,
            **values: Any) -> EvaluationStatus | None:
    """Store the outcome, only while the row is still pending (one conditional UPDATE: two
    executors that both ran it store one outcome); returns the row's status after."""
    with db.session() as s:
        s.execute(update(EvaluationRow).where(EvaluationRow.id == evaluation_id,
                                              EvaluationRow.status == "pending")
                  .values(status=status, finished_at=utcnow(), **values))
    now = _status(db, evaluation_id)
    if status == "failed":
        log.warning("evaluation %s failed: %s", evaluation_id, values.get("error"))
    return now  # type: ignore[return-value]
