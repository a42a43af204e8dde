"""What a session believes: the demonstrator's votes (:mod:`.votes`) settled into the
knowledge L* reads, and the words to put to the demonstrator again."""

from __future__ import annotations

from collections.abc import Callable, Iterable

from .knowledge import Answer, Conflict, Knowledge
from .ledger import Ledger
from .protocol import AskAgain
from .votes import MAX_VOTES, Ballot
from .world import Word


class Beliefs:
    """The ballot's settled answers, believed in ``knowledge`` after the free demonstrations'
    words (never asked again); ``rebuilt`` is called whenever the knowledge starts over."""

    def __init__(self, knowledge: Knowledge, rebuilt: Callable[[], None]) -> None:
        self.knowledge = knowledge
        self.ballot = Ballot()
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
                words = [w for w in c.words if w not in self.free_words]
                self.ballot.check(words)
                self.ask_again_because(words, "your answers contradict each other: " + c.reason)
            if self.ballot.checks == before:  # nothing left to ask: the rest stay unbelieved
                return found
            rebuild = True
        return found

    def _rebuild_knowledge(self, beliefs: list[Answer]) -> list[Conflict]:
        """Start the knowledge over: free demonstrations first, then the beliefs the ballot is
        surest of; returns the beliefs that contradict those before them."""
        self.knowledge.replace([Answer(w, True) for w in self.free_words])
        margin = {a.word: abs(y - n) for a in beliefs for y, n in [self.ballot.counts(a.word)]}
        order = sorted(range(len(beliefs)), key=lambda i: -margin[beliefs[i].word])
        conflicts = [c for i in order if beliefs[i].word not in self.free_words
                     and (c := self.knowledge.record(beliefs[i])) is not None]
        self._rebuilt()
        return conflicts

    def ask_again_because(self, words: Iterable[Word], reason: str) -> None:
        for w in words:
            self.check_reasons.setdefault(w, reason)

    def ask_again(self) -> AskAgain | None:
        """The words to put to the demonstrator once more before anything else, if any."""
        again = self.ballot.unsettled()
        if not again:
            return None
        return AskAgain(tuple(again), tuple(len(self.ballot.votes[w]) + 1 for w in again),
                        tuple(self._reason_again(w) for w in again))

    def _reason_again(self, w: Word) -> str:
        reason = self.check_reasons.get(w)
        if reason is not None:
            return reason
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
