"""Every mistake a person makes, and several people on one job: a demonstrated word is
evidence, confirmed before anything rests on it and voted out when it was a slip (its
demonstrations leave the training data); each person's votes weigh by their own error rate;
``min_demonstrators`` K wants votes from K people, and the lease and the answer hold to it."""

from __future__ import annotations

import time

import pytest
from service_helpers import BOTH_BACKENDS, job_steps, start_job, stored_job, wait_finished  # noqa: F401  (job_steps: the steps fixture)

from client.api import AtigClient
from client.oracle import ScriptedOracle
from server.errors import Conflict, Forbidden
from server.jobs import queries, service, withdrawals
from server.jobs.service import Caller
from server.jobs.steps import Outcome
from server.learning.atig import AtigSession, run_atig
from server.learning.demonstrator import ScriptedDemonstrator
from server.learning.dfa import load_task
from server.learning.knowledge import Answer
from server.learning.mapgen import generate_map
from server.learning.panel import Panel
from server.learning.params import AtigParams
from server.learning.protocol import AskAgain, AskDemonstration, Withdrawal
from server.learning.training import TrainingParams
from server.learning.votes import Ballot
from server.learning.world import replay
from server.settings import Settings
from testkit.paper import ACTIONS

QUICK = AtigParams(training=TrainingParams(max_steps=60, min_steps=40), seed=0)


@pytest.fixture(scope="module")
def world():
    return generate_map(16, 16, seed=0)


# -- a demonstration is evidence ---------------------------------------------------------------
def test_a_slipped_demonstration_is_asked_about_voted_out_and_leaves_the_training_data(world):
    task = load_task("task1")
    slipper = ScriptedDemonstrator(world, task, seed=1, slipped_requests=1)
    s = AtigSession(world, QUICK)
    assert isinstance(s.next(), AskDemonstration)
    [demo] = slipper.demonstrate(1)
    slipped = replay(world, demo.start, list(demo.actions)).word
    assert not task.completes(slipped)
    s.receive_free_demonstrations([demo])
    assert s.training_demonstrations() == []  # nothing rests on it yet
    confirm = s.next()
    assert isinstance(confirm, AskAgain) and confirm.words == (slipped,)
    while isinstance(step := s.next(), AskAgain):  # the truth, as often as the ballot asks
        for w in step.words:
            s.receive_answer(slipper.answer(w, 0)[0])
    assert s.knowledge.lookup(slipped) is False
    assert s.training_demonstrations() == []
    assert s.beliefs.unconfirmed() == []
    # every demonstrated word so far was voted out: another demonstration is asked for
    assert isinstance(step, AskDemonstration) and step.index == 1


@pytest.mark.slow
@pytest.mark.parametrize("task_name", ["task1", "task3"])
def test_a_slipped_first_demonstration_still_ends_with_the_task(world, task_name):
    task = load_task(task_name)
    result = run_atig(world, ScriptedDemonstrator(world, task, seed=1, slipped_requests=1), QUICK)
    assert result.dfa is not None and result.dfa.equivalent(task), result.reason
    assert result.succeeded
    assert "rest on" in result.confirmed_by and "shown 1" in result.confirmed_by
    # the slip's demonstration is not training data: every one left completes the task
    assert all(task.completes(replay(world, d.start, list(d.actions)).word)
               for d in result.demonstrations)


def test_a_word_the_other_evidence_implies_is_not_asked(world):
    s = AtigSession(world, QUICK)
    s.receive_answer(Answer((0,), True))
    s.receive_answer(Answer((0,), True))  # (0,) completes the task, so (0, 1) does too
    s.beliefs.show([(0, 1)])
    assert s.beliefs.implied((0, 1)) and s.beliefs.ask_again() is None


def test_seen_again_in_a_later_answer_confirms_and_two_in_one_answer_do_not(world):
    s = AtigSession(world, QUICK)
    demos = ScriptedDemonstrator(world, load_task("task1"), seed=1).demonstrate(2)
    words = {replay(world, d.start, list(d.actions)).word for d in demos}
    s.receive_free_demonstrations(demos)  # one answer: one vote per word
    assert set(s.beliefs.unconfirmed()) == words
    s.receive_free_demonstrations(demos)  # shown again, in a separate answer
    assert s.beliefs.unconfirmed() == [] and all(s.knowledge.lookup(w) for w in words)


# -- several people ------------------------------------------------------------------------------
def test_each_person_has_an_error_rate_and_a_careful_vote_weighs_more():
    b = Ballot()
    for k in range(30):  # both vote on every word; the careless one is wrong on a third
        b.add(Answer((k,), False), "careful")
        b.add(Answer((k,), k % 3 == 0), "careless")
        b.add(Answer((k,), False), "careful")
    rates = b.error_rates()
    assert rates["careful"] < 0.05 < 0.2 < rates["careless"]
    o = b.odds()
    assert o.weight("careful") > 1 > o.weight("careless")
    b.add(Answer((99,), True), "careless")
    b.add(Answer((99,), False), "careful")
    b.add(Answer((99,), True), "careless")
    # two careless yes against one careful no: the careful no leads
    assert b.lead((99,)) < 0


def test_one_voter_is_exactly_the_pooled_rule():
    pooled, named = Ballot(), Ballot()
    for k in range(40):
        for v in (False, True, False, False) if k % 5 == 0 else (False,):
            pooled.add(Answer((k,), v))
            named.add(Answer((k,), v), "ada")
    assert pooled.unsettled() == named.unsettled()
    assert pooled.error_rate == named.error_rates()["ada"]
    assert pooled.beliefs() == named.beliefs()


def test_k_demonstrators_each_word_needs_votes_from_k_people():
    b = Ballot(min_voters=2)
    b.add(Answer((1,), False), "ada")
    assert not b.settled((1,)) and b.short_of_voters((1,)) == {"ada"}
    b.add(Answer((1,), False), "ada")
    assert not b.settled((1,)), "the same person twice is one person"
    b.add(Answer((1,), False), "bo")
    assert b.settled((1,)) and b.short_of_voters((1,)) == set()


def test_a_panel_below_k_is_refused_and_a_panel_of_k_asks_each_word_of_two(world):
    task = load_task("task1")
    one = Panel({"ada": ScriptedDemonstrator(world, task, seed=1)})
    with pytest.raises(ValueError, match="min_demonstrators"):
        run_atig(world, one, AtigParams(min_demonstrators=2))
    s = AtigSession(world, AtigParams(min_demonstrators=2))
    s.receive_free_demonstrations(ScriptedDemonstrator(world, task, seed=1).demonstrate(1), "ada")
    step = s.next()
    assert isinstance(step, AskAgain) and step.not_for == (("ada",),)
    assert "2 different people" in step.reasons[0]


# -- the service ----------------------------------------------------------------------------------
def _open(db, job_id):
    return [(q.kind, q.word, q.not_for) for q, _ in service.queries_of(db, job_id, status="open")]


def _demonstrate(db, job_id, world, who: Caller, slipped: int = 0):
    q = queries.lease_once(db, job_id, f"{who.name}/tab", 60.0, gated=True, voter=who.name).query
    assert q is not None and q.kind == "demonstrate"
    demos = ScriptedDemonstrator(world, load_task("task1"), slipped_requests=slipped
                                 ).demonstrate(1, key=q.seq)
    body = queries.GivenAnswer(accepted=True, demonstrations=[
        queries.GivenDemonstration(list(d.start), [ACTIONS[a] for a in d.actions]) for d in demos])
    return queries.answer(db, q.id, body, who, "tab", Settings())


@BOTH_BACKENDS
def test_a_restart_in_the_middle_of_a_confirmation_asks_nothing_twice(db, steps):
    job_id, _, world = stored_job(db)
    creator = Caller(admin=False, job_id=job_id)
    assert steps().advance(job_id) is Outcome.WAITING
    _demonstrate(db, job_id, world, creator, slipped=1)
    assert steps().advance(job_id) is Outcome.WAITING
    [(kind, word, _)] = asked = _open(db, job_id)
    assert kind == "confirm"
    assert steps().advance(job_id) is Outcome.WAITING  # a process that never saw the job
    assert _open(db, job_id) == asked
    q = queries.lease_once(db, job_id, "x/tab", 60.0, gated=True, voter=creator.name).query
    queries.answer(db, q.id, queries.GivenAnswer(accepted=False), creator, "tab", Settings())
    assert steps().advance(job_id) is Outcome.WAITING
    # shown yes, answered no: the word's third vote is asked (a new question, not the old)
    assert _open(db, job_id) == [("confirm", word, None)]
    keys = [q.key for q, _ in service.queries_of(db, job_id)]
    assert len(keys) == len(set(keys)) and keys[-1].startswith("c:3:")
    assert steps().advance(job_id) is Outcome.WAITING  # restored again: the same, once
    assert [q.key for q, _ in service.queries_of(db, job_id)] == keys


@BOTH_BACKENDS
def test_with_k_2_a_word_asked_again_is_not_for_who_answered_it(db, steps):
    _, map_id, world = stored_job(db)
    view, _ = service.create_job(db, map_id, "atig-dirl", {"seed": 0, "min_demonstrators": 2},
                                 None, lambda j: ("t2", "h2"))
    job_id = view.job.id
    ada = Caller(admin=False, job_id=job_id, demonstrator="ada")
    bo = Caller(admin=False, job_id=job_id, demonstrator="bo")
    assert steps().advance(job_id) is Outcome.WAITING
    _demonstrate(db, job_id, world, ada)
    assert steps().advance(job_id) is Outcome.WAITING
    [(kind, _, not_for)] = _open(db, job_id)
    assert kind == "confirm" and ada.name in not_for
    # ada is not offered it, and can't answer it; bo can
    assert queries.lease_once(db, job_id, "a/tab", 60.0, gated=True, voter=ada.name).query is None
    q = queries.lease_once(db, job_id, "b/tab", 60.0, gated=True, voter=bo.name).query
    assert q is not None and q.kind == "confirm"
    with pytest.raises(Conflict, match="another person"):
        queries.answer(db, q.id, queries.GivenAnswer(accepted=True), ada, "tab", Settings())
    queries.answer(db, q.id, queries.GivenAnswer(accepted=True), bo, "tab", Settings())
    assert steps().advance(job_id) is Outcome.WAITING
    from server.jobs import demonstrators
    people = {d.name: d for d in demonstrators.listed(db, job_id)}
    assert people["ada"].demonstrations == 1 and people["bo"].answers == 1


@pytest.mark.slow
def test_over_http_a_slipped_first_demonstration_ends_with_the_task(live_server, admin_token):
    admin, job = start_job(live_server.url, admin_token, params={"demonstrations_per_word": 0})
    oracle = ScriptedOracle(AtigClient(live_server.url, job["demonstrator_token"]), job["id"],
                            load_task("task1"), seed=1, slipped_requests=1)
    oracle.run(poll=1.0)
    final = wait_finished(admin, job["id"])
    assert final["status"] == "succeeded", final["error"]
    from server.learning.dfa import DFA
    learned = DFA.from_json(admin.hypotheses(job["id"])[-1]["dfa"])
    assert learned.equivalent(load_task("task1"))
    # the slip was put to the demonstrator, and its word voted out
    confirms = [q for q in admin.queries(job["id"]) if q["kind"] == "confirm"]
    assert confirms and not load_task("task1").completes(tuple(confirms[0]["word"]))
    people = admin.http.get(f"/api/jobs/{job['id']}/demonstrators").json()
    assert [p["name"] for p in people] == ["job creator"]
    assert people[0]["against_belief"] >= 1  # the slipped demonstration


def test_over_http_with_k_2_the_word_waits_for_another_person_and_says_so(live_server,
                                                                         admin_token):
    admin, job = start_job(live_server.url, admin_token, params={"min_demonstrators": 2})
    links = [admin.http.post(f"/api/jobs/{job['id']}/demonstrators", json={"name": n}).json()
             for n in ("Ada", "Bo")]
    ada, bo = (AtigClient(live_server.url, link["token"]) for link in links)
    oracle = ScriptedOracle(ada, job["id"], load_task("task1"), seed=1)
    assert oracle.answer_one(wait=30)  # Ada's demonstration
    deadline = time.monotonic() + 30
    while not (asked := [q for q in ada.queries(job["id"]) if q["status"] == "open"]):
        assert time.monotonic() < deadline
        time.sleep(0.2)
    [confirm] = asked
    assert confirm["kind"] == "confirm" and confirm["needs_someone_else"]
    assert ada.lease(job["id"], wait=0) is None  # not offered to Ada
    assert not [q for q in bo.queries(job["id"]) if q["needs_someone_else"]]
    got = bo.lease(job["id"], wait=5)
    assert got is not None and got.id == confirm["id"] and "2 different people" in got.reason
    people = {p["name"]: p for p in admin.http.get(f"/api/jobs/{job['id']}/demonstrators").json()}
    assert people["Ada"]["demonstrations"] == 1 and people["Bo"]["answers"] == 0


# -- taking an answer back -------------------------------------------------------------------------
def test_a_withdrawn_answer_leaves_the_ballot_and_what_it_asked_comes_again(world):
    s = AtigSession(world, QUICK)
    s.receive_free_demonstrations(
        ScriptedDemonstrator(world, load_task("task1"), seed=1).demonstrate(1), ref=1)
    [w] = s.beliefs.free_words
    s.receive_answer(Answer(w, False), ref=2)  # a wrong click
    assert s.beliefs.ballot.careful
    s.receive(Withdrawal(2))
    # not counted as an error; the word is asked again, as a vote it never had a number of
    assert not s.beliefs.ballot.careful and len(s.beliefs.ballot.votes[w]) == 1
    step = s.next()
    assert isinstance(step, AskAgain) and step.words == (w,) and step.votes == (3,)
    s.receive(Withdrawal(1))  # the demonstration too: no word, no training data
    assert w not in s.beliefs.ballot.votes and s.training_demonstrations() == []
    assert isinstance(s.next(), AskDemonstration)


@BOTH_BACKENDS
def test_only_who_answered_takes_it_back_and_the_job_goes_on_without_it(db, steps):
    job_id, _, world = stored_job(db)
    creator = Caller(admin=False, job_id=job_id)
    other = Caller(admin=False, job_id=job_id, demonstrator="bo")
    assert steps().advance(job_id) is Outcome.WAITING
    _demonstrate(db, job_id, world, creator)
    assert steps().advance(job_id) is Outcome.WAITING
    q = queries.lease_once(db, job_id, "x/tab", 60.0, gated=True, voter=creator.name).query
    assert q is not None and q.kind == "confirm"
    queries.answer(db, q.id, queries.GivenAnswer(accepted=False), creator, "tab", Settings())
    assert steps().advance(job_id) is Outcome.WAITING  # a disagreement: asked once more
    with pytest.raises(Forbidden):
        withdrawals.withdraw(db, q.id, other)
    assert withdrawals.withdraw(db, q.id, creator).new
    assert not withdrawals.withdraw(db, q.id, creator).new  # the same again: nothing changes
    assert steps().advance(job_id) is Outcome.WAITING
    rows = {r.id: r for r, _ in service.queries_of(db, job_id)}
    assert rows[q.id].status == "withdrawn" and "~withdrawn:" in rows[q.id].key
    # the session went on without the no: the shown yes alone, asked once more
    [(kind, word, _)] = _open(db, job_id)
    assert kind == "confirm" and word == q.word
    again = steps()  # a process that never saw the job restores the same
    assert again.advance(job_id) is Outcome.WAITING and _open(db, job_id) == [(kind, word, None)]
    service.cancel(db, job_id)
    nxt = [r for r, _ in service.queries_of(db, job_id) if r.status != "withdrawn"][-1]
    with pytest.raises(Conflict):
        withdrawals.withdraw(db, nxt.id, creator)


def test_over_http_a_withdraw_is_the_answerers_own(live_server, admin_token):
    admin, job = start_job(live_server.url, admin_token)
    demo = AtigClient(live_server.url, job["demonstrator_token"])
    oracle = ScriptedOracle(demo, job["id"], load_task("task1"), seed=1)
    assert oracle.answer_one(wait=30)
    [q] = [q for q in admin.queries(job["id"]) if q["kind"] == "demonstrate"]
    r = admin.http.post(f"/api/queries/{q['id']}/withdraw")
    assert r.status_code == 403, r.text  # the admin did not answer it
    r = demo.http.post(f"/api/queries/{q['id']}/withdraw")
    assert r.status_code == 200 and r.json() == {"query_id": q["id"], "status": "withdrawn"}
    # the demonstration is asked for again
    deadline = time.monotonic() + 30
    while not [x for x in demo.queries(job["id"]) if x["status"] == "open"
               and x["kind"] == "demonstrate"]:
        assert time.monotonic() < deadline
        time.sleep(0.2)


def test_a_policy_trained_on_a_demonstration_taken_back_is_trained_again_without_it(world):
    from server.learning.protocol import AskMembership, Train
    from server.learning.training import Trainer

    task = load_task("task1")
    truth = ScriptedDemonstrator(world, task, seed=1)
    params = AtigParams(training=TrainingParams(max_steps=2, min_steps=1, eval_every=1),
                        seed=0)
    s = AtigSession(world, params)
    s.receive_free_demonstrations(truth.demonstrate(1), ref=1)
    ref = 100
    while not isinstance(step := s.next(), Train):
        assert isinstance(step, AskMembership | AskAgain), step
        for w in step.words:
            if s.knowledge.lookup(w) is None or isinstance(step, AskAgain):
                ref += 1
                s.receive_answer(truth.answer(w, 0)[0], (), "", ref)
    trained_on = s.training_demonstrations()
    assert len(trained_on) == 1
    state = Trainer(world, step.memory, trained_on, params.training, s.judge(step.hypothesis)).run()
    s.receive_training(step.iteration, state)
    s.receive(Withdrawal(1))  # the demonstration it trained on, taken back
    while isinstance(again := s.next(), AskAgain):  # its word, confirmed again by answers
        for w in again.words:
            ref += 1
            s.receive_answer(truth.answer(w, 0)[0], (), "", ref)
    # nothing left to learn from: a demonstration is asked for, then the new iteration trains
    assert isinstance(again, AskDemonstration) and s.training_demonstrations() == []
    s.receive_free_demonstrations(truth.demonstrate(1), ref=ref + 1)
    while isinstance(again := s.next(), AskAgain):
        for w in again.words:
            ref += 2
            s.receive_answer(truth.answer(w, 0)[0], (), "", ref)
    assert isinstance(again, Train) and again.iteration == step.iteration + 1
    assert len(s.training_demonstrations()) == 1
