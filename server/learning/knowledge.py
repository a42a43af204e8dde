"""What the demonstrator has told us about the task, and everything that follows from it.

A membership answer is about one word; the domain makes it say more:

* a word the map can't execute is False without asking (the planner decides);
* completion is permanent, so a word with a prefix known True is True, and a word known
  False makes all its prefixes False (``task_like``; switched off for general DFAs);
* ``completed_at=k`` on a True answer pins every prefix: w[:k] is True, w[:k-1] is False;
* an oracle that reports the accept bit of every prefix (``prefix_labels``) pins them too.

An answer that contradicts what is known is not believed: it becomes a :class:`Conflict`
to put back to the demonstrator, and nothing already known changes until it is settled.
Settling it: the demonstrator confirms the right answers, :meth:`Knowledge.confirm` believes
each one and drops whatever earlier answer contradicts it, and the learner is rebuilt
(:meth:`~server.learning.lstar.LStar.rebuild`) so nothing it did with the dropped answer stays.
Storage keeps every answer in order, confirmations included: :meth:`Knowledge.replace` on
that list (later answers win) gives back the same knowledge.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from .world import Word


@dataclass(frozen=True)
class Answer:
    word: Word
    accepted: bool
    completed_at: int | None = None
    prefix_labels: tuple[bool, ...] | None = None


@dataclass(frozen=True)
class Conflict:
    """``answer`` contradicts what ``earlier`` (answers already believed) imply."""

    answer: Answer
    earlier: tuple[Answer, ...]
    reason: str

    @property
    def words(self) -> tuple[Word, ...]:
        """Every word to confirm with the demonstrator, the new one first."""
        seen: dict[Word, None] = {self.answer.word: None}
        for a in self.earlier:
            seen.setdefault(a.word, None)
        return tuple(seen)


class AnswerError(ValueError):
    """An answer that is malformed in itself (not merely contradicting others)."""


@dataclass
class Knowledge:
    task_like: bool = True
    executable: Callable[[Word], bool] | None = None
    #: answers believed, in the order given
    answers: dict[Word, Answer] = field(default_factory=dict)
    #: facts: word -> (value, the answer it came from; None = the planner)
    _facts: dict[Word, tuple[bool, Answer | None]] = field(default_factory=dict)
    _true_words: set[Word] = field(default_factory=set)
    _false_prefixes: dict[Word, Answer] = field(default_factory=dict)
    _exec_cache: dict[Word, bool] = field(default_factory=dict)

    # -- reading ---------------------------------------------------------------------------
    def lookup(self, word: Sequence[int]) -> bool | None:
        """True / False when known or implied, None when the demonstrator must be asked."""
        w = tuple(word)
        hit = self._explain(w)
        return None if hit is None else hit[0]

    def is_executable(self, word: Word) -> bool:
        if self.executable is None:
            return True
        hit = self._exec_cache.get(word)
        if hit is None:
            hit = bool(self.executable(word))
            self._exec_cache[word] = hit
        return hit

    def _explain(self, w: Word) -> tuple[bool, Answer | None, str] | None:
        f = self._facts.get(w)
        if f is not None:
            return (f[0], f[1], "answered")
        if self.task_like:
            for i in range(len(w)):
                if w[:i] in self._true_words:
                    f2 = self._facts[w[:i]]
                    return (True, f2[1], f"its prefix {list(w[:i])} completed the task")
            src = self._false_prefixes.get(w)
            if src is not None:
                return (False, src,
                        f"it is a prefix of {list(src.word)}, which does not complete the task")
        if not self.is_executable(w):
            k = self._executable_prefix(w)
            if not self.task_like or k is None:
                return (False, None, "the map can't execute it")
            # Completion is permanent, so beyond what the map can execute the answer is that
            # of the longest executable prefix: True exactly when the task completed there.
            inner = self._explain(w[:k])
            if inner is None:
                return None
            return (inner[0], inner[1], f"the map can't execute it past {list(w[:k])}, and "
                    f"{list(w[:k])} {'completes' if inner[0] else 'does not complete'} the task")
        return None

    def _executable_prefix(self, w: Word) -> int | None:
        """Length of the longest prefix of ``w`` the map can execute (None: not even the empty word)."""
        for k in range(len(w) - 1, -1, -1):
            if self.is_executable(w[:k]):
                return k
        return None

    def question_for(self, word: Sequence[int]) -> Word:
        """The word to put to the demonstrator to settle ``word``.

        For an unexecutable word of a task that is its longest executable prefix (see
        :meth:`_explain`); any other word is asked as it is.
        """
        w = tuple(word)
        if self.task_like and self.executable is not None and not self.is_executable(w):
            k = self._executable_prefix(w)
            if k is not None:
                return w[:k]
        return w

    # -- writing ---------------------------------------------------------------------------
    def facts_of(self, answer: Answer) -> list[tuple[Word, bool]]:
        """The direct facts one answer states."""
        w = answer.word
        out = [(w, answer.accepted)]
        if answer.prefix_labels is not None:
            if len(answer.prefix_labels) != len(w) + 1:
                raise AnswerError("prefix_labels needs one label per prefix, the word included")
            if answer.prefix_labels[-1] != answer.accepted:
                raise AnswerError("the last prefix label is the word's own answer")
            out = [(w[:i], bool(b)) for i, b in enumerate(answer.prefix_labels)]
        if answer.completed_at is not None:
            k = answer.completed_at
            if not answer.accepted:
                raise AnswerError("completed_at goes with an accepted word only")
            if not 0 <= k <= len(w):
                raise AnswerError(f"completed_at must be between 0 and the word's length {len(w)}")
            out.append((w[:k], True))
            if k > 0:
                out.append((w[: k - 1], False))
        return out

    def check(self, answer: Answer) -> Conflict | None:
        """The conflict this answer would cause, if any (nothing is recorded)."""
        facts = self.facts_of(answer)
        w = answer.word
        if answer.accepted and self.executable is not None and not self.is_executable(w):
            k = self._executable_prefix(w)
            if k is None or answer.completed_at is None or answer.completed_at > k:
                where = "at all" if k is None else f"past {list(w[:k])}"
                return Conflict(answer, (), f"{list(w)}: the map can't execute it {where}, so the "
                                "task can't have completed after that")
        for word, value in facts:
            known = self._explain(word)
            if known is not None and known[0] != value:
                earlier = () if known[1] is None else (known[1],)
                if known[1] is None:
                    return Conflict(answer, earlier, f"{list(word)}: {known[2]}")
                return Conflict(answer, earlier,
                                f"{list(word)} would be {value} but {known[2]}")
        # internal consistency of the answer itself
        vals: dict[Word, bool] = {}
        for word, value in facts:
            if vals.get(word, value) != value:
                raise AnswerError("the answer contradicts itself")
            vals[word] = value
        return None

    def record(self, answer: Answer) -> Conflict | None:
        """Believe ``answer`` unless it conflicts; return the conflict instead."""
        conflict = self.check(answer)
        if conflict is not None:
            return conflict
        self.answers[answer.word] = answer
        self._absorb(answer)
        return None

    def _absorb(self, answer: Answer) -> None:
        for word, value in self.facts_of(answer):
            self._facts[word] = (value, answer)
            if value:
                self._true_words.add(word)
            elif self.task_like:
                for i in range(len(word) + 1):
                    self._false_prefixes.setdefault(word[:i], answer)

    def confirm(self, answer: Answer) -> tuple[Answer, ...]:
        """Believe ``answer`` (confirmed by the demonstrator) over anything it contradicts.

        Returns the earlier answers dropped because they contradict it (an earlier answer to
        the same word that differs included); the learner must be rebuilt afterwards.
        Raises :class:`AnswerError` for an answer that is malformed or that the map rules out.
        """
        self.facts_of(answer)  # malformed answers raise here
        earlier = [a for a in self.answers.values() if a != answer]
        self._clear()
        conflict = self.check(answer)
        if conflict is not None:  # only the planner can object to an answer on its own
            for a in earlier:
                if self.check(a) is None:
                    self._believe(a)
            raise AnswerError(f"can't confirm: {conflict.reason}")
        self._believe(answer)
        dropped: list[Answer] = []
        kept: list[Answer] = []
        for a in earlier:
            if a.word != answer.word and self.check(a) is None:
                self._believe(a)
                kept.append(a)
            else:
                dropped.append(a)
        self.answers = {a.word: a for a in [*kept, answer]}
        return tuple(dropped)

    def _believe(self, answer: Answer) -> None:
        self.answers[answer.word] = answer
        self._absorb(answer)

    def _clear(self) -> None:
        self.answers = {}
        self._facts = {}
        self._true_words = set()
        self._false_prefixes = {}

    def replace(self, answers: Iterable[Answer]) -> None:
        """Start over from ``answers`` (later ones win over earlier ones they contradict)."""
        self._clear()
        latest: dict[Word, Answer] = {}
        for a in answers:
            latest.pop(a.word, None)
            latest[a.word] = a
        # later answers take precedence: add newest first, skip what they contradict
        kept: list[Answer] = []
        for a in reversed(latest.values()):
            if self.check(a) is None:
                self.answers[a.word] = a
                self._absorb(a)
                kept.append(a)
        self.answers = {a.word: a for a in reversed(kept)}
