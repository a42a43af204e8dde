"""Perfect oracles for a known target DFA, and a driver that runs the learner against them
to the end (the tests and ``benchmarks/queries.py``)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

from server.learning.dfa import DFA
from server.learning.knowledge import Answer, Knowledge
from server.learning.lstar import LStar, Questions
from server.learning.world import Word


@dataclass(frozen=True)
class LearnRun:
    dfa: DFA
    questions: int  # put to the answer callable
    hypotheses: int  # conjectures shown to the equivalence callable, the final one included


def run_learner(
    n_symbols: int,
    knowledge: Knowledge,
    answer: Callable[[Word], Answer],
    find_counterexample: Callable[[DFA], Word | None],
    max_rounds: int = 100_000,
    prefix_informative: bool | None = None,
    algorithm: str = "kv",
) -> LearnRun:
    """Run the learner to the end against callables (tests and benchmarks).

    ``answer(word)`` returns an :class:`~server.learning.knowledge.Answer`;
    ``find_counterexample(dfa)`` returns a word or None. An inconsistent oracle raises.
    """
    learner = LStar(n_symbols, knowledge, prefix_informative=prefix_informative,
                    algorithm=algorithm)
    asked = 0
    shown = 0
    for _ in range(max_rounds):
        st = learner.status()
        if isinstance(st, Questions):
            for w in st.words:
                if knowledge.lookup(w) is None:
                    conflict = knowledge.record(answer(w))
                    asked += 1
                    if conflict is not None:
                        raise RuntimeError(f"inconsistent oracle: {conflict.reason}")
            continue
        shown += 1
        cex = find_counterexample(st.dfa)
        if cex is None:
            return LearnRun(st.dfa, asked, shown)
        learner.add_counterexample(cex)
    raise RuntimeError("learner did not finish")


def perfect_oracle(
    target: DFA, task_like: bool, prefix_labels: bool = False,
) -> tuple[Callable[[Word], Answer], Callable[[DFA], Word | None]]:
    """Answer and equivalence callables for a known target (tests and benchmarks).

    With ``task_like`` an accepted word's answer carries ``completed_at``; with
    ``prefix_labels`` every answer carries the label of every prefix.
    """

    def answer(word: Iterable[int]) -> Answer:
        w = tuple(word)
        acc = target.accepts(w)
        if prefix_labels:
            labels = []
            q = target.initial
            labels.append(q in target.accepting)
            for a in w:
                q = target.step(q, a)
                labels.append(q in target.accepting)
            return Answer(w, acc, prefix_labels=tuple(labels))
        if task_like and acc:
            return Answer(w, True, completed_at=target.first_acceptance(w))
        return Answer(w, acc)

    def equivalence(h: DFA) -> Word | None:
        return target.counterexample(h)

    return answer, equivalence
