"""A person, not a script: votes, slips, honest outcomes, effort, defaults that reach every part."""

from __future__ import annotations

from dataclasses import fields, replace

import pytest
from service_helpers import wait_finished

from client.api import AtigClient
from client.oracle import ScriptedOracle
from server.api.schemas import JobParams
from server.learning.atig import AtigSession, run_atig
from server.learning.demonstrator import ScriptedDemonstrator
from server.learning.dfa import load_task
from server.learning.knowledge import Answer
from server.learning.mapgen import generate_map
from server.learning.params import AtigParams
from server.learning.protocol import AskAgain, FreeDemonstrations, Vote
from server.learning.training import TrainingParams
from server.learning.votes import MAX_VOTES, Ballot

QUICK = AtigParams(training=TrainingParams(max_steps=60, min_steps=40), seed=0)


@pytest.fixture(scope="module")
def world():
    return generate_map(16, 16, seed=0)


# -- the ballot --------------------------------------------------------------------------------
def test_a_no_stands_alone_and_a_yes_is_asked_once_more():
    b = Ballot()
    b.add(Answer((0, 1), False))
    b.add(Answer((0, 2), True))
    assert b.settled((0, 1)) and b.belief((0, 1)) == Answer((0, 1), False)
    assert not b.settled((0, 2)) and b.belief((0, 2)) is None
    assert b.unsettled() == [(0, 2)]
    b.add(Answer((0, 2), True))
    assert b.settled((0, 2)) and b.belief((0, 2)).accepted
    assert b.disagreements == 0 and not b.careful


def test_a_word_a_hypothesis_predicts_is_yes_turns_the_vote_rule_around():
    b = Ballot()
    for k in range(10):  # as in a task: most words asked are a no
        b.add(Answer((3,) * (k + 1), False))
    b.expect_yes([(0, 1), (0, 2)])
    b.add(Answer((0, 1), True))  # it confirms the hypothesis: believed at once
    b.add(Answer((0, 2), False))  # it overturns the hypothesis: asked once more
    assert b.settled((0, 1)) and b.belief((0, 1)).accepted
    assert b.unsettled() == [(0, 2)]
    b.add(Answer((0, 2), False))
    assert b.settled((0, 2)) and not b.belief((0, 2)).accepted


def test_before_a_first_slip_the_audit_is_a_spot_check_when_another_way_is_asked(world):
    from server.learning.final_checks import SPOT_CHECKS
    from testkit.taskgen import sequences_task, words_up_to

    task = sequences_task([(0, 1)])  # exactly 0 then 1: every word with one more is a no
    nos = [w for w in words_up_to(3) if not task.completes(w)]
    for query in (True, False):
        s = AtigSession(world, AtigParams(alternative_query=query))
        s.receive_free_demonstrations(ScriptedDemonstrator(world, task, seed=1).demonstrate(1))
        s.receive_answer(Answer(s.beliefs.free_words[0], True))  # the demonstration confirmed
        for w in nos:
            s.receive_answer(Answer(w, False))
        s.final.audit(task)
        audited = s.beliefs.ballot.audited
        assert audited and (len(audited) <= SPOT_CHECKS) == query, (query, len(audited))


def test_disagreeing_votes_are_asked_until_one_side_leads():
    b = Ballot()
    b.add(Answer((3,), True))
    b.add(Answer((3,), False))  # the slip shows: the demonstrator is now known to err
    assert b.careful and not b.settled((3,))
    b.add(Answer((3,), False))
    assert not b.settled((3,)), "a lead of one is not enough after a disagreement"
    b.add(Answer((3,), False))
    assert b.settled((3,)) and b.belief((3,)) == Answer((3,), False)


def test_no_word_is_asked_more_than_max_votes():
    b = Ballot()
    for i in range(MAX_VOTES):
        b.add(Answer((1,), i % 2 == 0))
    assert b.settled((1,)) and b.belief((1,)) is not None


def test_a_yes_needs_more_votes_from_a_sloppy_demonstrator_in_a_task_where_yes_is_rare():
    careful, sloppy = Ballot(), Ballot()
    for k in range(40):
        careful.add(Answer((k,), False))
        sloppy.add(Answer((k,), False))
    for k in range(40, 50):  # a slip caught, then another slip among the checks
        for v in (False, True, False, False):
            sloppy.add(Answer((k,), v))
    assert careful.error_rate < 0.06 < 0.15 < sloppy.error_rate
    careful.add(Answer((99,), True))
    sloppy.add(Answer((99,), True))
    assert careful.wanted((99,)) == 2
    assert sloppy.wanted((99,)) > 3


# -- the session with slips --------------------------------------------------------------------
class SlipsOn:
    """Truthful, except that the first answer to the n-th distinct word asked, for each n
    given, is flipped."""

    def __init__(self, world, task, nth) -> None:
        self.truth = ScriptedDemonstrator(world, task, seed=1)
        self.nth = set(nth)
        self.asked: dict[tuple, int] = {}
        self.slipped: list[tuple[tuple, bool]] = []

    def answer(self, word, n=None):
        w = tuple(word)
        self.asked[w] = self.asked.get(w, 0) + 1
        ans, demos = self.truth.answer(w, n)
        if self.asked[w] == 1 and len(self.asked) in self.nth:
            self.slipped.append((w, not ans.accepted))
            return Answer(w, not ans.accepted), []
        return ans, demos

    def demonstrate(self, n=None, start=None):
        return self.truth.demonstrate(n, start=start)

    def alternative(self, hypothesis):
        return self.truth.alternative(hypothesis)


@pytest.mark.slow
@pytest.mark.parametrize("task_name", ["task1", "task3"])
def test_slipped_answers_are_caught_and_the_task_is_still_learned(world, task_name):
    task = load_task(task_name)
    clean = run_atig(world, ScriptedDemonstrator(world, task, seed=1), QUICK)
    person = SlipsOn(world, task, [2, 9, 17])
    result = run_atig(world, person, QUICK)
    assert len(person.slipped) == 3
    assert result.dfa is not None and result.dfa.equivalent(task)
    assert result.succeeded
    for w, said_yes in person.slipped:
        if said_yes:
            assert person.asked[w] >= 2, f"the slipped yes to {w} was never checked"
    assert result.effort.answers > clean.effort.answers


@pytest.mark.slow
def test_a_noisy_demonstrator_never_makes_the_session_loop(world):
    task = load_task("task3")
    demonstrator = ScriptedDemonstrator(world, task, seed=4, noise=0.2)
    result = run_atig(world, demonstrator, QUICK)
    assert result.effort.answers < 2000
    assert demonstrator.slips > 0
    if result.succeeded:  # never a success its own measurements contradict
        assert result.success_ratio > QUICK.kappa


def test_the_noisy_demonstrator_is_seeded():
    world = generate_map(12, 12, seed=3)
    task = load_task("task2")
    runs = []
    for _ in range(2):
        d = ScriptedDemonstrator(world, task, seed=9, noise=0.3)
        runs.append([d.answer((0, 1, 2, 3)[:k])[0].accepted for k in range(5) for _ in range(4)])
    assert runs[0] == runs[1]
    with pytest.raises(ValueError):
        ScriptedDemonstrator(world, task, noise=0.5)


def test_votes_and_audits_survive_a_restore(world):
    task = load_task("task3")
    d = ScriptedDemonstrator(world, task, seed=2, noise=0.3)
    s = AtigSession(world, QUICK)
    events = []
    free = d.demonstrate(s.next().demonstrations_wanted)
    s.receive_free_demonstrations(free)
    events.append(FreeDemonstrations(tuple(free)))
    for _ in range(12):
        step = s.next()
        words = getattr(step, "words", ())
        if not words:
            break
        for w in words:
            if isinstance(step, AskAgain) or s.knowledge.lookup(w) is None:
                a, demos = d.answer(w, 0)
                s.receive_answer(a, demos)
                events.append(Vote(a, tuple(demos)))
    pending = s.next()
    again = AtigSession.restore(world, QUICK, s.export_ledger(), events, {})
    nxt = again.next()
    assert type(nxt) is type(pending)
    assert getattr(nxt, "words", None) == getattr(pending, "words", None)
    assert again.beliefs.ballot.votes == s.beliefs.ballot.votes
    assert again.beliefs.ballot.checks == s.beliefs.ballot.checks
    # what it believes and why it asks again: settled once from the ledger after the replay
    assert again.knowledge.answers == s.knowledge.answers
    assert again.beliefs.check_reasons == s.beliefs.check_reasons


def test_a_contradiction_and_its_re_asks_survive_a_restore(world):
    """Answers that contradict each other (a word said to complete the task at its first
    subgoal, then that subgoal alone said not to) send their words back; a restore, which
    settles once from the ledger after replaying the answers, believes and asks the same."""
    s = AtigSession(world, QUICK)
    yes = Vote(Answer((0, 1), True, 1), ())  # a yes is believed on its second vote
    events = [yes, yes, Vote(Answer((0,), False), ()), Vote(Answer((2,), False), ())]
    conflicts = [c for e in events for c in s.receive(e)]
    assert conflicts and s.beliefs.ballot.checks and s.beliefs.check_reasons
    again = AtigSession.restore(world, QUICK, s.export_ledger(), events, {})
    assert again.beliefs.ballot.checks == s.beliefs.ballot.checks
    assert again.beliefs.check_reasons == s.beliefs.check_reasons
    assert again.knowledge.answers == s.knowledge.answers
    assert getattr(again.next(), "words", None) == getattr(s.next(), "words", None)


def test_answers_stored_after_the_ledger_are_taken_as_the_live_session_took_them(world):
    """A step that takes new answers restores the session from the ledger of the step before
    and every stored answer: those the ledger reflects are replayed and settled once, the
    rest taken one by one after it, as the live session took them (counted too)."""
    s = AtigSession(world, QUICK)
    yes = Vote(Answer((0, 1), True, 1), ())
    before = [yes, yes, Vote(Answer((2,), False), ())]
    for e in before:
        s.receive(e)
    ledger = s.export_ledger()  # the last stored step
    after = [Vote(Answer((0,), False), ()), Vote(Answer((1,), False), ())]  # a contradiction
    assert [c for e in after for c in s.receive(e)]
    again = AtigSession.restore(world, QUICK, ledger, before + after, {})
    assert again.questions == s.questions == 5
    assert again.beliefs.ballot.checks == s.beliefs.ballot.checks
    assert again.beliefs.check_reasons == s.beliefs.check_reasons
    assert again.knowledge.answers == s.knowledge.answers
    assert getattr(again.next(), "words", None) == getattr(s.next(), "words", None)


# -- the outcome rule --------------------------------------------------------------------------
@pytest.mark.slow
def test_a_job_below_kappa_fails_and_says_why(world):
    task = load_task("task3")
    params = replace(QUICK, kappa=1.0)  # no success ratio is above 1
    result = run_atig(world, ScriptedDemonstrator(world, task, seed=1), params)
    assert not result.succeeded
    assert "not above kappa" in result.reason


# -- defaults and params -----------------------------------------------------------------------
def test_the_api_defaults_are_the_learning_cores():
    api = JobParams()
    session, training = AtigParams(), TrainingParams()
    for f in fields(AtigParams):
        if f.name not in ("method", "training"):
            assert getattr(api, f.name) == getattr(session, f.name), f.name
    for f in fields(TrainingParams):
        assert getattr(api, f.name) == getattr(training, f.name), f.name
    assert api.demonstrations_per_word == 0  # a yes is a click


def test_flat_params_reach_the_session_and_the_trainer():
    p = AtigParams.from_flat("atig-dirl", {"seed": 7, "gamma": 0.9, "explore_rollouts": 5,
                                           "search_questions": 3, "vi_tol": 1e-3, "kappa": 0.5})
    assert p.seed == 7 and p.training.seed == 7
    assert p.training.gamma == 0.9 and p.training.vi_tol == 1e-3
    assert p.explore_rollouts == 5 and p.search_questions == 3 and p.kappa == 0.5


@pytest.mark.slow
def test_over_http_a_noisy_oracle_a_job_with_default_params_and_its_effort(live_server, admin_token):
    admin = AtigClient(live_server.url, admin_token)
    defaults = admin.http.get("/api/params").json()
    assert defaults == JobParams().model_dump()
    m = admin.generate_map(12, 12, 2)
    job = admin.create_job(m["id"], "atig-dirl", {"seed": 3, "max_steps": 60, "min_steps": 40})
    assert job["params"]["gamma"] == TrainingParams().gamma
    assert job["params"]["demonstrations_per_word"] == 0
    oracle = ScriptedOracle(AtigClient(live_server.url, job["demonstrator_token"]), job["id"],
                            load_task("task3"), seed=5, noise=0.1)
    status = oracle.run(poll=1.0)
    final = wait_finished(admin, job["id"])
    assert status == final["status"]
    effort = final["effort"]
    assert effort["answers"] == final["questions_answered"] == oracle.answered
    assert effort["demonstrations"] >= 1 and effort["actions"] >= 1
    assert effort["minutes_estimate"] > 0
    if final["status"] == "succeeded":
        assert final["success_ratio"] > final["params"]["kappa"]
    else:
        assert final["error"]
    kinds = [k for _, k, _ in admin.events(job["id"])]
    assert "effort" in kinds and kinds[-1] == "finished"


# -- demonstrations only where learning needs them -----------------------------------------------
WEAK = AtigParams(training=TrainingParams(max_steps=6, min_steps=6, learning_rate=2e-3), seed=0)


@pytest.mark.slow
def test_a_failing_policy_asks_for_demonstrations_from_where_it_fails_and_retrains(world):
    task = load_task("task3")
    d = ScriptedDemonstrator(world, task, seed=1)
    session = AtigSession(world, WEAK)
    starts = []
    original = d.demonstrate

    def demonstrate(n=None, key=None, start=None):
        starts.append(start)
        return original(n, key, start)

    d.demonstrate = demonstrate
    result = run_atig(world, d, WEAK, session=session)
    assert not result.succeeded  # six tiny steps can't learn it: an honest failure
    assert result.free_demonstrations == WEAK.max_free_demonstrations
    assert starts[0] is None and all(s is not None for s in starts[1:])
    first = result.demonstrations[1]
    assert tuple(first.start) == starts[1], "the demonstration starts where it was asked to"
    used = [it["demonstrations_used"] for it in result.iterations]
    assert used == sorted(used) and used[-1] == WEAK.max_free_demonstrations  # retrained each time
    assert len(session.policies.agreements) == WEAK.max_free_demonstrations - 1


@pytest.mark.slow
def test_no_more_demonstrations_once_the_policy_already_does_what_they_show(world):
    task = load_task("task3")
    params = replace(WEAK, demonstration_agreement=0.0)  # any agreement counts as "nothing new"
    result = run_atig(world, ScriptedDemonstrator(world, task, seed=1), params)
    assert result.free_demonstrations == 2  # the first, one more, then it stops asking
    assert not result.succeeded
