"""A discrimination-tree learner (Kearns–Vazirani / observation pack) for the non-blocking driver.

States are the leaves of a discrimination tree; each inner node holds a discriminator e and
sends a word u to the child named by its *outcome* on e. Transitions are found by sifting
``access(q)·a`` down the tree, one question per node on its path, and never beyond: unlike an
L* table, a row costs only as many questions as its depth. Counterexamples are analysed with
Rivest–Schapire's binary search, which names one transition that goes to the wrong state and
the suffix ``v`` that proves it; that leaf is split by ``v`` and only the transitions that
went to it are sifted again.

With prefix-informative answers (task-like knowledge with ``completed_at``, or an oracle that
reports the label of every prefix) one question about ``u·e`` tells the label of every
``u·e[:j]``, and the outcome at a node is that whole label vector: a node may then have many
children, and a vector seen for the first time is a new state found without a counterexample.

The first hypothesis is Kearns–Vazirani's one-state automaton (one question, m(ε)); with
prefix-informative answers the first counterexample (on the tasks: the free demonstration,
cut where it completes) then becomes the root's discriminator, so the states that complete
it at different points are told apart at one question each. For general languages every
Rivest–Schapire suffix is extended by its counterexample (more labels, same one question).

Sifting runs in synchronous rounds (every pending transition moves one node per round) so the
order in which states are found depends on answers only, never on which answers happened to
be known already: a learner replayed from stored answers ends up in the same state.
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass, field

import numpy as np

from .dfa import DFA
from .knowledge import Knowledge
from .steps import Need, Offer, rivest_schapire
from .world import Word

Outcome = tuple[bool, ...]
Step = Generator[Need | Offer, Word | None, None]


@dataclass(eq=False)
class _Node:
    """An inner node (``disc`` set) or a leaf (``state`` >= 0)."""

    disc: Word | None = None
    state: int = -1
    children: dict[Outcome, _Node] = field(default_factory=dict)
    parent: _Node | None = None
    depth: int = 0


class KV:
    """The algorithm; drive it with :meth:`run` (see :class:`~server.learning.lstar.LStar`)."""

    def __init__(self, n_symbols: int, knowledge: Knowledge, prefix_informative: bool) -> None:
        self.n_symbols = n_symbols
        self.knowledge = knowledge
        self.prefix_informative = prefix_informative
        self.access: list[Word] = []
        self.leaves: list[_Node] = []
        self.succ: list[list[_Node | None]] = []
        self.root = _Node(disc=())

    # -- answers ----------------------------------------------------------------------------
    def _m(self, w: Word) -> bool:
        v = self.knowledge.lookup(w)
        assert v is not None, "asked before known"
        return v

    def _probe_words(self, u: Word, e: Word) -> list[Word]:
        if self.prefix_informative:
            return [u + e[:j] for j in range(len(e) + 1)]
        return [u + e]

    def _outcome(self, u: Word, e: Word) -> Outcome:
        return tuple(self._m(w) for w in self._probe_words(u, e))

    def _unknown(self, words: list[Word]) -> list[Word]:
        return [w for w in words if self.knowledge.lookup(w) is None]

    # -- tree -------------------------------------------------------------------------------
    def _new_state(self, access: Word, parent: _Node, outcome: Outcome) -> tuple[int, _Node]:
        q = len(self.access)
        leaf = _Node(state=q, parent=parent, depth=parent.depth + 1)
        parent.children[outcome] = leaf
        self.access.append(access)
        self.leaves.append(leaf)
        self.succ.append([None] * self.n_symbols)
        return q, leaf

    def _sift(self, jobs: list[tuple[int, int, _Node]]) -> Generator[Need, None, None]:
        """Sift transitions (state, symbol) from the given nodes down to leaves."""
        pending = list(jobs)
        while pending:
            words: list[Word] = []
            for q, a, node in pending:
                assert node.disc is not None
                words += self._probe_words(self.access[q] + (a,), node.disc)
            unknown = self._unknown(words)
            if unknown:
                yield Need(tuple(unknown))
            nxt: list[tuple[int, int, _Node]] = []
            for q, a, node in pending:
                assert node.disc is not None
                u = self.access[q] + (a,)
                out = self._outcome(u, node.disc)
                child = node.children.get(out)
                if child is None:  # a behaviour no state has: a new state
                    r, child = self._new_state(u, node, out)
                    nxt += [(r, b, self.root) for b in range(self.n_symbols)]
                if child.disc is None:
                    self.succ[q][a] = child
                else:
                    nxt.append((q, a, child))
            pending = nxt

    def _hypothesis(self) -> DFA:
        t = np.array([[self._leaf(q, a).state for a in range(self.n_symbols)]
                      for q in range(len(self.access))], dtype=np.int64)
        acc = frozenset(q for q, u in enumerate(self.access) if self._m(u))
        return DFA(t, acc, 0, tuple(f"q{q}" for q in range(len(self.access))))

    def _leaf(self, q: int, a: int) -> _Node:
        node = self.succ[q][a]
        assert node is not None and node.disc is None
        return node

    # -- the algorithm ----------------------------------------------------------------------
    def run(self) -> Step:
        if self.knowledge.lookup(()) is None:
            yield Need(((),))
        self._new_state((), self.root, (self._m(()),))
        # Kearns–Vazirani's first hypothesis: one state with self-loops, from m(ε) alone.
        t = np.zeros((1, self.n_symbols), dtype=np.int64)
        hyp = DFA(t, frozenset({0}) if self._m(()) else frozenset(), 0, ("q0",))
        first = True
        while True:
            cex = yield Offer(hyp)
            assert cex is not None
            while True:
                if self.knowledge.lookup(cex) is None:
                    yield Need((cex,), sequential=True)
                if self._m(cex) == hyp.accepts(cex):
                    break  # not (or no longer) a counterexample
                if first:
                    first = False
                    if self.prefix_informative:
                        # the first counterexample becomes the root's discriminator: its
                        # prefix labels split states many ways at one question per word
                        unknown = self._unknown(self._probe_words((), cex))
                        if unknown:
                            yield Need(tuple(unknown))
                        root = cex
                        if self.knowledge.task_like and self._m(cex):
                            # nothing after completion tells anything: cut at completion
                            root = cex[:next(j for j in range(len(cex) + 1) if self._m(cex[:j]))]
                        self.root = _Node(disc=root)
                        leaf = _Node(state=0, parent=self.root, depth=1)
                        self.root.children[self._outcome((), root)] = leaf
                        self.leaves[0] = leaf
                    yield from self._sift([(0, a, self.root) for a in range(self.n_symbols)])
                    hyp = self._hypothesis()
                    continue
                yield from self._split(hyp, cex)
                hyp = self._hypothesis()

    def _split(self, hyp: DFA, w: Word) -> Generator[Need, None, None]:
        """Rivest–Schapire: find the wrong transition, split its target leaf, re-sift."""

        lo = yield from rivest_schapire(self.knowledge, lambda u: self.access[hyp.run(u)], w)
        p = hyp.run(w[:lo])
        a = w[lo]
        v = w[lo + 1:]
        if self.prefix_informative and not self.knowledge.task_like:
            # General languages: w's labels after v cost nothing more and split far more
            # states (with task-like answers everything after completion is True: no gain).
            v = v + w
        old = self._leaf(p, a)
        u_old = self.access[old.state]
        u_new = self.access[p] + (a,)
        unknown = self._unknown(self._probe_words(u_old, v) + self._probe_words(u_new, v))
        if unknown:
            yield Need(tuple(unknown))
        o_old, o_new = self._outcome(u_old, v), self._outcome(u_new, v)
        assert o_old != o_new, "Rivest–Schapire suffix does not separate"
        # the leaf becomes an inner node; the old state moves to a child leaf
        node, q_old = old, old.state
        node.disc, node.state = v, -1
        leaf = _Node(state=q_old, parent=node, depth=node.depth + 1)
        node.children = {o_old: leaf}
        self.leaves[leaf.state] = leaf
        jobs = [(q, b, node) for q in range(len(self.access)) for b in range(self.n_symbols)
                if self.succ[q][b] is node]
        yield from self._sift(jobs)
