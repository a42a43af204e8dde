"""Before a DFA is final: what the session asks once a hypothesis passed its conjecture check.

In order: an audit of the ``no`` answers a slip would hide behind, the "another way?"
question (or, without it, demonstrations from where the hypothesis's way is hardest), then a
conformance test of the ways it accepts (and, without the question, the W-method). Each may
find a counterexample; :meth:`FinalChecks.confirmed_by` says in words what a final DFA rests on.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import islice
from typing import TYPE_CHECKING

from .conformance import accepted_ways, w_method
from .dfa import DFA
from .ledger import Alternative, Iteration
from .protocol import AskAlternative, AskDemonstration, AskMembership, Finished, Step
from .world import Word

if TYPE_CHECKING:
    from .atig import AtigSession

#: ``no`` answers audited before a demonstrator's first slip when "another way?" follows
#: (:meth:`FinalChecks.audit`)
SPOT_CHECKS = 4


def is_subsequence(small: Sequence[int], big: Sequence[int]) -> bool:
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


class FinalChecks:
    """The checks of a hypothesis whose policy's success ratio is above kappa, for
    ``session``; it keeps the "another way?" questions asked."""

    def __init__(self, session: AtigSession) -> None:
        self.s = session
        self.params = session.params
        self.alternatives: list[Alternative] = []
        #: the input that answered each alternative question, by its ref
        self._answers: dict[int, int] = {}

    def next(self, hyp: DFA, it: Iteration) -> Step | None:
        """What to ask before ``hyp`` is final; None when nothing is left (unless one of the
        checks found a counterexample: then ``it`` is closed)."""
        if self.audit(hyp):
            return self.s.beliefs.ask_again()
        # first "another way?" (a way it misses comes with its demonstration, a
        # counterexample for free), then, once the demonstrator says there is none,
        # whether the ways it accepts are ways (and the W-method, without the question)
        return self.alternative(hyp, it) or self.probe(it) or self.conformance(hyp, it)

    def audit(self, hyp: DFA) -> bool:
        """Audit the ``no`` answers to words that contain a known way of completing the task
        (a believed positive as a subsequence) — with any number of subgoals more once this
        demonstrator has been seen to slip, with one more before that. In a task whose
        completions tolerate extra subgoals those words are the positives a slip turns into a
        missing path (a ``no`` makes every prefix ``no`` too), and no other answer
        contradicts such a slip. Before a first slip, with the "another way?" question to
        come (it asks for just the way such a slip hides), only the shortest
        :data:`SPOT_CHECKS` are audited: a spot check of the demonstrator's care, not a
        second vote on every answer. True if it asked for anything."""
        beliefs, answers = self.s.beliefs, self.s.knowledge.answers
        known = [*beliefs.believed_shown(), *(w for w, a in answers.items() if a.accepted)]
        # each as the hypothesis completes it (a yes to a longer word shows the shorter way)
        positives = {w[:k] if (k := hyp.first_acceptance(w)) is not None else w for w in known}
        careful = beliefs.ballot.careful
        extra = len(max(answers, key=len, default=())) if careful else 1
        words = [w for w, a in answers.items()
                 if not a.accepted
                 and any(0 < len(w) - len(q) <= extra and is_subsequence(q, w) for q in positives)]
        if not careful and self.params.alternative_query:
            words = sorted(words, key=len)[:SPOT_CHECKS]
        words = [w for w in words if w not in beliefs.ballot.audited]
        beliefs.ballot.audit(words)
        beliefs.ask_again_because(words, "checking a no: the word contains a way of completing the task")
        return bool(beliefs.unsettled())

    def alternative(self, hyp: DFA, it: Iteration) -> AskAlternative | None:
        """The "another way?" question for this hypothesis, unless it was answered "none"
        for an equivalent one or the question budget is spent."""
        if not self.params.alternative_query:
            return None
        for a in self.alternatives:
            if a.none and a.hypothesis.equivalent(hyp):
                return None
        pending = [a for a in self.alternatives if a.answered is False]
        if pending:
            return AskAlternative(pending[0].index, pending[0].iteration, pending[0].hypothesis)
        if len(self.alternatives) >= self.params.max_alternatives:
            return None
        a = Alternative(len(self.alternatives), it.index, hyp)
        self.alternatives.append(a)
        return AskAlternative(a.index, a.iteration, hyp)

    def slot(self, index: int) -> Alternative:
        """Alternative question ``index``; a placeholder until the ledger names its hypothesis
        (a restore replays the answers before it reads the ledger)."""
        while len(self.alternatives) <= index:
            self.alternatives.append(
                Alternative(len(self.alternatives), -1, DFA.reject_all(self.s.world.n_symbols)))
        return self.alternatives[index]

    def answered(self, index: int, words: list[Word], ref: int = -1) -> None:
        """Alternative question ``index`` was answered with the ways of ``words`` (none: there
        is no other way), by input ``ref``."""
        a = self.slot(index)
        a.answered, a.none = True, not words
        a.words.extend(words)
        self._answers[ref] = index

    def withdrawn(self, ref: int) -> None:
        """Input ``ref`` was taken back: if it answered an alternative question, that question
        is open again."""
        index = self._answers.pop(ref, None)
        if index is not None:
            a = self.slot(index)
            a.answered, a.none, a.words = False, False, []

    def shown_by(self, word: Word) -> str | None:
        """The alternative question whose answer showed ``word``, as a counterexample source."""
        return next((f"alternative {a.index}" for a in self.alternatives if word in a.words), None)

    def probe(self, it: Iteration) -> AskDemonstration | None:
        """Without the "another way?" question: demonstrations from where the hypothesis's way
        is longest or can't be done at all (``probe_demonstrations`` per hypothesis). A
        demonstrator who knows another way takes it there, and a way the hypothesis rejects
        is a counterexample for free — the policy, trained on its own way, never shows it."""
        p = self.params
        if p.alternative_query or p.probe_demonstrations == 0:
            return None
        if it.probe_from is None:
            it.probe_from = self.s.free_requested
        k = self.s.free_requested - it.probe_from
        if k >= p.probe_demonstrations:
            return None
        starts = self.s.policies.hard_starts(it)
        if k >= len(starts):
            return None
        it.probes_asked = k + 1
        return AskDemonstration(self.s.free_requested, p.demonstrations_per_request, starts[k])

    def conformance(self, hyp: DFA, it: Iteration) -> AskMembership | Finished | None:
        """Test the hypothesis beyond the policy's words (:mod:`.conformance`): the ways it
        accepts that nothing known covers (``conformance_questions`` per iteration), and,
        without the "another way?" question, the W-method suite for ``extra_states``
        (``w_method_questions``). A disagreement is a counterexample."""
        s, knowledge = self.s, self.s.knowledge
        unknown = knowledge.lookup
        pending = [w for w in it.conformance_asked if unknown(w) is None]
        if pending:
            return s.ask(tuple(pending), "conformance test")
        if s.refuted(hyp, it.conformance_asked, "conformance test"):
            return None
        p = self.params
        if it.ways_asked < p.conformance_questions:
            known = [*s.beliefs.believed_shown(), *knowledge.answers]
            finer = any(c.source == "conformance test" for c in s.counterexamples)
            ways = (w for w in accepted_ways(hyp, known, knowledge.is_executable, finer)
                    if unknown(w) is None and w not in it.conformance_asked)
            fresh = list(islice(ways, p.conformance_questions - it.ways_asked))
            if fresh:
                it.ways_asked += len(fresh)
                it.conformance_asked.extend(fresh)
                s.beliefs.ballot.expect_yes(fresh)
                return s.ask(tuple(fresh), "conformance test")
        if p.alternative_query or it.suite_asked >= p.w_method_questions:
            return None
        suite = [knowledge.question_for(w) for w in w_method(hyp, p.extra_states)]
        fresh = list(dict.fromkeys(w for w in suite if unknown(w) is None
                                   and w not in it.conformance_asked))
        it.suite_left = len(fresh) > p.w_method_questions - it.suite_asked
        fresh = fresh[:p.w_method_questions - it.suite_asked]
        if not fresh:
            return None
        it.suite_asked += len(fresh)
        it.conformance_asked.extend(fresh)
        return s.ask(tuple(fresh), "conformance test (W-method)")

    def confirmed_by(self, hyp: DFA) -> str:
        """What a final ``hyp`` rests on beyond the conjecture check, in words."""
        p = self.params
        parts = ["the conjecture check (policy and exploration rollouts)"]
        it = self.s.iterations[-1] if self.s.iterations else None
        if it is not None and it.ways_asked:
            parts.append(f"a conformance test of {it.ways_asked} accepted ways")
        if it is not None and it.probes_asked:
            parts.append(f"{it.probes_asked} demonstrations from where its way is hardest")
        if it is not None and not p.alternative_query and it.suite_asked:
            parts.append(f"W-method: {'budget spent after' if it.suite_left else 'complete up to'}"
                         f" {p.extra_states} extra states ({it.suite_asked} questions)")
        if any(a.none and a.hypothesis.equivalent(hyp) for a in self.alternatives):
            parts.append("the demonstrator: no other way")
        elif p.alternative_query:
            parts.append(f"{len(self.alternatives)} alternative questions (budget spent)")
        if self.s.beliefs.ballot.audited:
            parts.append(f"{len(self.s.beliefs.ballot.audited)} audited answers")
        beliefs = self.s.beliefs
        shown = [w for w in beliefs.believed_shown() if hyp.completes(w)]
        answered = [w for w, a in self.s.knowledge.answers.items()
                    if a.accepted and w not in shown]
        rests = [f"{list(w)} {beliefs.rests_on(w)}" for w in shown]
        if answered:
            rests.append(f"{len(answered)} words answered yes (each believed on the votes "
                         "the ballot wants)")
        if rests:
            parts.append("the ways it accepts rest on: " + ", ".join(rests))
        return "; ".join(parts)
