"""ATIG-DIRL (the paper's Alg. 1) as a resumable, non-blocking session, and a driver.

:class:`AtigSession` never waits: :meth:`AtigSession.next` says what it needs next (a step of
:mod:`.protocol`) — a free demonstration, membership answers, a confirmation of contradicting
answers, a training run for a hypothesis — or that it has finished. Whoever drives it (the
in-process :func:`run_atig`, or the service's job steps, which may wait hours per answer)
feeds the results back. What it decided is exported as a ledger (:mod:`.ledger`): restored
with what it was fed, a session is in the same state and asks nothing again.

The loop: a free demonstration first (task languages are needles; L*'s first hypothesis
rejects everything and rollouts never hit the task by chance), L* with the cached,
planner-pruned membership oracle, then for each hypothesis: any known word it misjudges is
a counterexample at no cost; otherwise the reward network is trained on the product MDP and
the conjecture is checked (:mod:`.conjecture`). Above kappa come the checks before a DFA is
final (:mod:`.final_checks`); at most kappa, another free demonstration, then a bounded
search. Every counterexample's source is recorded.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from .beliefs import Beliefs
from .conjecture import ConjectureCheck, TrainedPolicies
from .dfa import DFA
from .effort import Contributions, Effort
from .final_checks import FinalChecks
from .knowledge import Answer, Conflict, Knowledge
from .ledger import Counterexample, Iteration, Ledger, VoterStats, from_json, to_json
from .lstar import Conjecture, LStar, Questions
from .panel import Panel
from .params import METHODS, AtigParams
from .planner import executable
from .product import Memory, dfa_memory, memoryless, visited_bits
from .protocol import (
    AskAgain,
    AskAlternative,
    AskDemonstration,
    AskMembership,
    Demonstrator,
    Finished,
    FreeDemonstrations,
    Recorded,
    SessionInput,
    Step,
    Train,
    Vote,
    Withdrawal,
)
from .training import Demonstration, Trainer, TrainingState
from .votes import MAX_VOTES
from .world import GridMap, Word, replay


def memory_for(method: str, hypothesis: DFA | None, n_symbols: int) -> Memory:
    """The method's memory over a world of ``n_symbols`` region types (``hypothesis``: the
    DFA it tracks, the learned one's or, for "irl", the task given)."""
    if method in ("atig-dirl", "irl"):
        assert hypothesis is not None
        return dfa_memory(hypothesis)
    if method == "memoryless":
        return memoryless(n_symbols)
    if method == "irl-ib":
        return visited_bits(n_symbols)
    raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")


class AtigSession:
    """The loop. Its collaborators: what it believes (:attr:`beliefs`), what each
    iteration's policy does (:attr:`policies`), the hunt for counterexamples to a trained
    hypothesis (:attr:`conjecture`) and what one is asked before it is final (:attr:`final`)."""

    def __init__(self, world: GridMap, params: AtigParams | None = None,
                 task: DFA | None = None) -> None:
        self.world = world
        self.params = params or AtigParams()
        self.task = task  # given outright (method "irl": no task inference, no questions)
        self.knowledge = Knowledge(task_like=True, executable=lambda w: executable(world, w))
        self.learner = LStar(world.n_symbols, self.knowledge)
        # with no task inference there is nothing to confirm a demonstration against
        self.beliefs = Beliefs(self.knowledge, lambda: self.learner.rebuild(),
                               trust_shown=self.params.method != "atig-dirl",
                               min_voters=self.params.min_demonstrators)
        self.policies = TrainedPolicies(world, self.params)
        self.conjecture = ConjectureCheck(self)
        self.final = FinalChecks(self)
        #: every demonstration given, its word, and the input it came with
        self.demonstrations: list[tuple[Demonstration, Word, int]] = []
        self.contributions = Contributions()
        #: another job's demonstrations, for a baseline trained on them
        self.borrowed: list[Demonstration] = []
        self.free_requested = 0
        self.counterexamples: list[Counterexample] = []
        self.iterations: list[Iteration] = []
        self.questions = 0  # membership answers received from the demonstrator
        #: why each word was put to the demonstrator (the source of a counterexample it yields)
        self.asked_for: dict[Word, str] = {}
        #: a task model to judge success by where no answer is known and there is no
        #: hypothesis of our own (a baseline trained on another job's demonstrations)
        self.reference: DFA | None = None
        self._finished: Finished | None = None
        #: inputs received (answers, free demonstrations, alternatives): the ledger says how
        #: many it reflects
        self.inputs = 0

    # -- feeding --------------------------------------------------------------------------
    def receive(self, given: SessionInput) -> list[Conflict]:
        """Take one input; returns the contradictions a vote revealed (asked again first)."""
        if isinstance(given, Withdrawal):
            return self.receive_withdrawal(given.ref)
        ref = given.ref
        if isinstance(given, Vote):
            return self.receive_answer(given.answer, given.demonstrations, given.voter, ref)
        if isinstance(given, FreeDemonstrations):
            return self.receive_free_demonstrations(given.demonstrations, given.voter, ref)
        if isinstance(given, Recorded):  # not asked for: evidence, answering no request
            return self._take_positives(given.demonstrations, given.voter, self._ref(ref),
                                        answered=False)[1]
        return self.receive_alternative(given.index, given.demonstrations, given.voter, ref)

    def _ref(self, ref: int | None) -> int:
        """Count one input; what names it for a withdrawal (by default its place)."""
        self.inputs += 1
        return self.inputs - 1 if ref is None else ref

    def receive_answer(self, answer: Answer, demos: Sequence[Demonstration] = (),
                       voter: str = "", ref: int | None = None) -> list[Conflict]:
        """One vote on a word (a membership answer, or the answer to asking it again) and its
        demonstrations when it is positive. Returns the contradictions it revealed; their
        words are asked again before anything else."""
        self.questions += 1
        ref = self._ref(ref)
        self.beliefs.ballot.add(answer, voter, ref=ref)
        self.contributions.count(voter, True, len(demos) if answer.accepted else 0)
        if answer.accepted:
            self.demonstrations.extend((d, answer.word, ref) for d in demos)
        return self.beliefs.settle()

    def receive_withdrawal(self, ref: int) -> list[Conflict]:
        """Input ``ref`` taken back (:class:`~.protocol.Withdrawal`): the knowledge and the
        learner start over from the ballot without it."""
        self.inputs += 1
        self.beliefs.ballot.withdraw(ref)
        self.demonstrations = [d for d in self.demonstrations if d[2] != ref]
        self.beliefs.keep_shown({w for _, w, _ in self.demonstrations})
        self.final.withdrawn(ref)
        return self.beliefs.settle(rebuild=True)

    def receive_free_demonstrations(self, demos: Sequence[Demonstration], voter: str = "",
                                    ref: int | None = None) -> list[Conflict]:
        """Free demonstrations: each one's event word is shown to complete the task (a vote,
        confirmed before anything rests on it)."""
        self.free_requested += 1
        ref = self._ref(ref)
        last = self.iterations[-1] if self.iterations else None
        if self.free_requested > 1 and last is not None and last.hypothesis is not None \
                and last.training is not None and last.training.done and demos:
            self.policies.agreements.append(self.policies.agreement(last, demos))
        return self._take_positives(demos, voter, ref)[1]

    def receive_alternative(self, index: int, demos: Sequence[Demonstration], voter: str = "",
                            ref: int | None = None) -> list[Conflict]:
        """The answer to alternative question ``index``: demonstrations of ways the named
        hypothesis misses (each shown to complete the task, a counterexample once
        confirmed), or none ("no other way")."""
        ref = self._ref(ref)
        words, conflicts = self._take_positives(demos, voter, ref)
        self.final.answered(index, words, ref)
        return conflicts

    def _take_positives(self, demos: Sequence[Demonstration], voter: str, ref: int,
                        answered: bool = True) -> tuple[list[Word], list[Conflict]]:
        """Demonstrations the demonstrator chose the way of (free, another way, recorded):
        each one's event word is shown to complete the task. Returns the words, and the
        contradictions their votes revealed."""
        words = [replay(self.world, d.start, list(d.actions)).word for d in demos]
        self.demonstrations.extend((d, w, ref) for d, w in zip(demos, words, strict=True))
        self.contributions.count(voter, answered, len(demos))
        self.beliefs.show(words, voter, ref)
        return words, self.beliefs.settle(rebuild=self.beliefs.trust_shown)

    def receive_training(self, iteration: int, state: TrainingState) -> None:
        self.iterations[iteration].training = state

    # -- deciding -------------------------------------------------------------------------
    def next(self) -> Step:
        if self._finished is not None:
            return self._finished
        p = self.params
        if self.questions >= p.max_questions:
            return self._finish_without(
                f"{self.questions} questions asked, the most a job asks (max_questions): the "
                "answers did not settle on a task")
        again = self.beliefs.ask_again()
        if again is not None:
            return again
        if p.method != "atig-dirl":
            return train_once(self)
        if self.free_requested == 0 and not self.beliefs.free_words:  # (none recorded either)
            return AskDemonstration(0, p.demonstrations_per_request)
        if not self.beliefs.has_positive() and self.free_requested < p.max_free_demonstrations:
            # every demonstrated word so far was voted out: the task is still a needle
            return AskDemonstration(self.free_requested, p.demonstrations_per_request)
        while True:
            st = self.learner.status()
            if isinstance(st, Questions):
                return self.ask(st.words, "task inference")
            assert isinstance(st, Conjecture)
            hyp = st.dfa
            known = hyp.first_disagreement(
                sorted([*self.beliefs.free_words, *self.knowledge.answers], key=len),
                self.knowledge.lookup)
            if known is not None:
                self._add_counterexample(known, self.final.shown_by(known) or (
                    "free demonstration" if known in self.beliefs.free_words else
                    self.asked_for.get(known, "task inference")))
                continue
            it = self._iteration_for(hyp)
            if it.training is None or not it.training.done:
                if it.index >= p.max_iterations:
                    return self._finish(hyp, it, "iteration budget spent")
                if not self.training_demonstrations():  # (all taken back, or voted out)
                    if self.free_requested < p.max_free_demonstrations:
                        return AskDemonstration(self.free_requested, p.demonstrations_per_request)
                    return self._finish_without("no demonstrations left to learn the reward from")
                it.demonstrations_used = len(self.training_demonstrations())
                it.requests_used = self.free_requested
                return Train(it.index, hyp, dfa_memory(hyp))
            step = self.conjecture.check(it)
            if step is not None:
                return step
            if it.closed:
                continue  # a counterexample was found; L* moves on
            assert it.success_ratio is not None
            if it.success_ratio > p.kappa:
                step = self.final.next(hyp, it)
                if step is not None:
                    return step
                if it.closed:
                    continue  # one of the ways it accepts does not complete the task
                return self._finish(hyp, it, "success ratio above kappa, no counterexample found")
            if self.free_requested < p.max_free_demonstrations and self.policies.demonstrations_help():
                return AskDemonstration(self.free_requested, p.demonstrations_per_request,
                                        self.policies.failing_start(it, self.judge(it.hypothesis)))
            step = self.conjecture.search(hyp)
            if step is not None:
                return step
            if it.closed:
                continue
            return self._finish(hyp, it, "no counterexample found; success ratio below kappa")

    # -- pieces ---------------------------------------------------------------------------
    def _finish_without(self, reason: str) -> Finished:
        self._finished = Finished(None, 0.0, reason, succeeded=False)
        return self._finished

    def _finish(self, hyp: DFA, it: Iteration, reason: str) -> Finished:
        it.closed = True
        return self._outcome(hyp, it.success_ratio or 0.0, reason, self.final.confirmed_by(hyp))

    def _outcome(self, dfa: DFA | None, success: float, reason: str,
                 confirmed_by: str = "") -> Finished:
        kappa = self.params.kappa
        ok = success > kappa and (dfa is not None or self.params.method != "atig-dirl")
        if not ok and success <= kappa:
            reason = f"success ratio {success:.3f} is not above kappa {kappa:g} ({reason})"
        pending = self.beliefs.unconfirmed()
        if ok and pending:  # the outcome rule: nothing may rest on an unconfirmed demonstration
            ok = False
            reason = (f"{len(pending)} demonstrated words were never confirmed "
                      f"({', '.join(str(list(w)) for w in pending[:3])}) ({reason})")
        self._finished = Finished(dfa, success, reason, succeeded=ok, confirmed_by=confirmed_by)
        return self._finished

    def _iteration_for(self, hyp: DFA) -> Iteration:
        if self.iterations and not self.iterations[-1].closed:
            last = self.iterations[-1]
            more = self.free_requested > last.requests_used + last.probes_asked
            # demonstrations it trained on that are no longer training data (taken back)
            fewer = len(self.training_demonstrations()) < last.demonstrations_used
            trained = last.training is not None and last.training.done
            if last.hypothesis is not None and last.hypothesis.equivalent(hyp) and \
                    not (trained and (more or fewer)):
                return last
            last.closed = True
        it = Iteration(len(self.iterations), hyp, questions_before=self.questions)
        self.iterations.append(it)
        return it

    def _add_counterexample(self, word: Word, source: str) -> None:
        idx = len(self.iterations) - 1 if self.iterations else 0
        cx = Counterexample(tuple(word), source, idx)
        self.counterexamples.append(cx)
        self.learner.add_counterexample(word)
        if self.iterations and not self.iterations[-1].closed:
            self.iterations[-1].counterexample = cx
            self.iterations[-1].closed = True

    def refuted(self, hyp: DFA, words: Iterable[Word], source: str | Mapping[Word, str]) -> bool:
        """Whether a known answer to one of ``words`` contradicts ``hyp``; the first such word
        is a counterexample, from ``source`` (or ``source[word]``)."""
        w = hyp.first_disagreement(words, self.knowledge.lookup)
        if w is not None:
            self._add_counterexample(w, source if isinstance(source, str) else source[w])
        return w is not None

    def ask(self, words: tuple[Word, ...], purpose: str) -> AskMembership | Finished:
        stuck = [w for w in words if w in self.beliefs.ballot.votes]
        if stuck:  # asked as often as we ask anything, and still contradicting the rest
            return self._finish_without(
                f"the answers to {list(stuck[0])} and the words it contradicts did not settle "
                f"after {MAX_VOTES} votes each")
        for w in words:
            self.asked_for.setdefault(w, purpose)
        return AskMembership(words, self.params.demonstrations_per_word, purpose)

    def judge(self, hyp: DFA | None) -> Callable[[Word], bool]:
        """Success of a word: the demonstrator's answers where known, else the hypothesis."""
        def j(w: Word) -> bool:
            v = self.knowledge.lookup(w)
            if v is not None:
                return v
            model = hyp if hyp is not None else self.reference
            return model is not None and model.completes(w)
        return j

    # -- persistence ----------------------------------------------------------------------
    def export_ledger(self) -> dict[str, Any]:
        """The session's own decisions, JSON-able (:class:`~.ledger.Ledger`)."""
        return to_json(Ledger(
            self.inputs, self.free_requested, self.conjecture.searched,
            agreements=self.policies.agreements, alternatives=self.final.alternatives,
            search_asked=self.conjecture.search_asked,
            questions=self.questions, counterexamples=self.counterexamples,
            iterations=self.iterations, asked_for=list(self.asked_for.items()),
            finished=self._finished, voters=self.voters(), **self.beliefs.stored()))

    @classmethod
    def restore(cls, world: GridMap, params: AtigParams, ledger: dict[str, Any] | None,
                given: Sequence[SessionInput],
                training: dict[int, TrainingState], task: DFA | None = None) -> AtigSession:
        """Rebuild a session from its ledger and the inputs it was given, in their order;
        ``training`` maps iteration -> state; ``task``: the one given outright ("irl")."""
        return _restored(cls(world, params, task), ledger, given, training)

    def effort(self) -> Effort:
        """What the demonstrator gave this session (every answer, free requests included)."""
        return Effort(answers=self.questions + self.free_requested
                      + sum(a.answered for a in self.final.alternatives),
                      demonstrations=len(self.demonstrations),
                      actions=sum(len(d.actions) for d, _, _ in self.demonstrations))

    def training_demonstrations(self) -> list[Demonstration]:
        """The demonstrations of words believed to complete the task (a demonstrated word
        voted out takes its demonstrations out of training)."""
        return self.borrowed + [d for d, w, _ in self.demonstrations
                                if self.beliefs.trusted(w) or self.knowledge.lookup(w) is True]

    def voters(self) -> list[VoterStats]:
        """Per demonstrator: what they gave, their estimated error rate, and their votes
        against what is believed now."""
        return self.contributions.stats(self.beliefs.ballot)

    def history(self) -> list[dict[str, Any]]:
        return [it.summary() for it in self.iterations]


def _restored(s: AtigSession, ledger: dict[str, Any] | None, given: Sequence[SessionInput],
              training: dict[int, TrainingState]) -> AtigSession:
    """:meth:`AtigSession.restore`'s work, on a new session ``s``."""
    world = s.world
    stored = from_json(Ledger, ledger) if ledger else None
    # The inputs the ledger reflects are replayed, then settled once from the ledger
    # (settling after each, as the live session did, would only be undone, at a cost
    # growing with the square of the answers); later inputs are taken as the live
    # session took them. A ledger from before it said how many inputs it reflects:
    # every input replayed, each settled.
    reflected = len(given) if stored is None else stored.inputs
    s.beliefs.replaying = reflected is not None
    reflected = len(given) if reflected is None else min(reflected, len(given))
    for g in given[:reflected]:
        s.receive(g)
    s.beliefs.replaying = False
    if stored is None:
        s.beliefs.settle(rebuild=True)
        return s
    s.free_requested = max(s.free_requested, stored.free_requested)
    s.conjecture.searched = stored.searched
    s.beliefs.restore(stored)
    s.policies.agreements = stored.agreements
    for a in stored.alternatives:
        slot = s.final.slot(a.index)
        slot.iteration, slot.hypothesis = a.iteration, a.hypothesis
    s.beliefs.settle(rebuild=True)
    s.conjecture.search_asked = stored.search_asked
    s.questions = s.questions if stored.questions is None else stored.questions
    s.counterexamples = stored.counterexamples
    s.learner = LStar(world.n_symbols, s.knowledge,
                      counterexamples=[c.word for c in s.counterexamples])
    s.asked_for = dict(stored.asked_for)
    for it in stored.iterations:
        it.training = training.get(it.index)
    s.iterations.extend(stored.iterations)
    s._finished = stored.finished
    for g in given[reflected:]:
        s.receive(g)
    return s


def train_once(session: AtigSession) -> Step:
    """The baselines' and IRL alone's steps: one training run on every demonstration (for
    "irl" on the product with the task given, its one hypothesis), once there are any."""
    if not session.demonstrations:
        if session.free_requested == 0:
            return AskDemonstration(0, session.params.demonstrations_per_request)
        return session._finish_without("no demonstrations to learn from")
    if not session.iterations:  # (IRL alone trains for the task, as its one hypothesis)
        session.iterations.append(Iteration(0, session.task, questions_before=session.questions))
    it = session.iterations[0]
    if it.training is None or not it.training.done:
        it.demonstrations_used = len(session.training_demonstrations())
        return Train(0, it.hypothesis,
                     memory_for(session.params.method, it.hypothesis, session.world.n_symbols))
    it.success_ratio = it.training.success_ratio
    it.closed = True
    return session._outcome(it.hypothesis, it.success_ratio, "trained")


# -- the in-process driver ----------------------------------------------------------------------
@dataclass
class AtigResult:
    dfa: DFA | None
    success_ratio: float
    reason: str
    iterations: list[dict[str, Any]]
    questions: int
    free_demonstrations: int
    demonstrations: list[Demonstration]
    counterexamples: list[Counterexample]
    training: TrainingState | None
    memory: Memory | None
    succeeded: bool = False
    effort: Effort = field(default_factory=Effort)
    confirmed_by: str = ""


def run_atig(world: GridMap, demonstrator: Demonstrator | Panel,
             params: AtigParams | None = None,
             on_progress: Callable[[str, dict[str, Any]], None] | None = None,
             session: AtigSession | None = None, train_judge: Callable | None = None) -> AtigResult:
    """Drive a session to the end with an in-process demonstrator (a
    :class:`~.protocol.Demonstrator`: TypeError for one without all its methods), or a
    :class:`~.panel.Panel` of them, each a voter of their own. The public entry points are
    :mod:`.library`'s."""
    panel = demonstrator if isinstance(demonstrator, Panel) else Panel({"": demonstrator})
    session = session or AtigSession(world, params)
    p = session.params
    if len(panel) < p.min_demonstrators:
        raise ValueError(f"min_demonstrators is {p.min_demonstrators}, and the panel has "
                         f"{len(panel)} demonstrator(s)")
    notify = on_progress or (lambda *_: None)
    while True:
        step = session.next()
        if isinstance(step, AskDemonstration):
            notify("demonstrate", {"index": step.index})
            voter, d = panel.pick()
            session.receive_free_demonstrations(
                d.demonstrate(step.demonstrations_wanted, start=step.start), voter)
        elif isinstance(step, AskMembership):
            notify("questions", {"n": len(step.words), "purpose": step.purpose})
            for w in step.words:
                if session.knowledge.lookup(w) is None:
                    voter, d = panel.pick()
                    ans, demos = d.answer(w, step.demonstrations_wanted)
                    session.receive_answer(ans, demos, voter)
        elif isinstance(step, AskAgain):
            rates = session.beliefs.ballot.error_rates() if len(panel) > 1 else None
            for i, w in enumerate(step.words):
                voted = {c.voter for c in session.beliefs.ballot.votes.get(w, ())}
                voter, d = panel.pick(step.not_for[i] if step.not_for else (), voted, rates)
                session.receive_answer(d.answer(w, 0)[0], (), voter)
        elif isinstance(step, AskAlternative):
            notify("alternative", {"index": step.index})
            voter, d = panel.pick()
            session.receive_alternative(step.index, d.alternative(step.hypothesis), voter)
        elif isinstance(step, Train):
            notify("train", {"iteration": step.iteration})
            judge = train_judge or session.judge(step.hypothesis)
            trainer = Trainer(world, step.memory, session.training_demonstrations(), p.training,
                              judge)
            state = trainer.run(on_step=lambda s, b: notify("step", {"step": s, "success": b}))
            session.receive_training(step.iteration, state)
        else:
            last = session.iterations[-1] if session.iterations else None
            return AtigResult(
                step.dfa, step.success_ratio, step.reason, session.history(), session.questions,
                session.free_requested, session.training_demonstrations(),
                list(session.counterexamples), last.training if last else None,
                memory_for(p.method, step.dfa, world.n_symbols)
                if (step.dfa is not None or p.method != "atig-dirl") else None,
                step.succeeded, session.effort(), step.confirmed_by)

