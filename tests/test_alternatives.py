"""Complete task inference: the "another way?" question finds the ways a policy never takes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from service_helpers import wait_finished

from client.api import ApiError, AtigClient
from client.oracle import ScriptedOracle, demo_json
from server.learning.atig import AtigSession, run_atig
from server.learning.conformance import REPEAT_TESTS, accepted_ways, w_method
from server.learning.demonstrator import ScriptedDemonstrator, shortest_missed_way
from server.learning.dfa import DFA, load_task
from server.learning.mapgen import generate_map
from server.learning.params import AtigParams
from server.learning.planner import executable, plan
from server.learning.protocol import AlternativeAnswer, AskAlternative, FreeDemonstrations, Vote
from server.learning.training import TrainingParams
from testkit.taskgen import (
    FAMILIES,
    MAX_STATES,
    any_order_task,
    avoid_until_task,
    counting_task,
    generate_task,
    random_dfa,
    sequences_task,
    union,
    words_up_to,
)

QUICK = AtigParams(training=TrainingParams(max_steps=60, min_steps=40), seed=0)

#: "either 0, 1, 0 or 2, 2"; any other symbol fails (q5)
EITHER = DFA(np.array([[1, 5, 4, 5], [5, 2, 5, 5], [3, 5, 5, 5], [3, 3, 3, 3], [5, 5, 3, 5],
                       [5, 5, 5, 5]]), frozenset({3}))


@pytest.fixture(scope="module")
def world():
    return generate_map(16, 16, seed=0)


def test_the_shortest_missed_way_completes_the_task_and_the_hypothesis_rejects_it(world):
    rng = np.random.default_rng(4)
    found = 0
    for _ in range(40):
        task = random_dfa(int(rng.integers(2, 7)), 4, rng)
        hyp = random_dfa(int(rng.integers(1, 7)), 4, rng)
        w = shortest_missed_way(world, task, hyp)
        if w is None:
            continue
        found += 1
        assert task.completes(w) and not hyp.completes(w)
        assert task.first_acceptance(w) == len(w)  # it stops where the task completes
        assert executable(world, w) and plan(world, w) is not None
    assert found >= 5
    assert shortest_missed_way(world, EITHER, EITHER) is None


@pytest.mark.slow
def test_a_way_the_policy_never_takes_is_found_by_asking(world):
    demonstrator = ScriptedDemonstrator(world, EITHER, seed=1)
    result = run_atig(world, demonstrator, QUICK)
    assert result.dfa is not None and result.dfa.equivalent(EITHER)
    assert "no other way" in result.confirmed_by
    without = run_atig(world, ScriptedDemonstrator(world, EITHER, seed=1),
                       AtigParams(training=QUICK.training, seed=0, alternative_query=False))
    assert "no other way" not in without.confirmed_by
    if not without.dfa.equivalent(EITHER):  # the policy's one way is all rollouts show
        assert any(c.source.startswith("alternative") for c in result.counterexamples)


def _drive_until(world, task, stop):
    """Run a session with a scripted demonstrator until ``stop(step)``; returns the session,
    what it was given (in order), its training states and the step it stopped at."""
    from server.learning.protocol import AskAgain, AskDemonstration, AskMembership, Train
    from server.learning.training import Trainer

    d = ScriptedDemonstrator(world, task, seed=1)
    s = AtigSession(world, QUICK)
    given, trained = [], {}
    for _ in range(400):
        step = s.next()
        if stop(step):
            return s, given, trained, step
        if isinstance(step, AskDemonstration):
            demos = d.demonstrate(step.demonstrations_wanted)
            s.receive_free_demonstrations(demos)
            given.append(FreeDemonstrations(tuple(demos)))
        elif isinstance(step, AskMembership | AskAgain):
            for w in step.words:
                if isinstance(step, AskAgain) or s.knowledge.lookup(w) is None:
                    a, demos = d.answer(w, 0)
                    s.receive_answer(a, demos)
                    given.append(Vote(a, tuple(demos)))
        elif isinstance(step, AskAlternative):
            demos = tuple(d.alternative(step.hypothesis))
            s.receive_alternative(step.index, demos)
            given.append(AlternativeAnswer(step.index, demos))
        elif isinstance(step, Train):
            st = Trainer(world, step.memory, s.training_demonstrations(), QUICK.training,
                         s.judge(step.hypothesis)).run()
            s.receive_training(step.iteration, st)
            trained[step.iteration] = st
        else:
            pytest.fail(f"the session ended before the step looked for: {step}")
    pytest.fail("the session never reached the step looked for")


@pytest.mark.slow
def test_a_restart_while_another_way_is_asked_asks_nothing_twice(world):
    s, given, trained, step = _drive_until(world, load_task("task1"),
                                           lambda st: isinstance(st, AskAlternative))
    again = AtigSession.restore(world, QUICK, s.export_ledger(), given, trained)
    step2 = again.next()
    assert isinstance(step2, AskAlternative) and step2.index == step.index
    assert step2.hypothesis.equivalent(step.hypothesis)
    assert again.questions == s.questions


@pytest.mark.slow
def test_a_restart_mid_conformance_test_asks_nothing_twice(world):
    from server.learning.protocol import AskAgain, AskMembership

    task = union(sequences_task([(0, 1)]), any_order_task([1, 2, 3]))
    s, given, trained, step = _drive_until(
        world, task, lambda st: isinstance(st, AskMembership) and st.purpose == "conformance test")
    assert len(step.words) > 1
    first, *rest = step.words
    a, _ = ScriptedDemonstrator(world, task, seed=1).answer(first, 0)
    s.receive_answer(a)
    given.append(Vote(a))
    again = AtigSession.restore(world, QUICK, s.export_ledger(), given, trained)
    assert again.beliefs.ballot.expected_yes == s.beliefs.ballot.expected_yes
    step2 = again.next()
    assert step2 == s.next() and again.questions == s.questions
    if a.accepted:  # a yes the hypothesis predicted stands alone: the rest come next
        assert isinstance(step2, AskMembership) and step2.purpose == "conformance test"
        assert list(step2.words) == rest
    else:  # a no that overturns the hypothesis is checked once more first
        assert isinstance(step2, AskAgain) and step2.words == (first,)


@pytest.mark.slow
def test_over_http_an_alternative_the_hypothesis_accepts_gets_422(live_server, admin_token):
    admin = AtigClient(live_server.url, admin_token)
    m = admin.generate_map(12, 12, 5)
    job = admin.create_job(m["id"], "atig-dirl", {"max_steps": 60, "min_steps": 40})
    demo_client = AtigClient(live_server.url, job["demonstrator_token"])
    oracle = ScriptedOracle(demo_client, job["id"], load_task("task3"), seed=2)
    refused = []
    for _ in range(600):
        lease = demo_client.lease(job["id"], wait=5.0)
        if lease is None:
            if admin.job(job["id"])["status"] in ("succeeded", "failed", "cancelled"):
                break
            continue
        if lease.kind == "alternative" and not refused:
            hyp = next(DFA.from_json(h["dfa"]) for h in demo_client.hypotheses(job["id"])
                       if h["id"] == lease.hypothesis_id)
            free = demo_client.demonstrations(job["id"])[0]  # the hypothesis accepts its word
            assert hyp.completes(free["word"])
            with pytest.raises(ApiError) as err:
                demo_client.answer(lease.id, True, None,
                                   [{"start": free["start"], "actions": free["actions"]}])
            assert err.value.status == 422 and "already accepted" in str(err.value.detail)
            refused.append(lease.id)
            with pytest.raises(ApiError) as err:  # "none" takes no demonstrations
                demo_client.answer(lease.id, False, None, [demo_json(
                    oracle._world().demonstrate(1, key=99)[0])])
            assert err.value.status == 422
        oracle.answer_lease(lease)
    final = wait_finished(admin, job["id"])
    assert refused, "the job never asked for another way"
    assert final["status"] == "succeeded" and "no other way" in final["confirmed_by"]
    kinds = {q["kind"] for q in admin.http.get(f"/api/jobs/{job['id']}/queries").json()}
    assert "alternative" in kinds


def test_the_conformance_test_asks_about_ways_a_wrongly_merged_state_accepts():
    task = sequences_task([(0, 1)])
    # the hypothesis merged "after 2" with the start: it accepts 2, 0, 1 too
    hyp = DFA(np.array([[1, 3, 0, 3], [3, 2, 3, 3], [2, 2, 2, 2], [3, 3, 3, 3]]), frozenset({2}))
    ways = list(accepted_ways(hyp, [(0, 1), (2,), (3,)], lambda w: True))
    # the first word tests the most surprising claim: "after 2" is the start
    assert ways[0] == (2, 0, 1) and not task.completes((2, 0, 1))
    assert all(hyp.first_acceptance(w) == len(w) for w in ways)
    assert len(ways) == len(set(ways))
    assert (2, 0, 1) not in accepted_ways(hyp, [(0, 1), (2,), (3,)], lambda w: w != (2, 0, 1))


def test_the_accepted_ways_test_first_asks_merges_of_histories_that_entered_other_types():
    # "either 0, 1 or all of 1, 2, 3": entering 0 twice ends the first way, so after 0, 0
    # two more types are needed after 1; a hypothesis that takes "0, 0" for "3" accepts
    # 0, 0, 1, 2, and tells it apart from every known answer
    task = union(sequences_task([(0, 1)]), any_order_task([1, 2, 3]))
    after_00, after_3 = task.run((0, 0)), task.run((3,))
    moves = task.transitions.copy()
    moves[task.run((0,)), 0] = after_3  # 0, 0 now leads where 3 does
    wrong = DFA(moves, task.accepting).minimise()
    assert not wrong.equivalent(task)
    known = [(0, 1), (1, 2, 3), (2, 3, 1), (0, 0, 1)]
    assert all(wrong.completes(w) == task.completes(w) for w in known)
    first = next(accepted_ways(wrong, known, lambda w: True))
    # shortest first would ask 1, 3, 2 and seven more ways that do complete the task
    assert wrong.completes(first) and not task.completes(first), first
    assert after_00 != after_3


def test_the_accepted_ways_test_asks_whether_entering_a_type_again_at_once_is_nothing_new():
    # "either 2,0,1 or 2,0,2,1" over 3 types: a fourth 2 right after "2, 0, 2" fails the task.
    # On a map of single-cell objects that is an everyday way; a hypothesis that took it for
    # nothing new (a loop on 2 there) agrees with every answer, and the two types-entered tiers
    # never ask about it (the same types, the same last one)
    task = sequences_task([(2, 0, 1), (2, 0, 2, 1)], n_symbols=3)
    moves = task.transitions.copy()
    moves[task.run((2, 0, 2)), 2] = task.run((2, 0, 2))
    wrong = DFA(moves, task.accepting).minimise()
    known = [(2, 0, 1), (2, 0, 2, 1), (0,), (1,)]
    assert all(wrong.completes(w) == task.completes(w) for w in known)
    ways = list(accepted_ways(wrong, known, lambda w: True))
    assert (2, 0, 2, 2, 1) in ways and not task.completes((2, 0, 2, 2, 1))
    # a tier that is right on most tasks costs few questions: a handful per hypothesis
    right = list(accepted_ways(task, known, lambda w: True))
    assert sum(any(a == b for a, b in itertools.pairwise(w)) for w in right) <= REPEAT_TESTS


def test_the_accepted_ways_test_follows_each_way_out_of_a_merged_state():
    # "either 0,2,0 or all of 1, 2": a hypothesis that takes "0, 0" for the start is right
    # by the start's shortest way (0, 0, 1, 2 completes the task both ways) and wrong only
    # by its other way (0, 0, 0, 2, 0), so each way out of the state is a test of its own
    task = union(sequences_task([(0, 2, 0)], n_symbols=3), any_order_task([1, 2], n_symbols=3))
    moves = task.transitions.copy()
    moves[task.run((0,)), 0] = task.initial
    wrong = DFA(moves, task.accepting).minimise()
    known = [(0, 2, 0), (1, 2), (2, 1)]
    assert all(wrong.completes(w) == task.completes(w) for w in known)
    assert task.completes((0, 0, 1, 2))
    ways = list(accepted_ways(wrong, known, lambda w: True))
    assert any(wrong.completes(w) and not task.completes(w) for w in ways), ways


@pytest.mark.parametrize("family", FAMILIES)
def test_generated_tasks_are_complete_small_and_completable(family):
    rng = np.random.default_rng(11)
    for _ in range(15):
        t = generate_task(rng, family)
        assert t.family == family and t.dfa.n_states <= MAX_STATES
        assert t.dfa.transitions.shape[1] == 4 and t.dfa.accepting
        done = [w for w in words_up_to(6) if t.dfa.completes(w)]
        assert done, t.description  # some short way completes it
        for q in t.dfa.accepting:  # completion is permanent
            assert all(int(r) == q for r in t.dfa.transitions[q]) or \
                all(int(r) in t.dfa.accepting for r in t.dfa.transitions[q])


def test_the_task_shapes_say_what_they_mean():
    assert any_order_task([0, 2]).completes((2, 1, 0))
    assert not any_order_task([0, 2], forbidden=[1]).completes((2, 1, 0))
    assert counting_task(1, 2, 3).completes((1, 0, 1, 3))
    assert not counting_task(1, 2, 3).completes((1, 3))
    assert not avoid_until_task(0, 1, 2).completes((0, 1, 2))
    assert avoid_until_task(0, 1, 2).completes((1, 0, 2))
    either = union(sequences_task([(3, 3)]), any_order_task([0, 1]))
    assert either.completes((3, 3)) and either.completes((1, 0))


@pytest.mark.slow
def test_without_the_question_a_demonstration_from_a_hard_start_shows_the_other_way(world):
    params = AtigParams(training=QUICK.training, seed=0, alternative_query=False)
    result = run_atig(world, ScriptedDemonstrator(world, EITHER, seed=1), params)
    assert result.dfa is not None and result.dfa.equivalent(EITHER)
    first, *later = [c for c in result.counterexamples if c.source == "free demonstration"]
    # the first demonstration shows one way; a later one, from where the hypothesis of that
    # one way is hardest, shows the other
    assert later and not sequences_task([first.word]).completes(later[0].word)
    assert "demonstrations from where its way is hardest" in result.confirmed_by


def test_hard_starts_are_where_the_hypothesis_takes_longest(world):
    from server.learning.demonstrator import shortest_completion
    from server.learning.evaluate import completion_costs
    from server.learning.planner import INF
    from server.learning.product import ProductMDP, dfa_memory

    hyp = sequences_task([(2, 2)])
    costs = completion_costs(ProductMDP(world, dfa_memory(hyp)))
    for c in range(0, world.n_cells, 5):
        path = shortest_completion(world, hyp, world.cell(c))
        assert costs[c] == (INF if path is None else len(path))
    assert (costs == INF).any() and (costs < INF).any()


@pytest.mark.slow
def test_without_the_question_the_w_method_finds_the_way_the_policy_never_takes(world):
    params = AtigParams(training=QUICK.training, seed=0, alternative_query=False,
                        probe_demonstrations=0)
    result = run_atig(world, ScriptedDemonstrator(world, EITHER, seed=1), params)
    assert result.dfa is not None and result.dfa.equivalent(EITHER)
    assert "W-method" in result.confirmed_by
    assert any(c.source.startswith("conformance test") for c in result.counterexamples)


def test_the_w_method_suite_tells_a_hypothesis_from_a_task_with_more_states():
    rng = np.random.default_rng(5)
    for _ in range(20):
        task = random_dfa(int(rng.integers(3, 6)), 4, rng).minimise()
        hyp = random_dfa(int(rng.integers(1, task.n_states + 1)), 4, rng).minimise()
        if hyp.equivalent(task) or task.n_states - hyp.n_states > 2:
            continue
        suite = w_method(hyp, 2)
        assert any(task.accepts(w) != hyp.accepts(w) for w in suite)
