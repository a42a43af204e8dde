"""Angluin's L* that never blocks, with Rivest–Schapire counterexample processing.

The algorithm is written as a generator that yields what it needs (membership answers for
some words, or a counterexample to a hypothesis) and reads answers from a
:class:`~server.learning.knowledge.Knowledge`. :class:`LStar` drives it as far as the
known answers allow and then reports :class:`Questions` or a :class:`Conjecture`. Because
the generator is deterministic, a learner rebuilt from the stored answers and
counterexamples replays to exactly the same state without asking anything.

Frugality: rows are distinct by construction (RS adds one distinguishing suffix per
counterexample, so the table needs no consistency check); questions implied by the
knowledge are never asked; with prefix-informative answers only the maximal words of a
batch are handed out, since the answer to a longer word usually settles its prefixes; a
counterexample is reused while it still separates the new hypothesis from the target.
"""

from __future__ import annotations

from collections.abc import Generator, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .dfa import DFA
from .knowledge import Knowledge

Word = tuple[int, ...]


@dataclass(frozen=True)
class Questions:
    """Membership questions the learner waits on (any order; answer any subset)."""

    words: tuple[Word, ...]


@dataclass(frozen=True)
class Conjecture:
    """A hypothesis; hand a counterexample to :meth:`LStar.add_counterexample` or accept it."""

    dfa: DFA
    index: int  # how many conjectures came before this one


@dataclass(frozen=True)
class _Need:
    words: tuple[Word, ...]
    sequential: bool = False


@dataclass(frozen=True)
class _Offer:
    dfa: DFA


@dataclass
class TableStats:
    rows: int = 0
    suffixes: int = 0
    conjectures: int = 0
    counterexamples_used: int = 0


@dataclass
class LStar:
    n_symbols: int
    knowledge: Knowledge
    counterexamples: list[Word] = field(default_factory=list)
    prefix_informative: bool | None = None

    def __post_init__(self) -> None:
        if self.prefix_informative is None:
            self.prefix_informative = self.knowledge.task_like
        self._restart()

    # -- public ---------------------------------------------------------------------------
    def status(self) -> Questions | Conjecture:
        """Advance as far as the knowledge allows; what the learner waits on now."""
        while True:
            item = self._current
            if isinstance(item, _Need):
                unknown = [w for w in item.words if self.knowledge.lookup(w) is None]
                if unknown:
                    return Questions(self._reduce(unknown, item.sequential))
                self._current = self._gen.send(None)
            else:
                if self._offers < len(self.counterexamples):
                    cex = self.counterexamples[self._offers]
                    self._offers += 1
                    self._current = self._gen.send(cex)
                else:
                    return Conjecture(item.dfa, self._offers)

    def add_counterexample(self, word: Sequence[int]) -> None:
        """A word on which the current hypothesis may be wrong (its label is asked if unknown)."""
        self.counterexamples.append(tuple(int(a) for a in word))

    def rebuild(self) -> None:
        """Replay from the knowledge (after answers were corrected)."""
        self._restart()

    @property
    def stats(self) -> TableStats:
        return self._stats

    @property
    def suffixes(self) -> list[Word]:
        return list(self._E)

    @property
    def access_words(self) -> list[Word]:
        return list(self._S)

    # -- internals ------------------------------------------------------------------------
    def _restart(self) -> None:
        self._S: list[Word] = [()]
        self._E: list[Word] = [()]
        self._offers = 0
        self._stats = TableStats()
        self._gen = self._algorithm()
        self._current = next(self._gen)

    def _reduce(self, words: list[Word], sequential: bool) -> tuple[Word, ...]:
        uniq = list(dict.fromkeys(words))
        if sequential or not self.prefix_informative:
            return tuple(uniq)
        longer = set()
        for w in uniq:
            for i in range(len(w)):
                longer.add(w[:i])
        return tuple(w for w in uniq if w not in longer)

    def _m(self, w: Word) -> bool:
        v = self.knowledge.lookup(w)
        assert v is not None, "asked before known"
        return v

    def _row(self, u: Word) -> tuple[bool, ...]:
        return tuple(self._m(u + e) for e in self._E)

    def _fill(self) -> Generator[_Need, None, None]:
        words = [s + e for s in self._S for e in self._E]
        words += [s + (a,) + e for s in self._S for a in range(self.n_symbols) for e in self._E]
        if any(self.knowledge.lookup(w) is None for w in words):
            yield _Need(tuple(words))

    def _close(self) -> Generator[_Need, None, None]:
        while True:
            yield from self._fill()
            rows = {self._row(s) for s in self._S}
            missing = next(
                (s + (a,) for s in self._S for a in range(self.n_symbols)
                 if self._row(s + (a,)) not in rows),
                None,
            )
            if missing is None:
                return
            self._S.append(missing)

    def _hypothesis(self) -> DFA:
        index = {self._row(s): i for i, s in enumerate(self._S)}
        t = np.array([[index[self._row(s + (a,))] for a in range(self.n_symbols)]
                      for s in self._S], dtype=np.int64)
        acc = frozenset(i for i, s in enumerate(self._S) if self._m(s))
        return DFA(t, acc, 0, tuple(f"q{i}" for i in range(len(self._S))))

    def _access(self, dfa: DFA, w: Word) -> Word:
        return self._S[dfa.run(w)]

    def _algorithm(self) -> Generator[_Need | _Offer, Word | None, None]:
        yield from self._close()
        hyp = self._hypothesis()
        while True:
            self._stats.conjectures += 1
            cex = yield _Offer(hyp)
            assert cex is not None
            while True:
                if self.knowledge.lookup(cex) is None:
                    yield _Need((cex,), sequential=True)
                if self._m(cex) == hyp.accepts(cex):
                    break  # not (or no longer) a counterexample
                self._stats.counterexamples_used += 1
                suffix = yield from self._rivest_schapire(hyp, cex)
                # With prefix-informative answers keep E prefix-closed: one question about
                # u·e then settles row u on every prefix of e, so a row costs one question per
                # leaf of E's trie rather than one per suffix.
                new = [suffix[:i] for i in range(1, len(suffix) + 1)] if self.prefix_informative \
                    else [suffix]
                for v in new:
                    if v not in self._E:
                        self._E.append(v)
                yield from self._close()
                hyp = self._hypothesis()
            self._stats.rows = len(self._S)
            self._stats.suffixes = len(self._E)

    def _rivest_schapire(self, hyp: DFA, w: Word) -> Generator[_Need, None, Word]:
        """The suffix w[i+1:] at a breakpoint where alpha(i) != alpha(i+1)."""

        def alpha_word(i: int) -> Word:
            return self._access(hyp, w[:i]) + w[i:]

        lo, hi = 0, len(w)
        a_lo = self._m(w)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            word = alpha_word(mid)
            if self.knowledge.lookup(word) is None:
                yield _Need((word,), sequential=True)
            if self._m(word) == a_lo:
                lo = mid
            else:
                hi = mid
        return w[hi:]


def learn(
    n_symbols: int,
    knowledge: Knowledge,
    answer: callable,  # type: ignore[valid-type]
    find_counterexample: callable,  # type: ignore[valid-type]
    max_rounds: int = 10_000,
    prefix_informative: bool | None = None,
) -> tuple[DFA, int]:
    """Run the learner to the end against callables (tests and benchmarks).

    ``answer(word)`` returns an :class:`~server.learning.knowledge.Answer`;
    ``find_counterexample(dfa)`` returns a word or None. Returns the final DFA and the
    number of questions put to ``answer``.
    """
    learner = LStar(n_symbols, knowledge, prefix_informative=prefix_informative)
    asked = 0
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
        cex = find_counterexample(st.dfa)
        if cex is None:
            return st.dfa, asked
        learner.add_counterexample(cex)
    raise RuntimeError("learner did not finish")


def perfect_oracle(target: DFA, task_like: bool, prefix_labels: bool = False):
    """Answer and equivalence callables for a known target (tests and benchmarks)."""
    from .knowledge import Answer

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
