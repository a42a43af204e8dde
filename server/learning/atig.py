"""ATIG-DIRL (the paper's Alg. 1) as a resumable, non-blocking session, and a driver.

:class:`AtigSession` never waits: :meth:`AtigSession.next` says what it needs next — a free
demonstration, membership answers, a confirmation of contradicting answers, a training run
for a hypothesis — or that it has finished. Whoever drives it (the in-process
:func:`run_atig`, or the service's job runner, which may take hours per answer) feeds the
results back. Everything it has been fed can be exported and restored, and a restored
session is in the same state and asks nothing again.

The loop: a free demonstration first (task languages are needles; L*'s first hypothesis
rejects everything and rollouts never hit the task by chance), L* with the cached,
planner-pruned membership oracle, then for each hypothesis: any known word it misjudges is
a counterexample at no cost; otherwise the reward network is trained on the product MDP and
the conjecture is checked by rollouts — the policy's own, hotter ones and ones with a
forced deviation, since a decisive policy rarely leaves the demonstrated path to show that
a hypothesis is wrong — whose distinct unknown words are asked (a bounded number per
iteration). A disagreement is a counterexample; if there is none and the success ratio is
at most kappa, another free demonstration is asked for, then a bounded search of
one-symbol edits of the positive words. Every counterexample's source is recorded.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from itertools import islice
from typing import Any, Literal

import numpy as np

from .conformance import accepted_ways, w_method
from .dfa import DFA
from .effort import Effort
from .evaluate import completion_costs, default_horizon, policy_on, rollout, success_ratio
from .knowledge import Answer, Conflict, Knowledge
from .lstar import Conjecture, LStar, Questions
from .planner import executable
from .product import Memory, ProductMDP, dfa_memory, memoryless, visited_bits
from .training import Demonstration, Trainer, TrainingParams, TrainingState
from .votes import MAX_VOTES, Ballot
from .world import N_SYMBOLS, GridMap, Word, replay

Method = Literal["atig-dirl", "memoryless", "irl-ib"]
METHODS: tuple[str, ...] = ("atig-dirl", "memoryless", "irl-ib")

#: ``no`` answers audited before a demonstrator's first slip when "another way?" follows
#: (:meth:`AtigSession._audit`)
SPOT_CHECKS = 4


@dataclass(frozen=True)
class AtigParams:
    method: Method = "atig-dirl"
    #: demonstrations asked with each membership `yes` (0: a click is the whole answer)
    demonstrations_per_word: int = 0
    #: demonstrations asked with each free-demonstration request
    demonstrations_per_request: int = 1
    training: TrainingParams = field(default_factory=TrainingParams)
    kappa: float = 0.95
    max_iterations: int = 8
    #: no job asks its demonstrator more than this many membership questions (a demonstrator
    #: whose answers keep contradicting each other would otherwise be asked without end)
    max_questions: int = 600
    check_rollouts: int = 200
    explore_rollouts: int = 100
    explore_temperature: float = 3.0
    max_check_questions: int = 30
    max_free_demonstrations: int = 3
    #: a requested demonstration whose actions the current policy already takes with at least
    #: this mean probability would barely move the reward: no more are asked for
    demonstration_agreement: float = 0.9
    #: before a DFA is final, ask about at most this many of the ways it accepts from where
    #: known histories leave it (:func:`~.conformance.accepted_ways`: only merges of histories
    #: that entered other types, and re-entries once a merge was found): an over-general
    #: hypothesis accepts ways the policy, trained on the real ones, never takes. Asked once
    #: the demonstrator has said there is no other way; a yes to one needs a vote less
    conformance_questions: int = 8
    #: before a DFA is final, ask the demonstrator for a way of doing the task it misses
    alternative_query: bool = True
    #: without that question: the W-method test for this many states more than the
    #: hypothesis, at most ``w_method_questions`` questions per hypothesis
    extra_states: int = 2
    w_method_questions: int = 150
    #: without that question: free demonstrations asked per hypothesis from where its way is
    #: hardest (:meth:`AtigSession._probe`)
    probe_demonstrations: int = 3
    max_alternatives: int = 4
    search_questions: int = 20
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AtigParams:
        d = dict(d)
        tr = d.pop("training", None) or {}
        return cls(training=TrainingParams(**tr), **d)

    @classmethod
    def from_flat(cls, method: str, flat: dict[str, Any]) -> AtigParams:
        """From one flat mapping (a job's ``params``): training fields go to the trainer,
        the rest to the session; ``seed`` seeds both. Unknown keys are ignored."""
        training = {k: v for k, v in flat.items() if k in TrainingParams.__dataclass_fields__}
        session = {k: v for k, v in flat.items()
                   if k in cls.__dataclass_fields__ and k not in ("method", "training")}
        return cls(method=method, training=TrainingParams(**training), **session)  # type: ignore[arg-type]


# -- what the session is given ----------------------------------------------------------------
@dataclass(frozen=True)
class FreeDemonstrations:
    """The answer to a free-demonstration request: demonstrations of the task, any way."""

    demonstrations: tuple[Demonstration, ...]


@dataclass(frozen=True)
class Vote:
    """One answer to a word (asked for the first time or again), with the demonstrations that
    came with a ``yes``."""

    answer: Answer
    demonstrations: tuple[Demonstration, ...] = ()


@dataclass(frozen=True)
class AlternativeAnswer:
    """The answer to alternative question ``index``: ways the hypothesis misses, or none."""

    index: int
    demonstrations: tuple[Demonstration, ...] = ()


#: everything a demonstrator gives a session, in the order it was given
SessionInput = FreeDemonstrations | Vote | AlternativeAnswer


# -- what the session asks for ----------------------------------------------------------------
@dataclass(frozen=True)
class AskDemonstration:
    """A free demonstration: "show me the task done, any way you like"."""

    index: int
    demonstrations_wanted: int
    #: where the learner would like it to start (a cell from which the policy fails), or None
    start: tuple[int, int] | None = None


@dataclass(frozen=True)
class AskMembership:
    words: tuple[Word, ...]
    demonstrations_wanted: int
    purpose: str  # "task inference" | "conjecture check" | "counterexample search"


@dataclass(frozen=True)
class AskAgain:
    """Words to put to the demonstrator once more; each answer is one more vote
    (:mod:`server.learning.votes`). ``votes[i]`` is the number the new vote on ``words[i]``
    will have (2 for a second answer), which keys the question."""

    words: tuple[Word, ...]
    votes: tuple[int, ...]
    reasons: tuple[str, ...]


@dataclass(frozen=True)
class Train:
    iteration: int
    hypothesis: DFA | None  # None for the memory baselines
    memory: Memory


@dataclass(frozen=True)
class Finished:
    dfa: DFA | None
    success_ratio: float
    reason: str
    #: the outcome rule, in one place: a job succeeds only when its final success ratio is
    #: above kappa (and, for ATIG-DIRL, it has a DFA); otherwise it fails, with ``reason``
    succeeded: bool = False
    #: what the DFA rests on beyond the conjecture check, in words
    confirmed_by: str = ""


@dataclass(frozen=True)
class AskAlternative:
    """"Is there a way to complete the task that this hypothesis misses? Show it, or say
    there is none." ``iteration`` names the hypothesis (its DFA is ``hypothesis``)."""

    index: int
    iteration: int
    hypothesis: DFA


Step = AskDemonstration | AskMembership | AskAgain | AskAlternative | Train | Finished


@dataclass
class Alternative:
    """One "another way?" question and what came of it."""

    index: int
    iteration: int
    hypothesis: DFA
    answered: bool = False
    #: the demonstrator said there is no other way
    none: bool = False
    words: list[Word] = field(default_factory=list)


@dataclass
class Counterexample:
    word: Word
    source: str  # "free demonstration" | "known answer" | "policy rollout" | "exploration" | ...
    iteration: int


@dataclass
class Iteration:
    index: int
    hypothesis: DFA | None
    training: TrainingState | None = None
    success_ratio: float | None = None
    counterexample: Counterexample | None = None
    check_questions: int = 0
    questions_before: int = 0  # demonstrator questions asked before this iteration's training
    closed: bool = False
    #: the words the conjecture check handed out; all are waited for before judging, so the
    #: outcome does not depend on how many answers had arrived when the session looked
    check_asked: list[Word] = field(default_factory=list)
    #: the words the conformance tests asked about (:meth:`AtigSession._conformance`)
    conformance_asked: list[Word] = field(default_factory=list)
    ways_asked: int = 0
    suite_asked: int = 0
    #: the W-method suite had more unknown words than its budget
    suite_left: bool = False
    #: how many demonstrations the training used
    demonstrations_used: int = 0
    #: free-demonstration requests answered before it trained (an answer to one asked for
    #: after it means training again, unless it was a probe; demonstrations that merely come
    #: with a yes do not)
    requests_used: int = 0
    #: the first free-demonstration request that probed it (:meth:`AtigSession._probe`), and
    #: how many probes were asked
    probe_from: int | None = None
    probes_asked: int = 0

    def summary(self) -> dict[str, Any]:
        return {
            "iteration": self.index,
            "hypothesis": self.hypothesis.to_json() if self.hypothesis is not None else None,
            "states": self.hypothesis.n_states if self.hypothesis is not None else None,
            "training_steps": self.training.step if self.training else 0,
            "success_curve": [list(p) for p in self.training.curve] if self.training else [],
            "success_ratio": self.success_ratio,
            "counterexample": list(self.counterexample.word) if self.counterexample else None,
            "counterexample_source": self.counterexample.source if self.counterexample else None,
            "questions_before": self.questions_before,
            "check_questions": self.check_questions,
            "conformance_questions": len(self.conformance_asked),
            "demonstrations_used": self.demonstrations_used,
        }


def memory_for(method: str, hypothesis: DFA | None) -> Memory:
    if method == "atig-dirl":
        assert hypothesis is not None
        return dfa_memory(hypothesis)
    if method == "memoryless":
        return memoryless()
    if method == "irl-ib":
        return visited_bits()
    raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")


class AtigSession:
    def __init__(self, world: GridMap, params: AtigParams | None = None) -> None:
        self.world = world
        self.params = params or AtigParams()
        self.knowledge = Knowledge(task_like=True, executable=lambda w: executable(world, w))
        self.learner = LStar(N_SYMBOLS, self.knowledge)
        self.demonstrations: list[tuple[Demonstration, Word]] = []
        #: another job's demonstrations, for a baseline trained on them
        self.borrowed: list[Demonstration] = []
        self.free_words: list[Word] = []
        self.free_requested = 0
        self.counterexamples: list[Counterexample] = []
        self.iterations: list[Iteration] = []
        self.ballot = Ballot()
        #: why a word is asked again (shown to the demonstrator)
        self.check_reasons: dict[Word, str] = {}
        self._believed: list[Answer] = []
        #: for each demonstration asked for after training: the mean probability the policy
        #: trained before it gave its actions (how much it told the learner that was new)
        self.agreements: list[float] = []
        self._policies: dict[int, tuple[ProductMDP, np.ndarray, int]] = {}
        self.alternatives: list[Alternative] = []
        self.questions = 0  # membership answers received from the demonstrator
        self.searched = False
        self.search_asked: list[Word] = []
        #: why each word was put to the demonstrator (the source of a counterexample it yields)
        self.asked_for: dict[Word, str] = {}
        #: a task model to judge success by where no answer is known and there is no
        #: hypothesis of our own (a baseline trained on another job's demonstrations)
        self.reference: DFA | None = None
        self._check_cache: dict[int, tuple[list[Word], list[tuple[Word, str]]]] = {}
        self._finished: Finished | None = None
        #: inputs received (answers, free demonstrations, alternatives): the ledger says how
        #: many it reflects
        self.inputs = 0
        #: a restore is feeding the stored inputs back (see :meth:`restore`)
        self._replaying = False

    # -- feeding --------------------------------------------------------------------------
    def receive(self, given: SessionInput) -> list[Conflict]:
        """Take one input; returns the contradictions a vote revealed (asked again first)."""
        if isinstance(given, Vote):
            return self.receive_answer(given.answer, given.demonstrations)
        if isinstance(given, FreeDemonstrations):
            self.receive_free_demonstrations(given.demonstrations)
        else:
            self.receive_alternative(given.index, given.demonstrations)
        return []

    def receive_answer(self, answer: Answer,
                       demos: Sequence[Demonstration] = ()) -> list[Conflict]:
        """One vote on a word (a membership answer, or the answer to asking it again) and its
        demonstrations when it is positive. Returns the contradictions it revealed; their
        words are asked again before anything else."""
        self.questions += 1
        self.inputs += 1
        self.ballot.add(answer)
        if answer.accepted:
            for d in demos:
                self.demonstrations.append((d, answer.word))
        return self._settle()

    def receive_free_demonstrations(self, demos: Sequence[Demonstration]) -> None:
        """Free demonstrations: each one's event word completes the task."""
        self.free_requested += 1
        self.inputs += 1
        last = self.iterations[-1] if self.iterations else None
        if self.free_requested > 1 and last is not None and last.hypothesis is not None \
                and last.training is not None and last.training.done and demos:
            self.agreements.append(self._agreement(last, demos))
        self._take_positives(demos)

    def _take_positives(self, demos: Sequence[Demonstration]) -> list[Word]:
        """Demonstrations the demonstrator chose the way of (free, or another way): each one's
        event word is a positive; returns them."""
        words = []
        for d in demos:
            word = replay(self.world, d.start, list(d.actions)).word
            self.demonstrations.append((d, word))
            if word not in self.free_words:
                self.free_words.append(word)
            words.append(word)
        self._settle(rebuild=True)
        return words

    # -- what to believe ------------------------------------------------------------------
    def _settle(self, rebuild: bool = False) -> list[Conflict]:
        """Bring the knowledge in line with the ballot's beliefs; contradictions send their
        words back to the demonstrator (one more vote each)."""
        if self._replaying:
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
                for w in words:
                    self.check_reasons.setdefault(w, "your answers contradict each other: " + c.reason)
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
        self.learner.rebuild()
        return conflicts

    def _demonstrations_help(self) -> bool:
        """Whether another demonstration would still change the learned reward: not once the
        last one asked for was what the policy already does (the MaxEnt gradient is the
        demonstrations' occupancy minus the policy's, so a demonstration the policy predicts
        adds almost nothing to it)."""
        return not self.agreements or self.agreements[-1] < self.params.demonstration_agreement

    def _policy(self, it: Iteration) -> tuple[ProductMDP, np.ndarray, int]:
        """The iteration's trained soft policy on the training map (cached)."""
        hit = self._policies.get(it.index)
        if hit is None:
            assert it.training is not None and it.hypothesis is not None
            tp = self.params.training
            mdp, pol = policy_on(self.world, dfa_memory(it.hypothesis), it.training.net_state,
                                 tp.gamma, tol=tp.vi_tol, warm_q=it.training.q)
            hit = (mdp, pol, tp.horizon or default_horizon(mdp))
            self._policies[it.index] = hit
        return hit

    def _agreement(self, it: Iteration, demos: Sequence[Demonstration]) -> float:
        mdp, pol, _ = self._policy(it)
        probs = [pol[z, a] for d in demos for z, a in zip(*mdp.project(d.start, list(d.actions)),
                                                          strict=True)]
        return float(np.mean(probs)) if probs else 1.0

    def _weak_start(self, it: Iteration) -> tuple[int, int] | None:
        """A start cell of a failing rollout of the iteration's policy (the first one)."""
        if it.training is None or it.hypothesis is None:
            return None
        mdp, pol, horizon = self._policy(it)
        rng = np.random.default_rng([self.params.seed, 13, it.index])
        ro = rollout(mdp, pol, self.params.check_rollouts, rng, horizon)
        judge = self.judge(it.hypothesis)
        for w, c in zip(ro.words, ro.starts, strict=True):
            if not judge(w):
                return self.world.cell(int(c))
        return None

    def _audit(self, hyp: DFA) -> bool:
        """Before a hypothesis is final: audit the ``no`` answers to words that contain a known
        way of completing the task (a believed positive as a subsequence) — with any number of
        subgoals more once this demonstrator has been seen to slip, with one more before that.
        In a task whose completions tolerate extra subgoals those words are the positives a
        slip turns into a missing path (a ``no`` makes every prefix ``no`` too), and no other
        answer contradicts such a slip. Before a first slip, with the "another way?" question
        to come (it asks for just the way such a slip hides), only the shortest
        :data:`SPOT_CHECKS` are audited: a spot check of the demonstrator's care, not a
        second vote on every answer. True if it asked for anything."""
        known = [*self.free_words, *(w for w, a in self.knowledge.answers.items() if a.accepted)]
        # each as the hypothesis completes it (a yes to a longer word shows the shorter way)
        positives = {w[:k] if (k := hyp.first_acceptance(w)) is not None else w for w in known}
        careful = self.ballot.careful
        extra = len(max(self.knowledge.answers, key=len, default=())) if careful else 1
        words = [w for w, a in self.knowledge.answers.items()
                 if not a.accepted
                 and any(0 < len(w) - len(q) <= extra and is_subsequence(q, w) for q in positives)]
        if not careful and self.params.alternative_query:
            words = sorted(words, key=len)[:SPOT_CHECKS]
        words = [w for w in words if w not in self.ballot.audited]
        self.ballot.audit(words)
        for w in words:
            self.check_reasons.setdefault(
                w, "checking a no: the word contains a way of completing the task")
        return bool(self.ballot.unsettled())

    def _reason_again(self, w: Word) -> str:
        reason = self.check_reasons.get(w)
        if reason is not None:
            return reason
        yes, no = self.ballot.counts(w)
        if yes and no:
            return f"your answers to this word disagree ({yes} yes, {no} no)"
        return "a yes reaches far (every longer word completes too): please check it"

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
        again = self.ballot.unsettled()
        if again:
            return AskAgain(tuple(again), tuple(len(self.ballot.votes[w]) + 1 for w in again),
                            tuple(self._reason_again(w) for w in again))
        if p.method != "atig-dirl":
            return self._baseline_step()
        if self.free_requested == 0:
            return AskDemonstration(0, p.demonstrations_per_request)
        while True:
            st = self.learner.status()
            if isinstance(st, Questions):
                return self._ask(st.words, "task inference")
            assert isinstance(st, Conjecture)
            hyp = st.dfa
            known = self._known_counterexample(hyp)
            if known is not None:
                source = next((f"alternative {a.index}" for a in self.alternatives
                               if known in a.words), None) or (
                    "free demonstration" if known in self.free_words else
                    self.asked_for.get(known, "task inference"))
                self._add_counterexample(known, source)
                continue
            it = self._iteration_for(hyp)
            if it.training is None or not it.training.done:
                if it.index >= p.max_iterations:
                    return self._finish(hyp, it, "iteration budget spent")
                it.demonstrations_used = len(self.training_demonstrations())
                it.requests_used = self.free_requested
                return Train(it.index, hyp, dfa_memory(hyp))
            step = self._check(it)
            if step is not None:
                return step
            if it.closed:
                continue  # a counterexample was found; L* moves on
            assert it.success_ratio is not None
            if it.success_ratio > p.kappa:
                if self._audit(hyp):
                    return self.next()
                # first "another way?" (a way it misses comes with its demonstration, a
                # counterexample for free), then, once the demonstrator says there is none,
                # whether the ways it accepts are ways (and the W-method, without the question)
                step = self._alternative(hyp, it) or self._probe(it)
                if step is not None:
                    return step
                step = self._conformance(hyp, it)
                if step is not None:
                    return step
                if it.closed:
                    continue  # one of the ways it accepts does not complete the task
                return self._finish(hyp, it, "success ratio above kappa, no counterexample found")
            if self.free_requested < p.max_free_demonstrations and self._demonstrations_help():
                return AskDemonstration(self.free_requested, p.demonstrations_per_request,
                                        self._weak_start(it))
            step = self._search(hyp, it)
            if step is not None:
                return step
            if it.closed:
                continue
            return self._finish(hyp, it, "no counterexample found; success ratio below kappa")

    # -- pieces ---------------------------------------------------------------------------
    def _baseline_step(self) -> Step:
        if not self.demonstrations:
            if self.free_requested == 0:
                return AskDemonstration(0, self.params.demonstrations_per_request)
            return self._finish_without(
                "no demonstrations to learn from")
        if not self.iterations:
            self.iterations.append(Iteration(0, None, questions_before=self.questions))
        it = self.iterations[0]
        if it.training is None or not it.training.done:
            return Train(0, None, memory_for(self.params.method, None))
        it.success_ratio = it.training.success_ratio
        it.closed = True
        return self._outcome(None, it.success_ratio, "trained")

    def _finish_without(self, reason: str) -> Finished:
        self._finished = Finished(None, 0.0, reason, succeeded=False)
        return self._finished

    def _finish(self, hyp: DFA, it: Iteration, reason: str) -> Finished:
        it.closed = True
        return self._outcome(hyp, it.success_ratio or 0.0, reason, self._confirmed_by(hyp))

    def _conformance(self, hyp: DFA, it: Iteration) -> AskMembership | Finished | None:
        """Test the hypothesis beyond the policy's words (:mod:`.conformance`): the ways it
        accepts that nothing known covers (``conformance_questions`` per iteration), and,
        without the "another way?" question, the W-method suite for ``extra_states``
        (``w_method_questions``). A disagreement is a counterexample."""
        pending = [w for w in it.conformance_asked if self.knowledge.lookup(w) is None]
        if pending:
            return self._ask(tuple(pending), "conformance test")
        for w in it.conformance_asked:
            v = self.knowledge.lookup(w)
            if v is not None and v != accepts_permanently(hyp, w):
                self._add_counterexample(w, "conformance test")
                return None
        p = self.params
        unknown = self.knowledge.lookup
        if it.ways_asked < p.conformance_questions:
            known = [*self.free_words, *self.knowledge.answers]
            finer = any(c.source == "conformance test" for c in self.counterexamples)
            ways = (w for w in accepted_ways(hyp, known, self.knowledge.is_executable, finer)
                    if unknown(w) is None and w not in it.conformance_asked)
            fresh = list(islice(ways, p.conformance_questions - it.ways_asked))
            if fresh:
                it.ways_asked += len(fresh)
                it.conformance_asked.extend(fresh)
                self.ballot.expect_yes(fresh)
                return self._ask(tuple(fresh), "conformance test")
        if p.alternative_query or it.suite_asked >= p.w_method_questions:
            return None
        suite = [self.knowledge.question_for(w) for w in w_method(hyp, p.extra_states)]
        fresh = list(dict.fromkeys(w for w in suite if unknown(w) is None
                                   and w not in it.conformance_asked))
        it.suite_left = len(fresh) > p.w_method_questions - it.suite_asked
        fresh = fresh[:p.w_method_questions - it.suite_asked]
        if not fresh:
            return None
        it.suite_asked += len(fresh)
        it.conformance_asked.extend(fresh)
        return self._ask(tuple(fresh), "conformance test (W-method)")

    def _alternative(self, hyp: DFA, it: Iteration) -> AskAlternative | None:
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

    def _probe(self, it: Iteration) -> AskDemonstration | None:
        """Without the "another way?" question: demonstrations from where the hypothesis's way
        is longest or can't be done at all (``probe_demonstrations`` per hypothesis). A
        demonstrator who knows another way takes it there, and a way the hypothesis rejects
        is a counterexample for free — the policy, trained on its own way, never shows it."""
        p = self.params
        if p.alternative_query or p.probe_demonstrations == 0:
            return None
        if it.probe_from is None:
            it.probe_from = self.free_requested
        k = self.free_requested - it.probe_from
        if k >= p.probe_demonstrations:
            return None
        starts = self._hard_starts(it)
        if k >= len(starts):
            return None
        it.probes_asked = k + 1
        return AskDemonstration(self.free_requested, p.demonstrations_per_request, starts[k])

    def _hard_starts(self, it: Iteration) -> list[tuple[int, int]]:
        """For each kind of start cell (off the regions, or on a region of one type): its cell
        from which the hypothesis's way takes the most moves; hardest first."""
        mdp, _, _ = self._policy(it)
        cost = completion_costs(mdp)
        labels = self.world.flat_labels
        hardest = []
        for kind in np.unique(labels):
            cells = np.nonzero(labels == kind)[0]
            c = int(cells[np.argmax(cost[cells])])
            hardest.append((-int(cost[c]), c))
        return [self.world.cell(c) for _, c in sorted(hardest)]

    def _confirmed_by(self, hyp: DFA) -> str:
        parts = ["the conjecture check (policy and exploration rollouts)"]
        it = self.iterations[-1] if self.iterations else None
        if it is not None and it.ways_asked:
            parts.append(f"a conformance test of {it.ways_asked} accepted ways")
        if it is not None and it.probes_asked:
            parts.append(f"{it.probes_asked} demonstrations from where its way is hardest")
        if it is not None and not self.params.alternative_query and it.suite_asked:
            parts.append(f"W-method: {'budget spent after' if it.suite_left else 'complete up to'}"
                         f" {self.params.extra_states} extra states ({it.suite_asked} questions)")
        if any(a.none and a.hypothesis.equivalent(hyp) for a in self.alternatives):
            parts.append("the demonstrator: no other way")
        elif self.params.alternative_query:
            parts.append(f"{len(self.alternatives)} alternative questions (budget spent)")
        if self.ballot.audited:
            parts.append(f"{len(self.ballot.audited)} audited answers")
        return "; ".join(parts)

    def receive_alternative(self, index: int, demos: Sequence[Demonstration]) -> None:
        """The answer to alternative question ``index``: demonstrations of ways the named
        hypothesis misses (each a positive and a counterexample), or none ("no other way")."""
        self.inputs += 1
        a = self._alternative_slot(index)
        a.answered = True
        a.none = not demos
        a.words.extend(self._take_positives(demos))

    def _alternative_slot(self, index: int) -> Alternative:
        """Alternative question ``index``; a placeholder until the ledger names its hypothesis
        (a restore replays the answers before it reads the ledger)."""
        while len(self.alternatives) <= index:
            self.alternatives.append(
                Alternative(len(self.alternatives), -1, DFA.reject_all(N_SYMBOLS)))
        return self.alternatives[index]

    def _outcome(self, dfa: DFA | None, success: float, reason: str,
                 confirmed_by: str = "") -> Finished:
        kappa = self.params.kappa
        ok = success > kappa and (dfa is not None or self.params.method != "atig-dirl")
        if not ok and success <= kappa:
            reason = f"success ratio {success:.3f} is not above kappa {kappa:g} ({reason})"
        self._finished = Finished(dfa, success, reason, succeeded=ok, confirmed_by=confirmed_by)
        return self._finished

    def _iteration_for(self, hyp: DFA) -> Iteration:
        if self.iterations and not self.iterations[-1].closed:
            last = self.iterations[-1]
            more = self.free_requested > last.requests_used + last.probes_asked
            trained = last.training is not None and last.training.done
            if last.hypothesis is not None and last.hypothesis.equivalent(hyp) and \
                    not (trained and more):
                return last
            last.closed = True
        it = Iteration(len(self.iterations), hyp, questions_before=self.questions)
        self.iterations.append(it)
        return it

    def _known_counterexample(self, hyp: DFA) -> Word | None:
        candidates = list(self.free_words) + list(self.knowledge.answers)
        best: Word | None = None
        for w in candidates:
            v = self.knowledge.lookup(w)
            wrong = v is not None and v != accepts_permanently(hyp, w)
            if wrong and (best is None or len(w) < len(best)):
                best = w
        return best

    def _add_counterexample(self, word: Word, source: str) -> None:
        idx = len(self.iterations) - 1 if self.iterations else 0
        cx = Counterexample(tuple(word), source, idx)
        self.counterexamples.append(cx)
        self.learner.add_counterexample(word)
        if self.iterations and not self.iterations[-1].closed:
            self.iterations[-1].counterexample = cx
            self.iterations[-1].closed = True

    def check_words(self, it: Iteration) -> tuple[list[Word], list[tuple[Word, str]]]:
        """Deterministic rollouts of the iteration's trained policy.

        Returns the policy's own words (for the success ratio) and every distinct word seen
        in order of interest with its source: policy words first, then exploratory ones,
        shorter before longer.
        """
        assert it.training is not None and it.hypothesis is not None
        cached = self._check_cache.get(it.index)
        if cached is not None:
            return cached
        mdp, pol, horizon = self._policy(it)
        rng = np.random.default_rng([self.params.seed, 11, it.index])
        own = rollout(mdp, pol, self.params.check_rollouts, rng, horizon).words
        hot = rollout(mdp, pol, self.params.explore_rollouts, rng, horizon,
                      temperature=self.params.explore_temperature).words
        dev = rollout(mdp, pol, self.params.explore_rollouts, rng, horizon,
                      deviate=True).words
        seen: dict[Word, str] = {}
        for words, src in ((own, "policy rollout"), (dev, "exploration (forced deviation)"),
                           (hot, "exploration (hot policy)")):
            for w in sorted(set(words), key=lambda x: (len(x), x)):
                seen.setdefault(w, src)
        self._check_cache[it.index] = (own, list(seen.items()))
        return self._check_cache[it.index]

    def _check(self, it: Iteration) -> Step | None:
        own, candidates = self.check_words(it)
        pending = [w for w in it.check_asked if self.knowledge.lookup(w) is None]
        if pending:
            return self._ask(tuple(pending), "conjecture check")
        budget = self.params.max_check_questions - it.check_questions
        unknown = [w for w, _ in candidates if self.knowledge.lookup(w) is None]
        if unknown and budget > 0:
            batch = tuple(unknown[:budget])
            it.check_questions += len(batch)
            it.check_asked.extend(batch)
            sources = dict(candidates)
            for w in batch:
                self.asked_for.setdefault(w, f"conjecture check: {sources[w]}")
            return self._ask(batch, "conjecture check")
        hyp = it.hypothesis
        assert hyp is not None
        it.success_ratio = success_ratio(own, self.judge(hyp))
        for w, src in candidates:
            v = self.knowledge.lookup(w)
            if v is not None and v != accepts_permanently(hyp, w):
                self._add_counterexample(w, src)
                return None
        return None

    def _search(self, hyp: DFA, it: Iteration) -> Step | None:
        """Bounded search: one-symbol edits of the positive words, asked where unknown."""
        pending = [w for w in self.search_asked if self.knowledge.lookup(w) is None]
        if pending:
            return self._ask(tuple(pending), "counterexample search")
        if self.searched:
            return self._search_outcome(hyp)
        cands: dict[Word, None] = {}
        for w in self.free_words + [a.word for a in self.knowledge.answers.values() if a.accepted]:
            for i in range(len(w) + 1):
                for a in range(N_SYMBOLS):
                    cands.setdefault((*w[:i], a, *w[i:]), None)
                    if i < len(w):
                        cands.setdefault((*w[:i], a, *w[i + 1:]), None)
                if i < len(w):
                    cands.setdefault(w[:i] + w[i + 1:], None)
        ordered = sorted(cands, key=lambda x: (len(x), x))
        for w in ordered:
            v = self.knowledge.lookup(w)
            if v is not None and v != accepts_permanently(hyp, w):
                self._add_counterexample(w, "counterexample search")
                return None
        unknown = [w for w in ordered if self.knowledge.lookup(w) is None]
        self.searched = True
        if unknown:
            batch = tuple(unknown[: self.params.search_questions])
            self.search_asked.extend(batch)
            return self._ask(batch, "counterexample search")
        return None

    def _search_outcome(self, hyp: DFA) -> None:
        for w in sorted(self.search_asked, key=lambda x: (len(x), x)):
            v = self.knowledge.lookup(w)
            if v is not None and v != accepts_permanently(hyp, w):
                self._add_counterexample(w, "counterexample search")
                return None
        return None

    def _ask(self, words: tuple[Word, ...], purpose: str) -> AskMembership | Finished:
        stuck = [w for w in words if w in self.ballot.votes]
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
            return model is not None and accepts_permanently(model, w)
        return j

    # -- persistence ----------------------------------------------------------------------
    def export_ledger(self) -> dict[str, Any]:
        """The session's own decisions, JSON-able (answers, demonstrations and training
        states are kept by whoever feeds them and handed back to :meth:`restore`)."""
        return {
            "inputs": self.inputs,
            "free_requested": self.free_requested,
            "searched": self.searched,
            "audited": [list(w) for w in sorted(self.ballot.audited)],
            "expected_yes": [list(w) for w in sorted(self.ballot.expected_yes)],
            "agreements": self.agreements,
            "alternatives": [{"index": a.index, "iteration": a.iteration,
                              "hypothesis": a.hypothesis.to_json()} for a in self.alternatives],
            "checks": [[list(w), n] for w, n in self.ballot.checks.items()],
            "check_reasons": [[list(w), r] for w, r in self.check_reasons.items()],
            "search_asked": [list(w) for w in self.search_asked],
            "questions": self.questions,
            "counterexamples": [
                {"word": list(c.word), "source": c.source, "iteration": c.iteration}
                for c in self.counterexamples],
            "iterations": [
                {"index": it.index,
                 "hypothesis": it.hypothesis.to_json() if it.hypothesis is not None else None,
                 "success_ratio": it.success_ratio,
                 "counterexample": None if it.counterexample is None else
                 {"word": list(it.counterexample.word), "source": it.counterexample.source,
                  "iteration": it.counterexample.iteration},
                 "check_questions": it.check_questions,
                 "check_asked": [list(w) for w in it.check_asked],
                 "conformance_asked": [list(w) for w in it.conformance_asked],
                 "ways_asked": it.ways_asked, "suite_asked": it.suite_asked,
                 "suite_left": it.suite_left,
                 "questions_before": it.questions_before, "closed": it.closed,
                 "demonstrations_used": it.demonstrations_used,
                 "requests_used": it.requests_used, "probe_from": it.probe_from,
                 "probes_asked": it.probes_asked}
                for it in self.iterations],
            "asked_for": [[list(w), p] for w, p in self.asked_for.items()],
            "finished": None if self._finished is None else {
                "dfa": self._finished.dfa.to_json() if self._finished.dfa is not None else None,
                "success_ratio": self._finished.success_ratio, "reason": self._finished.reason,
                "succeeded": self._finished.succeeded, "confirmed_by": self._finished.confirmed_by},
        }

    @classmethod
    def restore(cls, world: GridMap, params: AtigParams, ledger: dict[str, Any] | None,
                given: Sequence[SessionInput],
                training: dict[int, TrainingState]) -> AtigSession:
        """Rebuild a session from its ledger and the inputs it was given, in their order;
        ``training`` maps iteration -> state."""
        s = cls(world, params)
        # The inputs the ledger reflects are replayed first, and what was believed and asked
        # again is settled once, from the ledger: settling after each of them (as the live
        # session did) would only be undone by that, at a cost that grows with the square of
        # the answers. Inputs that came after the ledger was stored are then taken as the
        # live session would have taken them. (A ledger that doesn't say how many inputs it
        # reflects, from before it did: every input replayed, each settled.)
        reflected = len(given) if not ledger else ledger.get("inputs")
        quiet = reflected is not None
        reflected = len(given) if reflected is None else min(int(reflected), len(given))
        s._replaying = quiet
        for g in given[:reflected]:
            s.receive(g)
        s._replaying = False
        if not ledger:
            s._settle(rebuild=True)
            return s
        s.free_requested = max(s.free_requested, int(ledger.get("free_requested", 0)))
        s.searched = bool(ledger.get("searched", False))
        s.ballot.audit(tuple(w) for w in ledger.get("audited", []))
        s.ballot.expect_yes(tuple(w) for w in ledger.get("expected_yes", []))
        s.agreements = [float(x) for x in ledger.get("agreements", [])]
        for d in ledger.get("alternatives", []):
            a = s._alternative_slot(int(d["index"]))
            a.iteration, a.hypothesis = int(d["iteration"]), DFA.from_json(d["hypothesis"])
        for w, n in ledger.get("checks", []):
            s.ballot.checks[tuple(w)] = max(s.ballot.checks.get(tuple(w), 0), int(n))
        for w, r in ledger.get("check_reasons", []):
            s.check_reasons.setdefault(tuple(w), r)
        s._settle(rebuild=True)
        s.search_asked = [tuple(w) for w in ledger.get("search_asked", [])]
        s.questions = int(ledger.get("questions", s.questions))
        s.counterexamples = [Counterexample(tuple(c["word"]), c["source"], c["iteration"])
                             for c in ledger.get("counterexamples", [])]
        s.learner = LStar(N_SYMBOLS, s.knowledge,
                          counterexamples=[c.word for c in s.counterexamples])
        s.asked_for = {tuple(w): p for w, p in ledger.get("asked_for", [])}
        for d in ledger.get("iterations", []):
            cx = d.get("counterexample")
            it = Iteration(
                d["index"], DFA.from_json(d["hypothesis"]) if d["hypothesis"] else None,
                training.get(d["index"]), d.get("success_ratio"),
                Counterexample(tuple(cx["word"]), cx["source"], cx["iteration"]) if cx else None,
                d.get("check_questions", 0), d.get("questions_before", 0), d.get("closed", False),
                [tuple(w) for w in d.get("check_asked", [])],
                conformance_asked=[tuple(w) for w in d.get("conformance_asked", [])],
                demonstrations_used=d.get("demonstrations_used", 0),
                requests_used=d.get("requests_used", 0), ways_asked=d.get("ways_asked", 0),
                suite_asked=d.get("suite_asked", 0), suite_left=d.get("suite_left", False),
                probe_from=d.get("probe_from"), probes_asked=d.get("probes_asked", 0))
            s.iterations.append(it)
        fin = ledger.get("finished")
        if fin:
            s._finished = Finished(DFA.from_json(fin["dfa"]) if fin["dfa"] else None,
                                   fin["success_ratio"], fin["reason"],
                                   bool(fin.get("succeeded", False)), fin.get("confirmed_by", ""))
        for g in given[reflected:]:
            s.receive(g)
        return s

    def effort(self) -> Effort:
        """What the demonstrator gave this session (every answer, free requests included)."""
        return Effort(answers=self.questions + self.free_requested
                      + sum(a.answered for a in self.alternatives),
                      demonstrations=len(self.demonstrations),
                      actions=sum(len(d.actions) for d, _ in self.demonstrations))

    def training_demonstrations(self) -> list[Demonstration]:
        """Free demonstrations, and those of words still believed to complete the task."""
        return self.borrowed + [d for d, w in self.demonstrations
                                if w in self.free_words or self.knowledge.lookup(w) is True]

    def history(self) -> list[dict[str, Any]]:
        return [it.summary() for it in self.iterations]


def is_subsequence(small: Sequence[int], big: Sequence[int]) -> bool:
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


def accepts_permanently(dfa: DFA, word: Sequence[int]) -> bool:
    """Whether the task, read as a hypothesis, is complete after ``word`` (some prefix accepted)."""
    return dfa.first_acceptance(word) is not None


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


def run_atig(world: GridMap, demonstrator, params: AtigParams | None = None,
             on_progress: Callable[[str, dict[str, Any]], None] | None = None,
             session: AtigSession | None = None, train_judge: Callable | None = None) -> AtigResult:
    """Drive a session to the end with an in-process demonstrator (tests, experiments).

    ``demonstrator`` has ``answer(word) -> (Answer, demos)`` and ``demonstrate() -> demos``.
    """
    session = session or AtigSession(world, params)
    p = session.params
    notify = on_progress or (lambda *_: None)
    while True:
        step = session.next()
        if isinstance(step, AskDemonstration):
            notify("demonstrate", {"index": step.index})
            session.receive_free_demonstrations(
                demonstrator.demonstrate(step.demonstrations_wanted, start=step.start))
        elif isinstance(step, AskMembership):
            notify("questions", {"n": len(step.words), "purpose": step.purpose})
            for w in step.words:
                if session.knowledge.lookup(w) is None:
                    ans, demos = demonstrator.answer(w, step.demonstrations_wanted)
                    session.receive_answer(ans, demos)
        elif isinstance(step, AskAgain):
            for w in step.words:
                session.receive_answer(demonstrator.answer(w, 0)[0])
        elif isinstance(step, AskAlternative):
            notify("alternative", {"index": step.index})
            other = getattr(demonstrator, "alternative", None)
            session.receive_alternative(step.index, other(step.hypothesis) if other else [])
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
                memory_for(p.method, step.dfa) if (step.dfa is not None or p.method != "atig-dirl")
                else None, step.succeeded, session.effort(), step.confirmed_by)

