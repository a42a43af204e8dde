"""Knowledge: cached answers and what follows from them; conflicts and confirmation."""

from __future__ import annotations

import pytest

from server.learning.knowledge import Answer, AnswerError, Knowledge


def test_prefix_completion_and_false_prefixes() -> None:
    k = Knowledge(task_like=True)
    assert k.lookup((0,)) is None
    assert k.record(Answer((0, 1, 2), False)) is None
    assert k.lookup((0, 1)) is False and k.lookup(()) is False
    assert k.lookup((0, 1, 2, 3)) is None
    assert k.record(Answer((1, 3), True)) is None
    assert k.lookup((1, 3, 0, 0)) is True


def test_completed_at_pins_every_prefix() -> None:
    k = Knowledge(task_like=True)
    k.record(Answer((0, 2, 1, 3, 3), True, completed_at=3))
    assert [k.lookup((0, 2, 1, 3, 3)[:i]) for i in range(6)] == [False] * 3 + [True] * 3


def test_general_mode_infers_nothing_but_prefix_labels() -> None:
    k = Knowledge(task_like=False)
    k.record(Answer((0, 1), False))
    assert k.lookup((0,)) is None
    k.record(Answer((1, 1), True))
    assert k.lookup((1, 1, 0)) is None
    k.record(Answer((2, 3), True, prefix_labels=(False, True, True)))
    assert k.lookup((2,)) is True and k.lookup(()) is False


def test_unexecutable_words_are_false_without_asking() -> None:
    calls = []

    def executable(w: tuple[int, ...]) -> bool:
        calls.append(w)
        return 3 not in w

    k = Knowledge(task_like=True, executable=executable)
    assert k.lookup((3,)) is None  # settled by (), the longest executable prefix
    assert k.lookup((0, 3)) is None  # ...but (0, 3) is as complete as (0,) is
    assert k.question_for((0, 3, 1)) == (0,)
    assert calls.count((0, 3)) == 1  # cached
    assert k.lookup((0, 1)) is None
    c = k.record(Answer((0, 3), True, completed_at=2))
    assert c is not None and "execute" in c.reason
    assert k.record(Answer((0,), False)) is None
    assert k.lookup((0, 3, 2)) is False
    k2 = Knowledge(task_like=True, executable=executable)
    assert k2.record(Answer((0, 1), True, completed_at=1)) is None
    assert k2.lookup((0, 3)) is True  # completed at (0,): permanent, executable or not


def test_conflicts_are_reported_not_believed() -> None:
    k = Knowledge(task_like=True)
    k.record(Answer((0, 1), True, completed_at=2))
    c = k.record(Answer((0, 1, 2), False))
    assert c is not None and c.words == ((0, 1, 2), (0, 1))
    assert k.lookup((0, 1, 2)) is True  # unchanged
    k.record(Answer((2,), False))
    c2 = k.record(Answer((2,), True, completed_at=1))
    assert c2 is not None and c2.earlier[0].word == (2,)
    assert k.check(Answer((3,), True)) is None and k.lookup((3,)) is None


def test_malformed_answers() -> None:
    k = Knowledge()
    with pytest.raises(AnswerError):
        k.record(Answer((0, 1), False, completed_at=1))
    with pytest.raises(AnswerError):
        k.record(Answer((0, 1), True, completed_at=3))
    with pytest.raises(AnswerError):
        k.record(Answer((0, 1), True, prefix_labels=(False, True)))


def test_confirm_overrides_and_replace_reproduces_it() -> None:
    k = Knowledge(task_like=True)
    log = [Answer((0, 1, 2), False), Answer((3,), False), Answer((1,), False)]
    for a in log:
        assert k.record(a) is None
    right = Answer((0, 1), True, completed_at=2)
    assert k.record(right) is not None
    dropped = k.confirm(right)
    assert dropped == (log[0],)
    assert k.lookup((0, 1, 2)) is True and k.lookup((3,)) is False
    assert list(k.answers) == [(3,), (1,), (0, 1)]
    again = Knowledge(task_like=True)
    again.replace([*log, right])
    assert again.answers == k.answers
    # a word answered both ways: the confirmed one wins
    dropped = k.confirm(Answer((3,), True, completed_at=1))
    assert [a.word for a in dropped] == [(3,)] and k.lookup((3, 0)) is True


def test_confirm_refuses_what_the_map_rules_out() -> None:
    k = Knowledge(task_like=True, executable=lambda w: 3 not in w)
    k.record(Answer((0,), False))
    with pytest.raises(AnswerError):
        k.confirm(Answer((3,), True, completed_at=1))
    assert k.lookup((0,)) is False
