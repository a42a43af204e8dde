"""Every answer a demonstrator gave, by word, and what to believe from them.

A person makes mistakes, and asked the same word again later answers afresh. So an answer is
a *vote*, not a fact: a word's belief is the majority of its votes, and a word is *settled*
once its votes are enough to act on. How many are enough is one rule (:meth:`Ballot.wanted`),
a sequential probability ratio test with the task's own base rate as the prior: a side is
believed once

    prior odds of that side  x  ((1 - e) / e) ** (its lead in votes)  >=  1 / WRONG_SIDE

where e is the demonstrator's estimated error rate (:attr:`Ballot.error_rate`) and the prior
odds are the share of yes and no among the words already settled. What follows:

* a ``no`` usually stands alone — most answers in a needle-like task language are ``no``;
* a ``yes`` is asked once more (more often once the demonstrator has been seen to answer a
  word both ways, the more the rarer a yes is in this task): a ``yes`` reaches furthest
  (completion is permanent, so every extension becomes ``yes``);
* a word whose votes disagree is asked until one side leads by enough (at least two; at most
  :data:`MAX_VOTES` votes, then the majority, ties to the latest vote);
* the empty word's ``yes`` (nothing needs doing at all) needs one vote more;
* a word asked because a hypothesis under test accepts it (:meth:`Ballot.expect_yes`): a
  ``yes`` needs one vote less than another ``yes`` — believing it leaves the hypothesis as it
  is, as not asking would have — and a ``no``, which overturns the hypothesis, is checked like
  an audited one;
* a word put under audit (:meth:`Ballot.audit`: a ``no`` a hypothesis rests on that one slip
  would turn) needs at least two agreeing votes, more where a ``no`` is not the rule;
* a word someone asked to check (:meth:`Ballot.check`: it is part of a contradiction) needs
  one vote more than it has.

Free demonstrations are evidence, not votes: their words are positives that no vote overturns.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

from .knowledge import Answer
from .world import Word

#: no word is asked more often than this. A word whose votes still split this late is one a
#: careless demonstrator got wrong about half the time; at 10% noise a 5-4 split after nine votes
#: was wrong twice in thirty jobs (a false yes, which reaches furthest), so the cap leaves room
#: for the truth to pull ahead: ``benchmarks/effort.py``, task 1 at 10% noise, 7/10 exact DFAs
#: with a cap of 9 and 9/10 with 15, for the same answers at 5% noise.
MAX_VOTES = 15
#: the chance of believing the wrong side of a word that the rule accepts
WRONG_SIDE = 0.002


@dataclass(frozen=True)
class _Odds:
    """What the rule needs to know about the ballot as a whole, computed once per look."""

    careful: bool
    #: log of (1 - e) / e: what one vote of lead is worth
    vote: float
    #: log prior odds of a yes, and of a no, among settled words
    yes: float
    no: float

    def lead(self, side: bool) -> int:
        """Votes of lead that make ``side`` believable (at least one)."""
        prior = self.yes if side else self.no
        need = math.log(1 / WRONG_SIDE) - prior
        return max(1, min(MAX_VOTES, math.ceil(need / self.vote - 1e-9)))


@dataclass
class Ballot:
    votes: dict[Word, list[Answer]] = field(default_factory=dict)
    #: word -> the vote count it must reach (raised by :meth:`check`)
    checks: dict[Word, int] = field(default_factory=dict)
    #: votes that disagreed with the word's earlier votes (a measure of the demonstrator's care)
    disagreements: int = 0
    #: words under audit
    audited: set[Word] = field(default_factory=set)
    #: words asked because a hypothesis under test accepts them
    expected_yes: set[Word] = field(default_factory=set)

    def add(self, answer: Answer) -> None:
        earlier = self.votes.setdefault(answer.word, [])
        if any(a.accepted != answer.accepted for a in earlier):
            self.disagreements += 1
        earlier.append(answer)

    def check(self, words: Iterable[Word]) -> None:
        """Ask each word (that has votes) once more before believing it again."""
        for w in words:
            n = len(self.votes.get(w, ()))
            if n and n < MAX_VOTES:
                self.checks[w] = max(self.checks.get(w, 0), n + 1)

    def audit(self, words: Iterable[Word]) -> None:
        self.audited.update(words)

    def expect_yes(self, words: Iterable[Word]) -> None:
        self.expected_yes.update(words)

    @property
    def careful(self) -> bool:
        """Whether this demonstrator has been seen to make a mistake (a word answered both ways)."""
        return self.disagreements > 0

    @property
    def error_rate(self) -> float:
        """The demonstrator's estimated chance of a wrong answer, under a Beta(1, 19) prior
        (one slip in twenty): how often a word's later votes go against its majority. The first
        vote is left out — it is what made the word be asked again, so counting it would read
        every slip that was caught as two."""
        wrong = total = 0
        for vs in self.votes.values():
            if len(vs) > 1:
                side = self._majority(vs)
                wrong += sum(a.accepted != side for a in vs[1:])
                total += len(vs) - 1
        return (wrong + 1) / (total + 20)

    def odds(self) -> _Odds:
        e = self.error_rate
        yes = no = 1  # Beta(1, 1) on the share of yes among the words a learner asks
        for vs in self.votes.values():
            if self._majority(vs):
                yes += 1
            else:
                no += 1
        return _Odds(self.careful, math.log((1 - e) / e), math.log(yes / no), math.log(no / yes))

    def counts(self, w: Word) -> tuple[int, int]:
        vs = self.votes.get(w, ())
        yes = sum(a.accepted for a in vs)
        return yes, len(vs) - yes

    def wanted(self, w: Word, odds: _Odds | None = None) -> int:
        """How many votes ``w`` needs before it is believed."""
        o = odds or self.odds()
        yes, no = self.counts(w)
        n = yes + no
        if yes and no:
            side = yes > no
            need = n if abs(yes - no) >= max(2, o.lead(side)) else n + 1
        elif yes:
            need = max(2, o.lead(True)) if o.careful else 2
            need -= w in self.expected_yes  # it changes nothing
            need += not w  # the empty word: the task would need nothing at all
        else:  # a no the hypothesis under test did not predict would overturn it
            need = max(2, o.lead(False)) if w in self.audited or w in self.expected_yes else 1
        return min(MAX_VOTES, max(need, self.checks.get(w, 0)))

    def settled(self, w: Word, odds: _Odds | None = None) -> bool:
        return len(self.votes.get(w, ())) >= self.wanted(w, odds)

    def unsettled(self) -> list[Word]:
        """Words that must be asked again, in the order they were first asked."""
        o = self.odds()
        return [w for w in self.votes if not self.settled(w, o)]

    def belief(self, w: Word, odds: _Odds | None = None) -> Answer | None:
        """The answer to believe for a settled word (the latest vote of the majority side)."""
        vs = self.votes.get(w)
        if not vs or not self.settled(w, odds):
            return None
        side = self._majority(vs)
        return next(a for a in reversed(vs) if a.accepted == side)

    def beliefs(self) -> list[Answer]:
        """Believed answers of every settled word, in the order the words were first asked."""
        o = self.odds()
        return [b for w in self.votes if (b := self.belief(w, o)) is not None]

    @staticmethod
    def _majority(vs: list[Answer]) -> bool:
        yes = sum(a.accepted for a in vs)
        return yes * 2 > len(vs) if yes * 2 != len(vs) else vs[-1].accepted
