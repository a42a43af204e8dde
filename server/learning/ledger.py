"""The session's records, and the ledger: what a session stores of its own decisions.

A record is a dataclass. :func:`to_json` writes its fields — a DFA as its task JSON, tuples
as lists, records nested — except those marked :data:`DERIVED` (rebuilt from what the session
is given, never stored); :func:`from_json` reads one back by its field types, an older
ledger's missing fields taking their defaults. Adding a field to a record is one edit.
"""

from __future__ import annotations

import types
from dataclasses import Field, dataclass, field, fields, is_dataclass
from typing import Any, TypeVar, Union, get_args, get_origin, get_type_hints

from .dfa import DFA
from .protocol import Finished
from .training import TrainingState
from .world import Word

R = TypeVar("R")

#: field metadata: rebuilt from the session's inputs (or kept elsewhere), not stored
DERIVED = {"derived": True}


def _stored(record: Any) -> list[Field]:
    return [f for f in fields(record) if not f.metadata.get("derived")]


def to_json(record: Any) -> dict[str, Any]:
    return {f.name: _plain(getattr(record, f.name)) for f in _stored(record)}


def _plain(v: Any) -> Any:
    if isinstance(v, DFA):
        return v.to_json()
    if is_dataclass(v):
        return to_json(v)
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def from_json(cls: type[R], d: dict[str, Any]) -> R:
    hints = get_type_hints(cls)
    return cls(**{f.name: _typed(hints[f.name], d[f.name]) for f in _stored(cls) if f.name in d})


def _typed(tp: Any, v: Any) -> Any:
    if v is None:
        return None
    origin, args = get_origin(tp), get_args(tp)
    if origin in (Union, types.UnionType):  # X | None
        return _typed(next(a for a in args if a is not type(None)), v)
    if tp is DFA:
        return DFA.from_json(v)
    if is_dataclass(tp):
        return from_json(tp, v)
    if origin is list:
        return [_typed(args[0], x) for x in v]
    if origin is tuple:  # a word (tuple[int, ...]) or a pair
        kinds = [args[0]] * len(v) if args[-1] is Ellipsis else args
        return tuple(_typed(k, x) for k, x in zip(kinds, v, strict=True))
    return tp(v) if tp in (int, float) else v


@dataclass
class Counterexample:
    word: Word
    source: str  # "free demonstration" | "known answer" | "policy rollout" | "exploration" | ...
    iteration: int


@dataclass
class Alternative:
    """One "another way?" question and what came of it (the answer is an input)."""

    index: int
    iteration: int
    hypothesis: DFA
    answered: bool = field(default=False, metadata=DERIVED)
    #: the demonstrator said there is no other way
    none: bool = field(default=False, metadata=DERIVED)
    words: list[Word] = field(default_factory=list, metadata=DERIVED)


@dataclass
class Iteration:
    index: int
    hypothesis: DFA | None
    #: kept by whoever trains (the service's checkpoints) and handed back on a restore
    training: TrainingState | None = field(default=None, metadata=DERIVED)
    success_ratio: float | None = None
    counterexample: Counterexample | None = None
    check_questions: int = 0
    questions_before: int = 0  # demonstrator questions asked before this iteration's training
    closed: bool = False
    #: the words the conjecture check handed out; all are waited for before judging, so the
    #: outcome does not depend on how many answers had arrived when the session looked
    check_asked: list[Word] = field(default_factory=list)
    #: the words the conformance tests asked about (:meth:`.final_checks.FinalChecks.conformance`)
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
    #: the first free-demonstration request that probed it
    #: (:meth:`.final_checks.FinalChecks.probe`), and how many probes were asked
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


@dataclass
class VoterStats:
    """One demonstrator as the session counts them (informational: a restore recounts)."""

    voter: str
    #: answers given: membership answers, free demonstrations, "another way?" answers
    answers: int
    demonstrations: int
    #: the estimated chance of a wrong answer (:meth:`~.votes.Ballot.error_rates`)
    error_rate: float
    #: votes against what the session believes now (the final belief, once it has finished)
    against: int


@dataclass
class Ledger:
    """A session's own decisions (:meth:`.atig.AtigSession.export_ledger`): answers,
    demonstrations and training states are kept by whoever feeds them. A field a ledger
    from before it lacks takes its default."""

    #: how many inputs it reflects (None: a ledger from before it said)
    inputs: int | None = None
    free_requested: int = 0
    searched: bool = False
    audited: list[Word] = field(default_factory=list)
    expected_yes: list[Word] = field(default_factory=list)
    agreements: list[float] = field(default_factory=list)
    alternatives: list[Alternative] = field(default_factory=list)
    checks: list[tuple[Word, int]] = field(default_factory=list)
    check_reasons: list[tuple[Word, str]] = field(default_factory=list)
    search_asked: list[Word] = field(default_factory=list)
    questions: int | None = None
    counterexamples: list[Counterexample] = field(default_factory=list)
    iterations: list[Iteration] = field(default_factory=list)
    asked_for: list[tuple[Word, str]] = field(default_factory=list)
    finished: Finished | None = None
    voters: list[VoterStats] = field(default_factory=list)
