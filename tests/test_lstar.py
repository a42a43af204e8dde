"""The non-blocking learner: exact learning, frugality, replay, conflicts."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.learning.dfa import DFA, task1, task2, task3
from server.learning.knowledge import Answer, Knowledge
from server.learning.lstar import Conjecture, LStar, Questions
from testkit.oracles import perfect_oracle, run_learner
from testkit.taskgen import random_dfa

ALGORITHMS = ("kv", "lstar")


def drive(target: DFA, knowledge: Knowledge, prefix_labels: bool = False,
          **kw: object) -> tuple[DFA, list[tuple[int, ...]], int]:
    """Learn ``target``; check that no question is asked twice or asked while implied."""
    answer, equivalence = perfect_oracle(target, knowledge.task_like, prefix_labels)
    learner = LStar(target.n_symbols, knowledge, **kw)  # type: ignore[arg-type]
    asked: list[tuple[int, ...]] = []
    hypotheses = 0
    for _ in range(100_000):
        status = learner.status()
        if isinstance(status, Questions):
            assert status.words
            for w in status.words:
                if knowledge.lookup(w) is None:
                    asked.append(w)
                    assert knowledge.record(answer(w)) is None
            continue
        hypotheses += 1
        cex = equivalence(status.dfa)
        if cex is None:
            assert len(set(asked)) == len(asked)
            return status.dfa, asked, hypotheses
        learner.add_counterexample(cex)
    raise AssertionError("did not finish")


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("task", [task1, task2, task3])
def test_learns_paper_tasks_exactly(task, algorithm: str) -> None:
    target = task()
    dfa, _, _ = drive(target, Knowledge(task_like=True), algorithm=algorithm)
    assert dfa.equivalent(target) and dfa.n_states == target.n_states


def test_kv_is_frugal_on_paper_tasks() -> None:
    # AALpy 2.0.0's best (L#) needs 58, 45 and 95 questions (benchmarks/queries.py)
    for task, bound in ((task1, 45), (task2, 40), (task3, 80)):
        _, asked, _ = drive(task(), Knowledge(task_like=True))
        assert len(asked) <= bound, (task.__name__, len(asked))


def test_unexecutable_words_are_never_asked() -> None:
    target = task2()

    def executable(w: tuple[int, ...]) -> bool:
        # a symbol twice in a row can't be executed, unless the word completes the task: the
        # language is unchanged and a perfect oracle stays perfect
        twice = any(a == b for a, b in itertools.pairwise(w))
        return not twice or target.first_acceptance(w) is not None

    knowledge = Knowledge(task_like=True, executable=executable)
    dfa, asked, _ = drive(target, knowledge)
    assert dfa.equivalent(target) and all(executable(w) for w in asked)
    assert any(not executable(w) for w in knowledge._exec_cache)  # the planner did answer


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 30), seed=st.integers(0, 2**32 - 1),
       algorithm=st.sampled_from(ALGORITHMS))
@pytest.mark.slow
def test_random_task_like_dfas_every_shortcut(n: int, seed: int, algorithm: str) -> None:
    target = random_dfa(n, 4, np.random.default_rng(seed), absorbing_accepting=True)
    dfa, _, _ = drive(target, Knowledge(task_like=True), algorithm=algorithm)
    assert dfa.equivalent(target) and dfa.n_states == n


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 30), seed=st.integers(0, 2**32 - 1),
       algorithm=st.sampled_from(ALGORITHMS), prefix_labels=st.booleans())
def test_random_general_dfas_without_task_shortcuts(n: int, seed: int, algorithm: str,
                                                    prefix_labels: bool) -> None:
    target = random_dfa(n, 4, np.random.default_rng(seed))
    dfa, _, _ = drive(target, Knowledge(task_like=False), prefix_labels,
                      prefix_informative=prefix_labels, algorithm=algorithm)
    assert dfa.equivalent(target) and dfa.n_states == n


def _snapshot(learner: LStar) -> object:
    status = learner.status()
    if isinstance(status, Questions):
        return ("questions", status.words)
    return ("conjecture", status.index, status.dfa.transitions.tobytes(),
            sorted(status.dfa.accepting))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize(("target", "task_like"), [
    (task3(), True), (task1(), True), (random_dfa(12, 4, np.random.default_rng(5)), False)])
def test_replay_from_stored_answers(algorithm: str, target: DFA, task_like: bool) -> None:
    answer, equivalence = perfect_oracle(target, task_like, prefix_labels=not task_like)
    total = run_learner(4, Knowledge(task_like=task_like), answer, equivalence,
                        prefix_informative=True, algorithm=algorithm).questions
    for k in sorted({1, 2, 5, total // 3, total // 2, total - 1}):
        knowledge = Knowledge(task_like=task_like)
        learner = LStar(4, knowledge, prefix_informative=True, algorithm=algorithm)
        stored: list[Answer] = []
        while len(stored) < k:  # one answer at a time, the last word of each batch first
            status = learner.status()
            if isinstance(status, Conjecture):
                cex = equivalence(status.dfa)
                assert cex is not None
                learner.add_counterexample(cex)
                continue
            a = answer(status.words[-1])
            stored.append(a)
            assert knowledge.record(a) is None
        before = _snapshot(learner)
        again_knowledge = Knowledge(task_like=task_like)
        again_knowledge.replace(stored)
        again = LStar(4, again_knowledge, counterexamples=list(learner.counterexamples),
                      prefix_informative=True, algorithm=algorithm)
        assert _snapshot(again) == before
        if before[0] == "questions":  # nothing already answered is asked again
            assert all(again_knowledge.lookup(w) is None for w in before[1])
        learner.rebuild()
        assert _snapshot(learner) == before


def test_conflict_is_put_back_and_confirmed() -> None:
    target = task2()
    answer, equivalence = perfect_oracle(target, True)
    knowledge = Knowledge(task_like=True)
    mistake = Answer((0, 1, 2, 3, 3), False)  # the demonstrator slipped: it completes the task
    assert knowledge.record(mistake) is None
    learner = LStar(4, knowledge)
    conflicts = []

    def settle(a: Answer) -> None:
        conflict = knowledge.record(a)
        if conflict is None:
            return
        conflicts.append(conflict)
        for w in conflict.words:  # put back to the demonstrator, who now answers with care
            knowledge.confirm(answer(w))
        learner.rebuild()

    for _ in range(10_000):
        status = learner.status()
        if isinstance(status, Questions):
            for w in status.words:
                if knowledge.lookup(w) is None:
                    settle(answer(w))
            continue
        cex = equivalence(status.dfa)
        if cex is None:
            break
        # a counterexample comes with its label (a rollout or a demonstration shows it)
        if knowledge.lookup(cex) != target.accepts(cex):
            settle(answer(cex))
        learner.add_counterexample(cex)
    assert conflicts and conflicts[0].earlier == (mistake,)
    assert knowledge.answers.get(mistake.word) != mistake
    assert status.dfa.equivalent(target)
