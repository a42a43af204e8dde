"""Complete task inference: the "another way?" question finds the ways a policy never takes."""

from __future__ import annotations

import numpy as np
import pytest
from service_helpers import wait_finished

from client.api import ApiError, AtigClient
from client.oracle import ScriptedOracle, demo_json
from server.learning.atig import AskAlternative, AtigParams, AtigSession, accepts_permanently, run_atig
from server.learning.demonstrator import ScriptedDemonstrator, shortest_missed_way
from server.learning.dfa import DFA, load_task, random_dfa
from server.learning.mapgen import generate_map
from server.learning.planner import executable, plan
from server.learning.training import TrainingParams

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
        assert accepts_permanently(task, w) and not accepts_permanently(hyp, w)
        assert task.first_acceptance(w) == len(w)  # it stops where the task completes
        assert executable(world, w) and plan(world, w) is not None
    assert found >= 5
    assert shortest_missed_way(world, EITHER, EITHER) is None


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


def test_a_restart_while_another_way_is_asked_asks_nothing_twice(world):
    task = load_task("task1")
    d = ScriptedDemonstrator(world, task, seed=1)
    s = AtigSession(world, QUICK)
    events, trained = [], {}
    from server.learning.atig import AskAgain, AskDemonstration, AskMembership, Train
    from server.learning.training import Trainer

    for _ in range(400):
        step = s.next()
        if isinstance(step, AskAlternative):
            break
        if isinstance(step, AskDemonstration):
            demos = d.demonstrate(step.demonstrations_wanted)
            s.receive_free_demonstrations(demos)
            events.append(("free", demos))
        elif isinstance(step, AskMembership | AskAgain):
            for w in step.words:
                if isinstance(step, AskAgain) or s.knowledge.lookup(w) is None:
                    a, demos = d.answer(w, 0)
                    s.receive_answer(a, demos)
                    events.append(("answer", (a, demos)))
        elif isinstance(step, Train):
            st = Trainer(world, step.memory, s.training_demonstrations(), QUICK.training,
                         s.judge(step.hypothesis)).run()
            s.receive_training(step.iteration, st)
            trained[step.iteration] = st
    else:
        pytest.fail("the session never asked for another way")
    again = AtigSession.restore(world, QUICK, s.export_ledger(), events, trained)
    step2 = again.next()
    assert isinstance(step2, AskAlternative) and step2.index == step.index
    assert step2.hypothesis.equivalent(step.hypothesis)
    assert again.questions == s.questions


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
            assert accepts_permanently(hyp, free["word"])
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
