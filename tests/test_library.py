"""The library's entry points (server.learning.library): the Demonstrator protocol is
enforced where the learner starts, and IRL alone learns from recorded demonstrations without
a question."""

from __future__ import annotations

import pytest

from server.learning.atig import AtigSession, run_atig
from server.learning.demonstrator import ScriptedDemonstrator
from server.learning.dfa import task1, task3
from server.learning.knowledge import Answer
from server.learning.library import Demonstrator, learn, learn_reward, require_demonstrator
from server.learning.mapgen import generate_map
from server.learning.params import AtigParams
from server.learning.protocol import AskAgain, AskDemonstration, AskMembership, Recorded


@pytest.fixture(scope="module")
def world():
    return generate_map(16, 16, seed=0)


class WithoutAlternative:
    """A demonstrator as one used to be written: no ``alternative``."""

    def __init__(self, world) -> None:
        self.truth = ScriptedDemonstrator(world, task3(), seed=1)
        self.asked = 0

    def answer(self, word, n):
        self.asked += 1
        return self.truth.answer(word, n)

    def demonstrate(self, n, start=None):
        self.asked += 1
        return self.truth.demonstrate(n, start=start)


def test_a_demonstrator_without_every_method_is_a_type_error_before_anything_is_asked(world):
    person = WithoutAlternative(world)
    for start in (lambda: learn(world, person), lambda: run_atig(world, person)):
        with pytest.raises(TypeError, match=r"WithoutAlternative is not a Demonstrator: it "
                                            r"has no alternative\(\)"):
            start()
    assert person.asked == 0
    with pytest.raises(TypeError, match=r"answer\(\), demonstrate\(\), alternative\(\)"):
        require_demonstrator(object())


def test_the_scripted_demonstrator_is_a_demonstrator(world):
    d = ScriptedDemonstrator(world, task3())
    assert isinstance(d, Demonstrator)
    assert require_demonstrator(d) is d


@pytest.mark.slow
def test_irl_alone_learns_task_3_from_10_recorded_demonstrations_without_a_question(world):
    demos = ScriptedDemonstrator(world, task3(), seed=0).demonstrate(10)
    result = learn_reward(world, task3(), demos, AtigParams(seed=0))
    assert result.succeeded, result.reason
    assert result.success_ratio > 0.95
    assert result.questions == 0 and result.free_demonstrations == 0
    assert result.dfa is not None and result.dfa.equivalent(task3())
    assert result.memory is not None and result.memory.kind == "dfa"
    assert len(result.demonstrations) == 10


def test_irl_alone_refuses_a_demonstration_its_task_rejects(world):
    good = ScriptedDemonstrator(world, task3(), seed=0).demonstrate(2)
    wrong = ScriptedDemonstrator(world, task1(), seed=0).demonstrate(1)
    with pytest.raises(ValueError, match=r"demonstration 2: step \d+: the task rejects"):
        learn_reward(world, task3(), [*good, *wrong])
    with pytest.raises(ValueError, match="at least one demonstration"):
        learn_reward(world, task3(), [])


def test_recorded_demonstrations_stand_for_the_first_request(world):
    # task inference starts from them: no free demonstration is asked for first
    demos = ScriptedDemonstrator(world, task3(), seed=0).demonstrate(2)
    asked = AtigSession(world, AtigParams()).next()
    assert isinstance(asked, AskDemonstration)
    session = AtigSession(world, AtigParams())
    session.receive(Recorded(tuple(demos)))
    # evidence, not truth: each demonstrated word is confirmed before anything rests on it
    confirm = session.next()
    assert isinstance(confirm, AskAgain) and set(confirm.words) == set(session.beliefs.free_words)
    assert "demonstration" in confirm.reasons[0]
    for w in confirm.words:
        session.receive_answer(Answer(w, True))
    assert isinstance(session.next(), AskMembership)
    assert session.free_requested == 0 and len(session.beliefs.free_words) >= 1
