"""What a session is given and what it asks for: the steps of :meth:`.atig.AtigSession.next`
and the inputs :meth:`.atig.AtigSession.receive` takes, for whoever drives it (the
in-process :func:`.atig.run_atig`, the service's job steps)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from .dfa import DFA
from .knowledge import Answer
from .product import Memory
from .training import Demonstration
from .world import Word


# -- what the session is given ----------------------------------------------------------------
@dataclass(frozen=True)
class FreeDemonstrations:
    """The answer to a free-demonstration request: demonstrations of the task, any way."""

    demonstrations: tuple[Demonstration, ...]
    #: who gave it (a token of their own; "" where one demonstrator answers everything)
    voter: str = ""
    #: what names this input for a :class:`Withdrawal` (the service: the answer's id;
    #: None: its place among the inputs)
    ref: int | None = None


@dataclass(frozen=True)
class Vote:
    """One answer to a word (asked for the first time or again), with the demonstrations that
    came with a ``yes``."""

    answer: Answer
    demonstrations: tuple[Demonstration, ...] = ()
    voter: str = ""
    ref: int | None = None


@dataclass(frozen=True)
class AlternativeAnswer:
    """The answer to alternative question ``index``: ways the hypothesis misses, or none."""

    index: int
    demonstrations: tuple[Demonstration, ...] = ()
    voter: str = ""
    ref: int | None = None


@dataclass(frozen=True)
class Recorded:
    """Demonstrations recorded elsewhere and handed in without being asked for (an upload):
    evidence like free demonstrations (each one's word is a positive), but no answer to a
    request."""

    demonstrations: tuple[Demonstration, ...]
    voter: str = ""
    ref: int | None = None


@dataclass(frozen=True)
class Withdrawal:
    """A person took back the answer ``ref`` names: its votes leave the ballot (not counted
    as errors), its demonstrations leave the training data, and what it answered may be
    asked again; the session goes on from the ballot as it is now."""

    ref: int


#: everything a demonstrator gives a session, in the order it was given
SessionInput = FreeDemonstrations | Vote | AlternativeAnswer | Recorded | Withdrawal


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
    #: per word, the voters who can't give the vote it needs (it wants another person's:
    #: ``min_demonstrators``); empty: anyone
    not_for: tuple[tuple[str, ...], ...] = ()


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


# -- who answers ---------------------------------------------------------------------------
@runtime_checkable
class Demonstrator(Protocol):
    """Whoever answers the learner: a person behind a UI, or a script that knows the task
    (:class:`~.demonstrator.ScriptedDemonstrator`). Every method is required."""

    def answer(self, word: Word, n: int) -> tuple[Answer, Sequence[Demonstration]]:
        """Does visiting the regions of ``word`` in this order complete the task? The answer
        and, for a yes, up to ``n`` demonstrations that visit exactly those regions."""
        ...

    def demonstrate(self, n: int, start: tuple[int, int] | None = None
                    ) -> Sequence[Demonstration]:
        """``n`` demonstrations of the task done, any way (the first from ``start`` if the
        learner suggests one and it can be done from there)."""
        ...

    def alternative(self, hypothesis: DFA) -> Sequence[Demonstration]:
        """Demonstrations of a way of doing the task that ``hypothesis`` misses, or none:
        "there is no other way"."""
        ...


#: the methods a demonstrator must have, in the protocol's order
REQUIRED = ("answer", "demonstrate", "alternative")


def require_demonstrator(demonstrator: object) -> Demonstrator:
    """``demonstrator`` itself; TypeError naming what it lacks if it is not a
    :class:`Demonstrator` (a missing ``alternative`` is not taken as "no other way")."""
    missing = [m for m in REQUIRED if not callable(getattr(demonstrator, m, None))]
    if missing:
        raise TypeError(
            f"{type(demonstrator).__name__} is not a Demonstrator: it has no "
            f"{', '.join(f'{m}()' for m in missing)} (every one of {', '.join(REQUIRED)} is "
            "required; an alternative() that returns [] says there is no other way)")
    return demonstrator  # type: ignore[return-value]
