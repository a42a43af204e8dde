"""The task-inference learner the service drives: it never blocks.

A learning algorithm is a generator that yields what it needs (membership answers for some
words, or a counterexample to a hypothesis) and reads answers from a
:class:`~server.learning.knowledge.Knowledge`. :class:`LStar` drives it as far as the known
answers allow and then reports :class:`Questions` or a :class:`Conjecture`; answers may come
at any time, in any order. Algorithms branch on answer values only, so a learner rebuilt
from the stored answers and the list of counterexamples replays to exactly the same state
and asks nothing again.

``algorithm``:

* ``"kv"`` (default): a discrimination-tree learner with Rivest–Schapire counterexample
  analysis (:mod:`server.learning.kv`); a transition costs one question per tree node on
  its path, which suits needle-like task languages; the fewest questions on the tasks.
* ``"lstar"``: Angluin's observation table with Rivest–Schapire processing (one suffix per
  counterexample, so rows stay distinct and no consistency check is needed); fewer
  hypotheses on general languages, many more questions.

Frugality common to both: answers implied by the knowledge (prefix completion,
``completed_at``, the planner) are never asked; with prefix-informative answers only the
maximal words of a batch are handed out, since one answer settles all its prefixes; a
counterexample is reused while it still separates the new hypothesis from the target.
"""

from __future__ import annotations

from collections.abc import Generator, Sequence
from dataclasses import dataclass, field

import numpy as np

from .dfa import DFA
from .knowledge import Knowledge
from .kv import KV
from .steps import Need, Offer, rivest_schapire
from .world import Word


@dataclass(frozen=True)
class Questions:
    """Membership questions the learner waits on (any order; answer any subset)."""

    words: tuple[Word, ...]


@dataclass(frozen=True)
class Conjecture:
    """A hypothesis; hand a counterexample to :meth:`LStar.add_counterexample` or accept it."""

    dfa: DFA
    index: int  # how many conjectures came before this one


ALGORITHMS = ("kv", "lstar")


@dataclass
class LStar:
    """The learner the service drives; ``algorithm`` picks the method (see module docstring).

    ``counterexamples`` are the words handed to :meth:`add_counterexample` so far, in order;
    together with the knowledge they determine the learner's state completely.
    """

    n_symbols: int
    knowledge: Knowledge
    counterexamples: list[Word] = field(default_factory=list)
    prefix_informative: bool | None = None
    algorithm: str = "kv"

    def __post_init__(self) -> None:
        if self.prefix_informative is None:
            self.prefix_informative = self.knowledge.task_like
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {self.algorithm!r}; one of {ALGORITHMS}")
        self.counterexamples = [tuple(int(a) for a in w) for w in self.counterexamples]
        self.rebuild()

    # -- public ---------------------------------------------------------------------------
    def status(self) -> Questions | Conjecture:
        """Advance as far as the knowledge allows; what the learner waits on now."""
        while True:
            item = self._current
            if isinstance(item, Need):
                unknown = [self.knowledge.question_for(w) for w in item.words
                           if self.knowledge.lookup(w) is None]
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
        """Replay from the knowledge and the counterexamples (after answers were corrected)."""
        assert self.prefix_informative is not None
        impl = KV if self.algorithm == "kv" else _TableLStar
        self._offers = 0
        self._gen = impl(self.n_symbols, self.knowledge, self.prefix_informative).run()
        self._current = next(self._gen)

    # -- internals ------------------------------------------------------------------------

    def _reduce(self, words: list[Word], sequential: bool) -> tuple[Word, ...]:
        """With prefix-informative answers ask only the maximal words: they settle the rest."""
        uniq = list(dict.fromkeys(words))
        if sequential or not self.prefix_informative:
            return tuple(uniq)
        longer = set()
        for w in uniq:
            for i in range(len(w)):
                longer.add(w[:i])
        return tuple(w for w in uniq if w not in longer)


class _TableLStar:
    """Angluin's observation table; rows distinct by construction (RS adds one suffix)."""

    def __init__(self, n_symbols: int, knowledge: Knowledge, prefix_informative: bool) -> None:
        self.n_symbols = n_symbols
        self.knowledge = knowledge
        self.prefix_informative = prefix_informative
        self._S: list[Word] = [()]
        self._E: list[Word] = [()]

    def _m(self, w: Word) -> bool:
        v = self.knowledge.lookup(w)
        assert v is not None, "asked before known"
        return v

    def _row(self, u: Word) -> tuple[bool, ...]:
        return tuple(self._m(u + e) for e in self._E)

    def _fill(self) -> Generator[Need, None, None]:
        words = [s + e for s in self._S for e in self._E]
        words += [(*s, a, *e) for s in self._S for a in range(self.n_symbols) for e in self._E]
        if any(self.knowledge.lookup(w) is None for w in words):
            yield Need(tuple(words))

    def _close(self) -> Generator[Need, None, None]:
        while True:
            yield from self._fill()
            rows = {self._row(s) for s in self._S}
            missing = next(
                ((*s, a) for s in self._S for a in range(self.n_symbols)
                 if self._row((*s, a)) not in rows),
                None,
            )
            if missing is None:
                return
            self._S.append(missing)

    def _hypothesis(self) -> DFA:
        index = {self._row(s): i for i, s in enumerate(self._S)}
        t = np.array([[index[self._row((*s, a))] for a in range(self.n_symbols)]
                      for s in self._S], dtype=np.int64)
        acc = frozenset(i for i, s in enumerate(self._S) if self._m(s))
        return DFA(t, acc, 0, tuple(f"q{i}" for i in range(len(self._S))))

    def _access(self, dfa: DFA, w: Word) -> Word:
        return self._S[dfa.run(w)]

    def run(self) -> Generator[Need | Offer, Word | None, None]:
        yield from self._close()
        hyp = self._hypothesis()
        while True:
            cex = yield Offer(hyp)
            assert cex is not None
            while True:
                if self.knowledge.lookup(cex) is None:
                    yield Need((cex,), sequential=True)
                if self._m(cex) == hyp.accepts(cex):
                    break  # not (or no longer) a counterexample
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

    def _rivest_schapire(self, hyp: DFA, w: Word) -> Generator[Need, None, Word]:
        """The suffix w[i+1:] at a breakpoint where alpha(i) != alpha(i+1)."""
        i = yield from rivest_schapire(self.knowledge, lambda u: self._access(hyp, u), w)
        return w[i + 1:]
