"""Whether a trained hypothesis holds: the words its policy's rollouts (its own, hotter and
forced-deviation ones) visit, asked where unknown, give the success ratio and may disagree
with it; below kappa, a bounded search of one-symbol edits of the positive words."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .dfa import DFA
from .evaluate import success_ratio
from .ledger import Iteration
from .protocol import Step
from .world import N_SYMBOLS, Word

if TYPE_CHECKING:
    from .atig import AtigSession


def shortlex(w: Word) -> tuple[int, Word]:
    return len(w), w


class ConjectureCheck:
    """The counterexample hunt for ``session``'s hypotheses; it keeps what the search asked."""

    def __init__(self, session: AtigSession) -> None:
        self.s = session
        self.searched = False
        self.search_asked: list[Word] = []

    def check(self, it: Iteration) -> Step | None:
        """The conjecture check: the rollouts' words asked where unknown (a bounded number
        per iteration, all waited for), then the success ratio; a disagreement closes ``it``."""
        s = self.s
        own, candidates = s.policies.check_words(it)
        pending = [w for w in it.check_asked if s.knowledge.lookup(w) is None]
        if pending:
            return s.ask(tuple(pending), "conjecture check")
        budget = s.params.max_check_questions - it.check_questions
        unknown = [w for w, _ in candidates if s.knowledge.lookup(w) is None]
        sources = dict(candidates)
        if unknown and budget > 0:
            batch = tuple(unknown[:budget])
            it.check_questions += len(batch)
            it.check_asked.extend(batch)
            for w in batch:
                s.asked_for.setdefault(w, f"conjecture check: {sources[w]}")
            return s.ask(batch, "conjecture check")
        hyp = it.hypothesis
        assert hyp is not None
        it.success_ratio = success_ratio(own, s.judge(hyp))
        s.refuted(hyp, sources, sources)
        return None

    def search(self, hyp: DFA) -> Step | None:
        """Bounded search: one-symbol edits of the positive words, asked where unknown."""
        s, source = self.s, "counterexample search"
        pending = [w for w in self.search_asked if s.knowledge.lookup(w) is None]
        if pending:
            return s.ask(tuple(pending), source)
        if self.searched:
            s.refuted(hyp, sorted(self.search_asked, key=shortlex), source)
            return None
        cands: dict[Word, None] = {}
        for w in s.beliefs.free_words + [a.word for a in s.knowledge.answers.values() if a.accepted]:
            for i in range(len(w) + 1):
                for a in range(N_SYMBOLS):
                    cands.setdefault((*w[:i], a, *w[i:]), None)
                    if i < len(w):
                        cands.setdefault((*w[:i], a, *w[i + 1:]), None)
                if i < len(w):
                    cands.setdefault(w[:i] + w[i + 1:], None)
        ordered = sorted(cands, key=shortlex)
        if s.refuted(hyp, ordered, source):
            return None
        unknown = [w for w in ordered if s.knowledge.lookup(w) is None]
        self.searched = True
        if unknown:
            batch = tuple(unknown[: s.params.search_questions])
            self.search_asked.extend(batch)
            return s.ask(batch, source)
        return None
