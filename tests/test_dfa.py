"""DFA basics: running, minimisation, equivalence, task files, DOT, random DFAs."""

from __future__ import annotations

import numpy as np
import pytest

from server.learning.dfa import DFA, DFAFormatError, load_task, task1, task2, task3
from testkit.taskgen import random_dfa


def test_paper_tasks_shapes() -> None:
    for f, n in ((task1, 7), (task2, 6), (task3, 7)):
        d = f()
        assert d.n_states == n and d.n_symbols == 4
        assert d.accepting_absorbing()
        assert d.minimise().n_states == n
    assert task1().accepts((0, 2, 1)) and task1().accepts((1, 3, 0))
    assert task1().accepts((0, 0, 2, 0, 1)) and not task1().accepts((0, 1))
    assert task2().accepts((0, 1, 0, 2, 3)) and not task2().accepts((0, 2, 1, 3))
    assert task3().accepts((0, 1, 2, 3, 0)) and not task3().accepts((0, 0, 1, 2, 3, 0))
    assert task3().first_acceptance((0, 1, 2, 3, 0, 2)) == 5
    assert task3().first_acceptance((0, 1)) is None


def test_minimise_merges_equivalent_states_and_is_canonical() -> None:
    # states 1 and 2 are equivalent; state 3 is unreachable
    t = np.array([[1, 2], [0, 3], [0, 3], [3, 3]])
    d = DFA(np.array([[1, 2], [0, 1], [0, 1], [3, 3]]), frozenset({1, 2}), 0)
    m = d.minimise()
    assert m.n_states == 2 and m.equivalent(d)
    # a renumbered copy minimises to the identical table
    perm = [2, 0, 1, 3]
    inv = np.argsort(perm)
    t2 = np.array([[inv[t[perm[i], a]] for a in range(2)] for i in range(4)])
    d2 = DFA(t2, frozenset(int(inv[q]) for q in (1, 2)), int(inv[0]))
    m2 = d2.minimise()
    assert np.array_equal(m2.transitions, DFA(t, frozenset({1, 2}), 0).minimise().transitions)


def test_counterexample_is_shortest_and_equivalence() -> None:
    a, b = task2(), task3()
    cex = a.counterexample(b)
    assert cex is not None and a.accepts(cex) != b.accepts(cex)
    assert len(cex) == 4  # 0123 is the shortest word they disagree on
    assert a.counterexample(a.minimise()) is None and a.equivalent(a)
    with pytest.raises(ValueError):
        a.counterexample(DFA(np.zeros((1, 2), dtype=np.int64), frozenset()))


def test_json_round_trip_and_errors(tmp_path) -> None:
    d = task1()
    back = DFA.from_json(d.to_json())
    assert back.equivalent(d) and back.names == d.names
    path = tmp_path / "t.json"
    d.save(path)
    assert load_task(path).equivalent(d) and load_task("task3").equivalent(task3())
    bad = d.to_json()
    del bad["transitions"]["q0"]["3"]
    with pytest.raises(DFAFormatError, match="not complete"):
        DFA.from_json(bad)
    with pytest.raises(DFAFormatError):
        load_task("no-such-task")


def test_dot() -> None:
    dot = task2().to_dot(title="t")
    assert dot.startswith("digraph") and "doublecircle" in dot and "__start" in dot


@pytest.mark.parametrize("absorbing", [False, True])
def test_random_dfa_is_minimal(absorbing: bool) -> None:
    for n in (1, 2, 10, 30, 50):
        d = random_dfa(n, 4, np.random.default_rng(n), absorbing_accepting=absorbing)
        assert d.minimise().n_states == n
        if absorbing:
            assert d.accepting_absorbing()
