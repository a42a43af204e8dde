"""The task in plain words (server.learning.describe): the paper's three tasks, a few shapes
of task that no paper task has, and random DFAs (never a crash; every listed way completes
the task exactly at its end; an exact description predicts every short word)."""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from server.learning.describe import MAX_WAYS_LISTED, Description, describe, permanent
from server.learning.dfa import DFA, task1, task2, task3
from testkit.taskgen import random_dfa


def table(moves: dict[int, dict[int, int]], accepting: set[int], n_symbols: int = 4) -> DFA:
    t = np.array([[moves[q].get(a, q) for a in range(n_symbols)] for q in sorted(moves)])
    return DFA(t, frozenset(accepting), 0)


def test_task1_in_words():
    d = describe(task1())
    assert d.exact and d.ways == ((0, 2, 1), (1, 3, 0))
    assert d.text.startswith(
        "To complete the task, either visit R0 (building), then R2 (barrel), "
        "then R1 (tree); or visit R1 (tree), then R3 (rock), then R0 (building)."
    )
    assert "Re-entering a region already visited on the way changes nothing" in d.text
    assert "entering any other region fails" in d.text


def test_task2_in_words():
    d = describe(task2())
    assert d.exact and d.ways == ((0, 1, 2, 3),)
    assert "visit R0 (building), then R1 (tree), then R2 (barrel), then R3 (rock)." in d.text
    assert "changes nothing" in d.text and "any other region fails" in d.text


def test_task3_in_words():
    d = describe(task3())
    assert d.exact and d.ways == ((0, 1, 2, 3, 0),)
    assert "then R3 (rock), then R0 (building) again." in d.text
    assert "Entering any other region at any point fails, even one already visited." in d.text
    assert "changes nothing" not in d.text


def test_the_first_hypothesis_rejects_everything():
    d = describe(DFA(np.zeros((1, 4), dtype=int), frozenset(), 0))
    assert d == Description(
        "Nothing completes the task: whatever regions are visited, in whatever order, it is never complete.",
        (),
        True,
    )


def test_complete_from_the_start():
    d = describe(DFA(np.zeros((1, 4), dtype=int), frozenset({0}), 0))
    assert d.exact and d.ways == ((),) and "complete from the start" in d.text


def test_any_order_is_said_so():
    # visit R0, R1 and R2 in any order; re-entering is harmless; R3 fails
    sets = [frozenset(s) for k in range(4) for s in itertools.combinations(range(3), k)]
    index = {s: i for i, s in enumerate(sets)}
    dead = len(sets)
    moves = {index[s]: {a: (dead if a == 3 else index[s | {a}]) for a in range(4)} for s in sets}
    moves[dead] = {}
    d = describe(table(moves, {index[frozenset(range(3))]}))
    assert d.exact
    assert "visit R0 (building), R1 (tree) and R2 (barrel), in any order." in d.text
    assert "Re-entering a region already visited on the way changes nothing" in d.text


def test_completion_is_permanent_and_representation_does_not_matter():
    # accepts exactly (0,) (not its extensions): read as "visit R0", like its absorbing twin
    loose = table({0: {0: 1, 1: 2, 2: 2, 3: 2}, 1: {0: 2, 1: 2, 2: 2, 3: 2}, 2: {}}, {1})
    twin = table({0: {0: 1, 1: 2, 2: 2, 3: 2}, 1: {}, 2: {}}, {1})
    # the same task with a duplicated, unreachable and renamed state
    bloated = table({0: {0: 3, 1: 2, 2: 4, 3: 2}, 1: {0: 0}, 2: {}, 3: {}, 4: {}}, {3})
    texts = {describe(x).text for x in (loose, twin, bloated)}
    assert len(texts) == 1
    assert describe(twin).ways == ((0,),)
    assert "To complete the task, visit R0 (building)." in texts.pop()


def test_stage_by_stage_when_no_short_rule_fits():
    # R0 then R1; R2 is harmless only at the start, R3 fails only after R0
    dfa = table({0: {0: 1, 1: 3, 2: 0, 3: 3}, 1: {1: 2, 2: 3, 3: 3}, 2: {}, 3: {}}, {2})
    d = describe(dfa)
    assert d.exact and d.ways == ((0, 1),)
    assert "At the start: R0 comes next; R2 changes nothing; R1 or R3 fail." in d.text
    assert "After R0: R1 comes next; R0 changes nothing; R2 or R3 fail." in d.text


def test_a_cycle_is_named_and_not_exact():
    # R0 twice with anything but R1 in between; R1 starts over
    dfa = table({0: {0: 1}, 1: {0: 2, 1: 0}, 2: {}}, {2})
    d = describe(dfa)
    assert not d.exact
    assert d.ways[0] == (0, 0)
    assert "lead back to an earlier stage" in d.text
    assert "Nothing fails for good" in d.text


def test_other_alphabets_and_names():
    dfa = table({0: {0: 1, 1: 2}, 1: {}, 2: {}}, {1}, n_symbols=2)
    assert describe(dfa).text.startswith("To complete the task, visit R0 (building).")
    assert "visit A." in describe(dfa, ["A", "B"]).text
    six = table({0: {5: 1, 0: 2, 1: 2, 2: 2, 3: 2, 4: 2}, 1: {}, 2: {}}, {1}, n_symbols=6)
    assert "visit symbol 5." in describe(six).text


def _reduced(d: DFA, word: tuple[int, ...]) -> tuple[int, ...]:
    """The word without the symbols that change nothing where they occur."""
    q, out = d.initial, []
    for a in word:
        r = d.step(q, a)
        if r != q:
            out.append(a)
        q = r
    return tuple(out)


def check(dfa: DFA) -> None:
    d = describe(dfa)
    assert isinstance(d.text, str) and d.text and d.text.endswith((".", ")"))
    assert len(d.ways) <= MAX_WAYS_LISTED
    done = permanent(dfa)
    for w in d.ways:
        assert done.first_acceptance(w) == len(w), (w, d.text)
    if d.exact and d.ways and d.ways != ((),) and "any order" not in d.text:
        # the listed ways are all of them: a short word completes the task exactly when,
        # without its changes-nothing symbols, it starts with a way
        m = done.minimise()
        for n in range(5):
            for word in itertools.product(range(dfa.n_symbols), repeat=n):
                completes = done.first_acceptance(word) is not None
                red = _reduced(m, word)
                assert completes == any(red[: len(w)] == w for w in d.ways), (word, d.text)


@settings(max_examples=150, deadline=None)
@given(n=st.integers(1, 9), seed=st.integers(0, 2**31 - 1), absorbing=st.booleans())
def test_random_dfas(n, seed, absorbing):
    check(random_dfa(n, 4, np.random.default_rng(seed), absorbing_accepting=absorbing))


@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_random_tables(data):
    """Any table at all: unreachable states, several accepting states, two or three symbols."""
    n = data.draw(st.integers(1, 7))
    k = data.draw(st.integers(1, 4))
    t = data.draw(st.lists(st.lists(st.integers(0, n - 1), min_size=k, max_size=k), min_size=n, max_size=n))
    acc = data.draw(st.frozensets(st.integers(0, n - 1)))
    check(DFA(np.array(t), acc, data.draw(st.integers(0, n - 1))))


def test_large_dfas_stay_bounded():
    rng = np.random.default_rng(5)
    for n in (20, 40):
        d = describe(random_dfa(n, 4, rng, absorbing_accepting=True))
        assert len(d.text) < 4000
