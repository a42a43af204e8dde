"""What a session believes: the demonstrators' votes (:mod:`.votes`) settled into the
knowledge L* reads, and the words to put to them again.

A demonstrated word (a free demonstration's, another way's, a recorded one's) is a shown vote
for its word, believed once confirmed like any yes; until then nothing rests on it. A word the
other evidence already implies needs no confirming question. Sessions with no task inference
(the baselines, IRL alone) have nothing to confirm against: ``trust_shown`` takes their
demonstrated words as the positives they were before any vote.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from .knowledge import Answer, Conflict, Knowledge
from .ledger import Ledger
from .protocol import AskAgain
from .votes import MAX_VOTES, Ballot
from .world import Word


class Beliefs:
    """The ballot's settled answers, believed in ``knowledge`` (after the demonstrated words,
    with ``trust_shown``); ``rebuilt`` is called whenever the knowledge starts over."""

    def __init__(self, knowledge: Knowledge, rebuilt: Callable[[], None],
                 trust_shown: bool = False, min_voters: int = 1) -> None:
        self.knowledge = knowledge
        self.ballot = Ballot(min_voters=min_voters)
        self.trust_shown = trust_shown
        #: the words demonstrations showed (free, another way, recorded), in the order shown
        self.free_words: list[Word] = []
        #: why a word is asked again (shown to the demonstrator)
        self.check_reasons: dict[Word, str] = {}
        self._believed: list[Answer] = []
        self._rebuilt = rebuilt
        #: a restore is feeding the stored inputs back: it settles once, after them
        self.replaying = False

    def settle(self, rebuild: bool = False) -> list[Conflict]:
        """Bring the knowledge in line with the ballot's beliefs; contradictions send their
        words back to the demonstrator (one more vote each)."""
        if self.replaying:
            return []
        found: list[Conflict] = []
        for _ in range(4 * MAX_VOTES):  # each round either ends or adds a vote requirement
            beliefs = self.ballot.beliefs()
            grown = beliefs[:len(self._believed)] == self._believed  # only new beliefs added
            if not rebuild and grown:
                conflicts = [c for a in beliefs[len(self._believed):]
                             if (c := self.knowledge.record(a)) is not None]
                self._believed = beliefs
                if not conflicts:
                    return found
            else:
                conflicts = self._rebuild_knowledge(beliefs)
                self._believed = beliefs
            found.extend(conflicts)
            before = dict(self.ballot.checks)
            for c in conflicts:
                words = [w for w in c.words if not self.trusted(w)]
                self.ballot.check(words)
                self.ask_again_because(words, "your answers contradict each other: " + c.reason)
            if self.ballot.checks == before:  # nothing left to ask: the rest stay unbelieved
                return found
            rebuild = True
        return found

    def _rebuild_knowledge(self, beliefs: list[Answer]) -> list[Conflict]:
        """Start the knowledge over: free demonstrations first, then the beliefs the ballot is
        surest of; returns the beliefs that contradict those before them."""
        self.knowledge.replace([Answer(w, True) for w in self.free_words if self.trust_shown])
        odds = self.ballot.odds()
        margin = {a.word: abs(self.ballot.lead(a.word, odds)) for a in beliefs}
        order = sorted(range(len(beliefs)), key=lambda i: -margin[beliefs[i].word])
        conflicts = [c for i in order if not self.trusted(beliefs[i].word)
                     and (c := self.knowledge.record(beliefs[i])) is not None]
        self._rebuilt()
        return conflicts

    def trusted(self, w: Word) -> bool:
        """A demonstrated word taken as it is (``trust_shown``), never asked."""
        return self.trust_shown and w in self.free_words

    def show(self, words: Iterable[Word], voter: str = "", ref: int = -1) -> None:
        """Words one input's demonstrations showed: one shown vote each, however many
        demonstrations showed it (then :meth:`settle`)."""
        for w in dict.fromkeys(words):
            if w not in self.free_words:
                self.free_words.append(w)
            if not self.trust_shown:
                self.ballot.add(Answer(w, True), voter, shown=True, ref=ref)

    def keep_shown(self, words: set[Word]) -> None:
        """After a withdrawal: the demonstrated words still shown by some demonstration."""
        self.free_words = [w for w in self.free_words if w in words]

    def implied(self, w: Word) -> bool:
        """Only shown, and the other evidence already says it completes the task: nothing to
        ask (a word with a completing prefix, say)."""
        vs = self.ballot.votes.get(w, ())
        return bool(vs) and all(c.shown for c in vs) and self.knowledge.lookup(w) is True

    def unsettled(self) -> list[Word]:
        """The words to ask again: the ballot's unsettled ones, less those implied."""
        return [w for w in self.ballot.unsettled() if not self.implied(w)]

    def believed_shown(self) -> list[Word]:
        """The demonstrated words believed to complete the task."""
        return [w for w in self.free_words if self.knowledge.lookup(w) is True]

    def has_positive(self) -> bool:
        """Whether anything believed completes the task."""
        return any(a.accepted for a in self.knowledge.answers.values()) \
            or bool(self.believed_shown())

    def unconfirmed(self) -> list[Word]:
        """Demonstrated words nothing confirmed yet (what no DFA may rest on)."""
        return [w for w in self.free_words if not self.trusted(w)
                and w in self.ballot.votes and self.knowledge.lookup(w) is None]

    def rests_on(self, w: Word) -> str:
        """What a believed positive rests on, in words: its votes, and how many people gave
        them."""
        vs = self.ballot.votes.get(w, ())
        if self.trusted(w):
            return "shown (taken as given)"
        if not vs or self.ballot.belief(w) is None:
            return "implied by the others"
        shown = sum(c.shown for c in vs)
        yes = sum(c.accepted and not c.shown for c in vs)
        no = len(vs) - shown - yes
        people = len({c.voter for c in vs})
        parts = [f"shown {shown}" if shown else "", f"{yes} yes" if yes else "",
                 f"{no} no" if no else ""]
        return " + ".join(p for p in parts if p) + (f" from {people} people" if people > 1 else "")

    def ask_again_because(self, words: Iterable[Word], reason: str) -> None:
        for w in words:
            self.check_reasons.setdefault(w, reason)

    def ask_again(self) -> AskAgain | None:
        """The words to put to the demonstrator once more before anything else, if any."""
        again = self.unsettled()
        if not again:
            return None
        return AskAgain(tuple(again), tuple(self.ballot.next_number(w) for w in again),
                        tuple(self._reason_again(w) for w in again),
                        tuple(tuple(sorted(self.ballot.short_of_voters(w))) for w in again))

    def _reason_again(self, w: Word) -> str:
        reason = self.check_reasons.get(w)
        if reason is not None:
            return reason
        vs = self.ballot.votes[w]
        if self.ballot.short_of_voters(w):
            k = self.ballot.min_voters
            return (f"this job wants answers from {k} different people on every word it "
                    f"relies on; {len({c.voter for c in vs})} answered this one so far")
        if all(c.shown for c in vs):
            return ("a demonstration went this way; the learner relies on a demonstration "
                    "only once someone confirms that this way completes the task")
        yes, no = self.ballot.counts(w)
        if yes and no:
            return f"your answers to this word disagree ({yes} yes, {no} no)"
        return "a yes reaches far (every longer word completes too): please check it"

    def restore(self, ledger: Ledger) -> None:
        """What the ledger says was audited, expected and asked again (then :meth:`settle`)."""
        self.ballot.audit(ledger.audited)
        self.ballot.expect_yes(ledger.expected_yes)
        for w, n in ledger.checks:
            self.ballot.checks[w] = max(self.ballot.checks.get(w, 0), n)
        for w, r in ledger.check_reasons:
            self.check_reasons.setdefault(w, r)

    def stored(self) -> dict[str, list]:
        """The :class:`~.ledger.Ledger` fields it restores from."""
        b = self.ballot
        return {"audited": sorted(b.audited), "expected_yes": sorted(b.expected_yes),
                "checks": list(b.checks.items()), "check_reasons": list(self.check_reasons.items())}
