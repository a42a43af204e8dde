"""What a generator-driven learner yields to its driver (:class:`~server.learning.lstar.LStar`).

A learning algorithm is a generator: it yields :class:`Need` when it waits on membership
answers (read back from the knowledge once they are known) and :class:`Offer` when it has a
hypothesis; the driver sends a counterexample back for an offer. Algorithms branch only on
answer *values*, never on whether an answer happened to be known already, so replaying the
same answers always reaches the same state.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass

from .dfa import DFA
from .knowledge import Knowledge
from .world import Word


@dataclass(frozen=True)
class Need:
    """Membership answers the algorithm waits on."""

    words: tuple[Word, ...]
    #: each answer decides the next question (a binary search): don't drop prefixes
    sequential: bool = False


@dataclass(frozen=True)
class Offer:
    """A hypothesis; the driver answers with a counterexample word."""

    dfa: DFA


def rivest_schapire(knowledge: Knowledge, access: Callable[[Word], Word],
                    w: Word) -> Generator[Need, None, int]:
    """Rivest–Schapire's binary search over a counterexample ``w``.

    alpha(i) is the answer for access(w[:i]) + w[i:], where ``access`` maps a prefix to the
    access word of the hypothesis state it reaches: alpha(0) is w's own answer and
    alpha(len w) the hypothesis's, which differ. Returns a breakpoint i with
    alpha(i) != alpha(i + 1), asking one question per halving.
    """
    lo, hi = 0, len(w)
    a_lo = knowledge.lookup(w)
    assert a_lo is not None, "asked before known"
    while hi - lo > 1:
        mid = (lo + hi) // 2
        word = access(w[:mid]) + w[mid:]
        if knowledge.lookup(word) is None:
            yield Need((word,), sequential=True)
        if knowledge.lookup(word) == a_lo:
            lo = mid
        else:
            hi = mid
    return lo
