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

A vote has a voter (a token of their own; one demonstrator's session has one voter, ""), and
is either answered or *shown*: a demonstration the demonstrator chose the way of (free, another
way, recorded) is one yes vote for its word, never more than one per answer however many
demonstrations it holds. So a demonstrated word is believed like an answered yes: once confirmed
by a further vote, asked for as for any yes ("seen again" in a later answer counts too).

Several voters: each one's error rate is estimated on their own votes once they have given a
few (:data:`OWN_RATE_AFTER`), the pooled rate before that, never below :data:`RATE_FLOOR`; a
vote's weight is what it is worth against the pooled rate's vote (one voter: every vote weighs
one, and the rules above are exactly as stated), and a lead is the weights' sum. With
``min_voters`` K a word's belief needs votes from K voters (:meth:`Ballot.short_of_voters`).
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
class Cast:
    """One vote: an answer, its voter, and whether it was shown (a demonstration's word)
    rather than answered."""

    answer: Answer
    voter: str = ""
    shown: bool = False
    #: the input it came with (what a withdrawal names)
    ref: int = -1

    @property
    def accepted(self) -> bool:
        return self.answer.accepted


#: a voter's error rate is their own once this many of their votes can be judged (a vote is
#: judged when it is not its word's first); the pooled rate stands in before that
OWN_RATE_AFTER = 8
#: nobody's estimated error rate goes below this: no voter is taken as infallible
RATE_FLOOR = 0.005


@dataclass(frozen=True)
class _Odds:
    """What the rule needs to know about the ballot as a whole, computed once per look."""

    careful: bool
    #: log of (1 - e) / e for the pooled rate e: what one vote of lead is worth
    vote: float
    #: log prior odds of a yes, and of a no, among settled words
    yes: float
    no: float
    #: each voter's vote, in pooled votes (1.0 for a voter as careful as the pool)
    weights: dict[str, float] = field(default_factory=dict)

    def lead(self, side: bool) -> float:
        """The lead, in pooled votes, that makes ``side`` believable (at least one). Not
        rounded up: one voter's leads are whole votes, and weighed votes' leads need not be."""
        prior = self.yes if side else self.no
        need = math.log(1 / WRONG_SIDE) - prior
        return max(1.0, min(float(MAX_VOTES), need / self.vote))

    def weight(self, voter: str) -> float:
        return self.weights.get(voter, 1.0)


def _log_odds(e: float) -> float:
    e = min(max(e, RATE_FLOOR), 0.49)
    return math.log((1 - e) / e)


@dataclass
class Ballot:
    votes: dict[Word, list[Cast]] = field(default_factory=dict)
    #: word -> the vote count it must reach (raised by :meth:`check`)
    checks: dict[Word, int] = field(default_factory=dict)
    #: words under audit
    audited: set[Word] = field(default_factory=set)
    #: words asked because a hypothesis under test accepts them
    expected_yes: set[Word] = field(default_factory=set)
    #: a word's belief needs votes from this many voters (``min_demonstrators``)
    min_voters: int = 1
    #: votes ever cast on each word, withdrawn ones included (what numbers the next)
    cast: dict[Word, int] = field(default_factory=dict)

    def add(self, answer: Answer, voter: str = "", shown: bool = False, ref: int = -1) -> None:
        self.votes.setdefault(answer.word, []).append(Cast(answer, voter, shown, ref))
        self.cast[answer.word] = self.cast.get(answer.word, 0) + 1

    def next_number(self, w: Word) -> int:
        """The number the next vote on ``w`` has (2: a second; never one a vote had, even a
        withdrawn one's)."""
        return self.cast.get(w, 0) + 1

    def withdraw(self, ref: int) -> list[Word]:
        """Take the votes of input ``ref`` out, as if never cast (a word left with none is
        unasked again); returns their words."""
        words = [w for w, vs in self.votes.items() if any(c.ref == ref for c in vs)]
        for w in words:
            kept = [c for c in self.votes[w] if c.ref != ref]
            if kept:
                self.votes[w] = kept
            else:
                del self.votes[w]
        return words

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
    def disagreements(self) -> int:
        """Votes that disagree with an earlier vote on their word (a measure of the
        demonstrators' care; a withdrawn vote is not one)."""
        n = 0
        for vs in self.votes.values():
            seen: set[bool] = set()
            for c in vs:
                n += (not c.accepted) in seen
                seen.add(c.accepted)
        return n

    @property
    def careful(self) -> bool:
        """Whether a mistake has been seen (a word voted both ways)."""
        return any(len({c.accepted for c in vs}) > 1 for vs in self.votes.values())

    # -- error rates -------------------------------------------------------------------------
    def _judged(self, weights: dict[str, float] | None) -> dict[str, tuple[int, int]]:
        """Per voter: (wrong, judged) over the votes after each word's first, against the
        word's majority (weighted by ``weights``, or one vote each). One voter's first vote is
        left out — it is what made the word be asked again, so counting it would read every
        slip that was caught as two; a word other voters answered too judges every vote
        (else a person whose first answers others go on to check would never be caught)."""
        out: dict[str, list[int]] = {}
        for vs in self.votes.values():
            if len(vs) > 1:
                side = self._majority(vs, weights)
                several = any(c.voter != vs[0].voter for c in vs)
                for c in vs if several else vs[1:]:
                    tally = out.setdefault(c.voter, [0, 0])
                    tally[0] += c.accepted != side
                    tally[1] += 1
        return {v: (t[0], t[1]) for v, t in out.items()}

    @staticmethod
    def _rate(wrong: int, total: int) -> float:
        """Under a Beta(1, 19) prior (one slip in twenty)."""
        return (wrong + 1) / (total + 20)

    @property
    def error_rate(self) -> float:
        """The demonstrators' pooled estimated chance of a wrong answer."""
        judged = self._judged(None).values()
        return self._rate(sum(w for w, _ in judged), sum(t for _, t in judged))

    def voters(self) -> list[str]:
        """Every voter, in the order they first voted."""
        return list(dict.fromkeys(c.voter for vs in self.votes.values() for c in vs))

    def error_rates(self) -> dict[str, float]:
        """Each voter's estimated error rate: their own once :data:`OWN_RATE_AFTER` of their
        votes are judged, the pooled rate before that; at least :data:`RATE_FLOOR`. Judged
        against majorities weighed by a first estimate (one vote each)."""
        rates: dict[str, float] = {}
        weights: dict[str, float] | None = None
        for _ in range(2):  # one vote each, then weighed by the first estimate
            judged = self._judged(weights)
            pooled = self._rate(sum(w for w, _ in judged.values()),
                                sum(t for _, t in judged.values()))
            rates = {v: max(RATE_FLOOR, self._rate(*judged[v])
                            if judged.get(v, (0, 0))[1] >= OWN_RATE_AFTER else pooled)
                     for v in self.voters()}
            if len(rates) < 2:
                break
            weights = {v: _log_odds(e) for v, e in rates.items()}
        return rates

    def odds(self) -> _Odds:
        e = self.error_rate
        unit = _log_odds(e)
        rates = self.error_rates() if len(self.voters()) > 1 else {}
        weights = {v: _log_odds(r) / unit for v, r in rates.items()}
        yes = no = 1  # Beta(1, 1) on the share of yes among the words a learner asks
        for vs in self.votes.values():
            if self._majority(vs, weights):
                yes += 1
            else:
                no += 1
        return _Odds(self.careful, unit, math.log(yes / no), math.log(no / yes), weights)

    # -- a word's votes ----------------------------------------------------------------------
    def counts(self, w: Word) -> tuple[int, int]:
        vs = self.votes.get(w, ())
        yes = sum(c.accepted for c in vs)
        return yes, len(vs) - yes

    def lead(self, w: Word, odds: _Odds | None = None) -> float:
        """The yes votes' weight less the no votes', in pooled votes (one voter: yes - no)."""
        o = odds or self.odds()
        return sum(o.weight(c.voter) * (1 if c.accepted else -1) for c in self.votes.get(w, ()))

    def wanted(self, w: Word, odds: _Odds | None = None) -> float:
        """The lead ``w``'s side needs before it is believed (for one voter: its votes)."""
        o = odds or self.odds()
        yes, no = self.counts(w)
        if yes and no:
            return max(2, o.lead(self.lead(w, o) > 0))
        if yes:
            need = max(2, o.lead(True)) if o.careful else 2
            need -= w in self.expected_yes  # it changes nothing
            return need + (not w)  # the empty word: the task would need nothing at all
        # a no the hypothesis under test did not predict would overturn it
        return max(2, o.lead(False)) if w in self.audited or w in self.expected_yes else 1

    def short_of_voters(self, w: Word) -> set[str]:
        """The voters of ``w`` while it still needs another voter's vote (empty once votes
        from ``min_voters`` voters are in): who can't give the vote it needs."""
        voters = {c.voter for c in self.votes.get(w, ())}
        return voters if len(voters) < self.min_voters else set()

    def settled(self, w: Word, odds: _Odds | None = None) -> bool:
        vs = self.votes.get(w, ())
        if not vs or self.short_of_voters(w):
            return False
        if len(vs) >= MAX_VOTES:
            return True
        if len(vs) < self.checks.get(w, 0):
            return False
        o = odds or self.odds()
        need = self.wanted(w, o)
        if need <= 1 and not self.counts(w)[0]:
            return True  # a no that stands alone stands alone whoever gave it
        return abs(self.lead(w, o)) >= need - 1e-9

    def unsettled(self) -> list[Word]:
        """Words that must be asked again, in the order they were first asked."""
        o = self.odds()
        return [w for w in self.votes if not self.settled(w, o)]

    def belief(self, w: Word, odds: _Odds | None = None) -> Answer | None:
        """The answer to believe for a settled word (the latest vote of the majority side)."""
        vs = self.votes.get(w)
        o = odds or self.odds()
        if not vs or not self.settled(w, o):
            return None
        side = self._majority(vs, o.weights)
        return next(c.answer for c in reversed(vs) if c.accepted == side)

    def beliefs(self) -> list[Answer]:
        """Believed answers of every settled word, in the order the words were first asked."""
        o = self.odds()
        return [b for w in self.votes if (b := self.belief(w, o)) is not None]

    def against(self) -> dict[str, int]:
        """Per voter: their votes against what is believed now (settled words only)."""
        o = self.odds()
        out = dict.fromkeys(self.voters(), 0)
        for w, vs in self.votes.items():
            b = self.belief(w, o)
            if b is not None:
                for c in vs:
                    out[c.voter] += c.accepted != b.accepted
        return out

    @staticmethod
    def _majority(vs: list[Cast], weights: dict[str, float] | None = None) -> bool:
        lead = sum((weights or {}).get(c.voter, 1.0) * (1 if c.accepted else -1) for c in vs)
        return lead > 0 if abs(lead) > 1e-9 else vs[-1].accepted
