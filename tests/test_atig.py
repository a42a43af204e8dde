"""ATIG-DIRL end to end with the in-process scripted demonstrator (paper tasks, 16x16 map)."""

import pytest

from server.learning.atig import AtigSession, run_atig
from server.learning.demonstrator import ScriptedDemonstrator
from server.learning.dfa import load_task
from server.learning.evaluate import task_judge
from server.learning.mapgen import generate_map
from server.learning.params import AtigParams
from server.learning.training import Trainer, TrainingParams


@pytest.fixture(scope="module")
def world():
    return generate_map(16, 16, seed=0)


PARAMS = AtigParams(training=TrainingParams(max_steps=60), seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("task_name", ["task1", "task2", "task3"])
def test_atig_learns_the_task_and_a_policy(world, task_name):
    task = load_task(task_name)
    demonstrator = ScriptedDemonstrator(world, task, demonstrations_per_word=10, seed=1)
    result = run_atig(world, demonstrator, PARAMS)
    assert result.dfa is not None and result.dfa.equivalent(task)
    assert len(result.iterations) <= 3
    # the training-map success ratio measured with the true task, not the session's judge
    last = result.iterations[-1]
    assert last["success_ratio"] >= 0.98
    trainer = Trainer(world, result.memory, [], PARAMS.training, task_judge(task), state=result.training)
    assert trainer.evaluate(trainer.policy(), step=999) >= 0.98
    assert result.questions == demonstrator.questions
    assert result.counterexamples[0].source == "free demonstration"


def test_session_restored_from_its_records_asks_nothing_again(world):
    task = load_task("task2")
    demonstrator = ScriptedDemonstrator(world, task, demonstrations_per_word=3, seed=2)
    session = AtigSession(world, PARAMS)
    first = session.next()
    session.receive_free_demonstrations(demonstrator.demonstrate(first.demonstrations_wanted))
    answered = []
    for _ in range(6):
        step = session.next()
        for w in step.words:
            if session.knowledge.lookup(w) is None:
                ans, demos = demonstrator.answer(w)
                session.receive_answer(ans, demos)
                answered.append((ans, demos))
    pending = session.next()
    rebuilt = AtigSession(world, PARAMS)
    rebuilt.receive_free_demonstrations(
        [d for d, w, _ in session.demonstrations if w in session.beliefs.free_words])
    for ans, demos in answered:
        rebuilt.receive_answer(ans, demos)
    again = rebuilt.next()
    assert type(again) is type(pending)
    assert getattr(again, "words", None) == getattr(pending, "words", None)
    assert all(rebuilt.knowledge.lookup(w) is None for w in getattr(again, "words", ()))
