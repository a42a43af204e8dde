"""What a generator-driven learner yields to its driver (:class:`~server.learning.lstar.LStar`).

A learning algorithm is a generator: it yields :class:`Need` when it waits on membership
answers (read back from the knowledge once they are known) and :class:`Offer` when it has a
hypothesis; the driver sends a counterexample back for an offer. Algorithms branch only on
answer *values*, never on whether an answer happened to be known already, so replaying the
same answers always reaches the same state.
"""

from __future__ import annotations

from dataclasses import dataclass

from .dfa import DFA

Word = tuple[int, ...]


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
