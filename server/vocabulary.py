"""What the server says, named once: job and query statuses, query kinds and what each takes,
the phase a job is in, event kinds, and the codes of the refusals programs act on.

The values are the strings on the wire. Standard library only, so the client and the command
line import it cheaply; the browser gets the same names from :func:`es_module`
(``/static/vocabulary.js``).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, fields
from enum import StrEnum


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    WAITING = "waiting"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


#: a job in one of these still has work to do (a step to run or an answer to wait for)
UNFINISHED: tuple[JobStatus, ...] = (JobStatus.QUEUED, JobStatus.RUNNING, JobStatus.WAITING)
#: a job in one of these is over: it asks nothing more and nothing changes it
FINISHED: tuple[JobStatus, ...] = tuple(s for s in JobStatus if s not in UNFINISHED)


class QueryStatus(StrEnum):
    OPEN = "open"
    ANSWERED = "answered"
    OBSOLETE = "obsolete"  # no longer needed (implied since, or the job ended); may reopen
    WITHDRAWN = "withdrawn"  # answered, then taken back by who answered (what it asked may come again)


@dataclass(frozen=True)
class KindSpec:
    """What a kind of query asks and what its answer takes."""

    #: its name for a person (the demonstrator's page shows it as the question's badge)
    label: str
    #: the question put to the demonstrator
    ask: str
    #: what ``accepted: true`` says; and ``accepted: false`` (None: no answer to this kind)
    yes: str
    no: str | None
    #: the query carries a word and its answer is about that word (``completed_at`` applies);
    #: otherwise the demonstrator picks the word by demonstrating
    word: bool = True
    #: it names a hypothesis: its demonstrations must be ways that hypothesis misses
    hypothesis: bool = False
    #: a yes carries at least one demonstration, whatever ``demonstrations_wanted`` says
    demonstration_required: bool = False
    #: the purpose it is always asked for (None: the learner's step names one)
    purpose: str | None = None
    #: the job's phase while it is open
    waiting: str = "waiting for answers ({purpose})"


class QueryKind(StrEnum):
    MEMBERSHIP = "membership"
    CONFIRM = "confirm"  # a word asked again where answers disagreed
    DEMONSTRATE = "demonstrate"  # "show me the task done, any way you like"
    ALTERNATIVE = "alternative"  # "is there a way the named hypothesis misses?"

    @property
    def spec(self) -> KindSpec:
        return KINDS[self]


_WORD_YES, _WORD_NO = "Completes the task", "Does not complete the task"
KINDS: dict[QueryKind, KindSpec] = {
    QueryKind.MEMBERSHIP: KindSpec(
        "membership", "Does visiting these regions, in this order, complete the task?",
        _WORD_YES, _WORD_NO),
    QueryKind.CONFIRM: KindSpec(
        "asked again", "Once more, please: does visiting these regions, in this order, "
        "complete the task?", _WORD_YES, _WORD_NO, purpose="asked again"),
    QueryKind.DEMONSTRATE: KindSpec(
        "free demonstration", "Show the task done, any way you like: pick a start cell and fly "
        "the agent through the regions.", "Send the demonstration", None, word=False,
        demonstration_required=True, purpose="free demonstration",
        waiting="waiting for a demonstration"),
    QueryKind.ALTERNATIVE: KindSpec(
        "another way?", "This is the task as the learner understands it. Is there a way to "
        "complete it that this misses? Show it on the map, or say there is none.",
        "Send this other way", "There is no other way", word=False, hypothesis=True,
        demonstration_required=True, purpose="another way?",
        waiting="waiting for an answer ({purpose})"),
}


class Doing(StrEnum):
    """What a job is doing now (a :class:`Phase`'s headline)."""

    QUEUED = "queued"
    STARTING = "starting"
    RESUMING = "resuming"
    ASKING = "asking"  # its open questions wait for a person
    TRAINING = "training"
    FINISHED = "finished"  # by the learner's own rule: succeeded, or failed with its reason
    FAILED = "failed"  # stopped outside that rule (a budget, an error)
    CANCELLED = "cancelled"


@dataclass(frozen=True)
class Phase:
    """What a job is doing now, for programs; :attr:`text` is the same for people (a job's
    ``phase``), and :meth:`parse` reads that text back."""

    doing: Doing
    #: asking: the kind of its open questions, and what they are for
    kind: QueryKind | None = None
    purpose: str | None = None
    #: training: which iteration's reward network
    iteration: int | None = None
    #: finished: why (as far as the stored phase holds it)
    reason: str | None = None

    @classmethod
    def asking(cls, kind: QueryKind, purpose: str | None = None) -> Phase:
        return cls(Doing.ASKING, kind, kind.spec.purpose or purpose)

    @property
    def text(self) -> str:
        if self.doing is Doing.ASKING and self.kind is not None:
            return self.kind.spec.waiting.format(purpose=self.purpose)
        if self.doing is Doing.TRAINING:
            return f"training the reward network (iteration {self.iteration})"
        if self.doing is Doing.FINISHED:
            return f"finished: {self.reason}"
        return self.doing.value

    @classmethod
    def parse(cls, text: str) -> Phase | None:
        """The phase ``text`` says (None for one no phase writes, or one cut short)."""
        if text in _PLAIN:
            return cls(Doing(text))
        if m := re.fullmatch(r"training the reward network \(iteration (\d+)\)", text):
            return cls(Doing.TRAINING, iteration=int(m[1]))
        if text.startswith("finished: "):
            return cls(Doing.FINISHED, reason=text.removeprefix("finished: "))
        # kinds asked for one purpose first: their text is a membership one's with that purpose
        for kind in sorted(QueryKind, key=lambda k: k.spec.purpose is None):
            spec = kind.spec
            pattern = re.escape(spec.waiting).replace(re.escape("{purpose}"), "(?P<purpose>.+)")
            m = re.fullmatch(pattern, text)
            if m and spec.purpose in (None, m.groupdict().get("purpose", spec.purpose)):
                return cls.asking(kind, m.groupdict().get("purpose"))
        return None

    @classmethod
    def of(cls, status: str, text: str) -> Phase:
        """The phase of a job with ``status`` and phase ``text``: as parsed, or the status's
        headline where the text says no more."""
        return cls.parse(text) or cls(_HEADLINE.get(status, Doing.STARTING))


_PLAIN = {Doing.QUEUED, Doing.STARTING, Doing.RESUMING, Doing.FAILED, Doing.CANCELLED}
_HEADLINE = {JobStatus.QUEUED: Doing.QUEUED, JobStatus.RUNNING: Doing.STARTING,
             JobStatus.WAITING: Doing.ASKING, JobStatus.SUCCEEDED: Doing.FINISHED,
             JobStatus.FAILED: Doing.FAILED, JobStatus.CANCELLED: Doing.CANCELLED}


class EventKind(StrEnum):
    """The kinds of a job's events (``server.jobs.events`` has each one's payload)."""

    STATUS = "status"
    QUERY = "query"
    ANSWER = "answer"
    CONFLICT = "conflict"
    EFFORT = "effort"
    HYPOTHESIS = "hypothesis"
    PROGRESS = "progress"
    FINISHED = "finished"


class Reason(StrEnum):
    """Why the rules refused a request, for programs to act on: an error body's ``code``
    (its ``detail`` says the same for people)."""

    #: a yes to the empty word: taken when sent again with ``"confirmed": true``
    CONFIRMATION_NEEDED = "confirmation_needed"
    #: an alternative's demonstration is a way the named hypothesis accepts too
    ALREADY_ACCEPTED = "already_accepted"
    #: a demonstration does not replay as asked (``detail`` says which one, at which step)
    DEMONSTRATION_REFUSED = "demonstration_refused"


def es_module() -> str:
    """This vocabulary as an ES module for the browser's pages (``/static/vocabulary.js``)."""
    def names(enum: type[StrEnum]) -> str:
        return json.dumps({m.name: m.value for m in enum})

    kinds = {k.value: {f.name: getattr(k.spec, f.name) for f in fields(KindSpec)} for k in QueryKind}
    lines = ["// Generated by the server from server/vocabulary.py: edit that, not this."]
    lines += [f"export const {e.__name__} = Object.freeze({names(e)});"
              for e in (JobStatus, QueryStatus, QueryKind, Doing, EventKind, Reason)]
    lines += [f"export const FINISHED = Object.freeze({json.dumps(list(FINISHED))});",
              f"export const UNFINISHED = Object.freeze({json.dumps(list(UNFINISHED))});",
              f"export const KINDS = Object.freeze({json.dumps(kinds)});"]
    return "\n".join(lines) + "\n"

