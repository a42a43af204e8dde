"""One job step after an answer, through the service functions on a real database and without
a server: the step takes the stored answer, stores the next question, and only then does the
lease hand that question out; a step with nothing new changes nothing; a process that never
saw the job takes the same step from what is stored."""

from __future__ import annotations

from service_helpers import BOTH_BACKENDS, job_steps, stored_job  # noqa: F401  (job_steps: the steps fixture)

from server.db.session import Database
from server.jobs import queries, service
from server.jobs.service import Caller
from server.jobs.steps import Outcome
from server.learning.demonstrator import ScriptedDemonstrator
from server.learning.dfa import load_task
from server.learning.world import GridMap
from server.settings import Settings
from testkit.paper import ACTIONS


def open_queries(db: Database, job_id: str) -> list[tuple[str, list[int] | None]]:
    return [(q.kind, q.word) for q, _ in service.queries_of(db, job_id, status="open")]


def gated_lease(db: Database, job_id: str) -> queries.LeasedQuery | None:
    """The lease as the in-process executor's demonstrators get it: none while an answer
    waits for the step that acts on it."""
    return queries.lease_once(db, job_id, "job/tab", 60.0, gated=True).query


def shown_word(db: Database, job_id: str) -> list[int]:
    """The word of the job's one demonstration."""
    [demo] = service.demonstrations_of(db, job_id)
    return list(demo.word)


def demonstrate(db: Database, job_id: str, world: GridMap) -> queries.AnswerTaken:
    """Answer the job's free demonstration query with a demonstration of task1."""
    q = gated_lease(db, job_id)
    assert q is not None and q.kind == "demonstrate"
    demos = ScriptedDemonstrator(world, load_task("task1")).demonstrate(1, key=q.seq,
                                                                         start=q.start)
    body = queries.GivenAnswer(accepted=True, demonstrations=[
        queries.GivenDemonstration(list(d.start), [ACTIONS[a] for a in d.actions]) for d in demos])
    return queries.answer(db, q.id, body, Caller(admin=False, job_id=job_id), "tab",
                          Settings())


@BOTH_BACKENDS
def test_a_step_after_an_answer_takes_it_and_asks_the_next_question(db, steps):
    job_id, _, world = stored_job(db)
    runner = steps()
    assert runner.advance(job_id) is Outcome.WAITING
    assert open_queries(db, job_id) == [("demonstrate", None)]
    taken = demonstrate(db, job_id, world)
    assert gated_lease(db, job_id) is None  # the answer is not acted on yet

    assert runner.advance(job_id) is Outcome.WAITING
    view = service.read_job(db, job_id)
    assert (view.job.status, view.job.answers_seen) == ("waiting", taken.answer_id)
    # the demonstration is evidence, not truth: its word is confirmed first
    confirming = [("confirm", shown_word(db, job_id))]
    assert open_queries(db, job_id) == confirming
    assert (view.questions_asked, view.questions_answered) == (2, 1)
    assert len(service.demonstrations_of(db, job_id)) == 1
    leased = gated_lease(db, job_id)
    assert leased is not None and [(leased.kind, leased.word)] == confirming

    assert runner.advance(job_id) is Outcome.WAITING  # nothing new: nothing changes
    assert open_queries(db, job_id) == confirming
    assert service.read_job(db, job_id).questions_asked == 2


@BOTH_BACKENDS
def test_a_process_that_never_saw_the_job_takes_the_same_step(db, steps):
    job_id, _, world = stored_job(db)
    assert steps().advance(job_id) is Outcome.WAITING
    taken = demonstrate(db, job_id, world)
    assert steps().advance(job_id) is Outcome.WAITING  # restored from the database
    assert service.read_job(db, job_id).job.answers_seen == taken.answer_id
    assert open_queries(db, job_id) == [("confirm", shown_word(db, job_id))]


def recorded(world: GridMap, n: int, key: int) -> list[queries.GivenDemonstration]:
    demos = ScriptedDemonstrator(world, load_task("task1")).demonstrate(n, key=key)
    return [queries.GivenDemonstration(list(d.start), [ACTIONS[a] for a in d.actions])
            for d in demos]


@BOTH_BACKENDS
def test_recorded_demonstrations_stand_for_the_first_request_and_survive_a_restore(db, steps):
    from server.db.models import Job

    def ledger() -> dict:
        with db.session() as s:
            return s.get(Job, job_id).ledger

    _, map_id, world = stored_job(db)
    view, _ = service.create_job(db, map_id, "atig-dirl", {"seed": 0}, None,
                                 lambda j: ("t2", "h2"), demonstrations=recorded(world, 2, 1))
    job_id = view.job.id
    assert view.effort.demonstrations == 2
    runner = steps()
    assert runner.advance(job_id) is Outcome.WAITING
    # task inference starts from them: no free demonstration asked for, their words
    # confirmed first
    shown = {tuple(d.word) for d in service.demonstrations_of(db, job_id)}
    asked = open_queries(db, job_id)
    assert {k for k, _ in asked} == {"confirm"} and {tuple(w) for _, w in asked} == shown
    before = ledger()
    # more come later, by the job's token, while it waits; its next step takes them
    upload_id = service.upload(db, job_id, recorded(world, 1, 2),
                               Caller(admin=False, job_id=job_id), Settings())
    assert runner.advance(job_id) is Outcome.WAITING
    taken = ledger()
    assert taken["inputs"] == before["inputs"] + 1
    # a process that never saw the job restores the same session from what is stored
    assert steps().advance(job_id) is Outcome.WAITING
    assert ledger() == taken
    assert {d.upload_id for d in service.demonstrations_of(db, job_id)} == {1, upload_id}
    service.cancel(db, job_id)
