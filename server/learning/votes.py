"""Every answer a demonstrator gave, by word, and what to believe from them.

A person makes mistakes, and asked the same word again later answers afresh. So an answer is
a *vote*, not a fact: a word's belief is the majority of its votes, and a word is *settled*
once its votes are enough to act on. How many are enough is one rule (:meth:`Ballot.wanted`):

* a ``no`` stands alone — most answers in a needle-like task language are ``no``;
* a ``yes`` is asked once more (twice more once the demonstrator has been seen to answer a
  word both ways): in a task language a ``yes`` reaches furthest (completion is permanent,
  so every extension becomes ``yes``), and positives are few;
* a word whose votes disagree is asked until one side leads by :meth:`Ballot.lead` votes (at
  most :data:`MAX_VOTES`; then the majority, ties to the latest vote). The lead is the
  sequential probability ratio test's: the smallest L >= 2 with (e / (1 - e))^L <= 0.003
  for the demonstrator's estimated error rate e — 2 for a careful demonstrator, 3 for one who
  slips one answer in ten;
* the empty word's ``yes`` (nothing needs doing at all) needs one vote more;
* a word put under audit (:meth:`Ballot.audit`: an answer a hypothesis rests on that one
  slip would turn) needs as many agreeing votes as the lead;
* a word someone asked to check (:meth:`Ballot.check`: it is part of a contradiction) needs
  one vote more than it has.

Free demonstrations are evidence, not votes: their words are positives that no vote overturns.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from .knowledge import Answer, Word

#: no word is asked more often than this
MAX_VOTES = 9
#: the chance of believing the wrong side of a disputed word that the lead allows
WRONG_SIDE = 0.003


@dataclass
class Ballot:
    votes: dict[Word, list[Answer]] = field(default_factory=dict)
    #: word -> the vote count it must reach (raised by :meth:`check`)
    checks: dict[Word, int] = field(default_factory=dict)
    #: votes that disagreed with the word's earlier votes (a measure of the demonstrator's care)
    disagreements: int = 0
    #: votes asked only to check an earlier one
    rechecks: int = 0
    #: words under audit
    audited: set[Word] = field(default_factory=set)

    def add(self, answer: Answer) -> None:
        earlier = self.votes.setdefault(answer.word, [])
        if earlier:
            self.rechecks += 1
            if any(a.accepted != answer.accepted for a in earlier):
                self.disagreements += 1
        earlier.append(answer)

    def check(self, words: Iterable[Word]) -> None:
        """Ask each word (that has votes) once more before believing it again."""
        for w in words:
            n = len(self.votes.get(w, ()))
            if n and n < MAX_VOTES:
                self.checks[w] = max(self.checks.get(w, 0), n + 1)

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
                yes = sum(a.accepted for a in vs)
                side = yes * 2 > len(vs) if yes * 2 != len(vs) else vs[-1].accepted
                wrong += sum(a.accepted != side for a in vs[1:])
                total += len(vs) - 1
        return (wrong + 1) / (total + 20)

    def lead(self) -> int:
        e = self.error_rate
        ratio = e / (1 - e)
        lead = 2
        while ratio ** lead > WRONG_SIDE and lead < MAX_VOTES:
            lead += 1
        return lead

    def audit(self, words: Iterable[Word]) -> None:
        self.audited.update(words)

    def counts(self, w: Word) -> tuple[int, int]:
        vs = self.votes.get(w, ())
        yes = sum(a.accepted for a in vs)
        return yes, len(vs) - yes

    def wanted(self, w: Word) -> int:
        """How many votes ``w`` needs before it is believed."""
        yes, no = self.counts(w)
        n = yes + no
        if yes and no:
            need = n if abs(yes - no) >= self.lead() else n + 1
        elif yes:
            need = self.lead() + 1 if self.careful else 2
            need += not w  # the empty word: the task would need nothing at all
        else:
            need = self.lead() if w in self.audited else 1
        return min(MAX_VOTES, max(need, self.checks.get(w, 0)))

    def settled(self, w: Word) -> bool:
        return len(self.votes.get(w, ())) >= self.wanted(w)

    def unsettled(self) -> list[Word]:
        """Words that must be asked again, in the order they were first asked."""
        return [w for w in self.votes if not self.settled(w)]

    def belief(self, w: Word) -> Answer | None:
        """The answer to believe for a settled word (the latest vote of the majority side)."""
        vs = self.votes.get(w)
        if not vs or not self.settled(w):
            return None
        yes, no = self.counts(w)
        side = yes > no if yes != no else vs[-1].accepted
        return next(a for a in reversed(vs) if a.accepted == side)

    def beliefs(self) -> list[Answer]:
        """Believed answers of every settled word, in the order the words were first asked."""
        return [b for w in self.votes if (b := self.belief(w)) is not None]
